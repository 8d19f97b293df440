"""Asset version groups: round trip, tiled staging writes, storage dtypes and their accuracy."""

from __future__ import annotations

import os

import numpy as np
import pytest

from catalog import store
from catalog.api import Catalog
from paintlight.asset import QuantizedPlanes
from paintlight.color import encode
from paintlight.errors import CatalogError
from tests.catalog_support import arc_dirs, make_asset, record


def test_publish_load_round_trip_keeps_every_field(tmp_path):
    asset = make_asset(H=7, W=10, K=5, C=3, M=3, seed=1)
    cat = Catalog(tmp_path)
    assert cat.write_asset("oil", asset, record()) == 1
    back = cat.load_asset("oil")
    # float16 maps: relative error at most 2^-11 (round to nearest: half an ulp of 2^-10 * |x|)
    for name in ("kd", "ks"):
        err = np.abs(back.params[name] - asset.params[name])
        assert back.params[name].dtype == np.float32
        assert np.all(err <= np.abs(asset.params[name]) * 2.0**-11 + 1e-12)
        assert err.max() > 0  # they really were stored as float16
    cosang = np.sum(back.params["normal"] * asset.params["normal"], axis=-1)
    assert np.all(np.abs(np.linalg.norm(back.params["normal"], axis=-1) - 1) < 1e-6)
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 0.05
    np.testing.assert_array_equal(back.params["shininess"], asset.params["shininess"])  # float32 kept
    assert back.params["lobe"].dtype == np.uint8
    np.testing.assert_array_equal(back.params["lobe"], asset.params["lobe"])
    assert isinstance(back.coeffs, QuantizedPlanes) and back.coeffs.q.dtype == np.uint8
    np.testing.assert_array_equal(back.coeffs.q, asset.coeffs.q)
    np.testing.assert_array_equal(back.coeffs.scale, asset.coeffs.scale)
    np.testing.assert_array_equal(back.coeffs.bias, asset.coeffs.bias)
    np.testing.assert_array_equal(back.residual_basis, asset.residual_basis)
    np.testing.assert_array_equal(back.residual_mean, asset.residual_mean)
    np.testing.assert_array_equal(back.light_dirs, asset.light_dirs)
    assert (back.model, back.light_kind, back.rig, back.colorspace) == ("paper", "directions", "arc", "srgb")
    assert (back.width_mm, back.height_mm, back.camera_mm) == (90.0, 60.0, None)
    assert back.metadata == asset.metadata
    assert back.shape == (7, 10) and back.n_components == 3


def test_uint16_and_float_coefficients_and_no_residual(tmp_path):
    cat = Catalog(tmp_path)
    a16 = make_asset(M=2, bits=16, seed=2)
    cat.write_asset("a16", a16, record())
    b = cat.load_asset("a16")
    assert b.coeffs.q.dtype == np.uint16
    np.testing.assert_array_equal(b.coeffs.q, a16.coeffs.q)
    # 2*(3+3+3) float16 + 4 (shininess) + 1 (lobe) + 2*2 (uint16 planes)
    assert cat.get("a16").metrics.bytes_per_pixel == 27.0

    afl = make_asset(M=2, seed=3)
    afl.coeffs = afl.coeffs.dequantize()
    cat.write_asset("afl", afl, record())
    b = cat.load_asset("afl")
    assert isinstance(b.coeffs, np.ndarray) and b.coeffs.dtype == np.float32
    np.testing.assert_array_equal(b.coeffs, afl.coeffs)
    assert cat.get("afl").metrics.bytes_per_pixel == 23.0 + 8.0

    a0 = make_asset(M=0, seed=4)
    a0.residual_mean = None
    cat.write_asset("plain", a0, record())
    b = cat.load_asset("plain")
    assert b.coeffs is None and b.residual_basis is None and b.residual_mean is None and b.n_components == 0
    assert cat.get("plain").metrics.bytes_per_pixel == 23.0
    assert (
        store.planned_bytes_per_pixel(
            {"kd": (3,), "ks": (3,), "normal": (3,), "shininess": (), "lobe": ()}, 13, 8, {"lobe": np.uint8}
        )
        == 36.0
    )


def test_tiles_written_by_workers_reassemble_exactly(tmp_path):
    """Staging written tile by tile (tiles that do not divide the image) equals the whole arrays."""
    H, W, T, K, C, M = 11, 13, 4, 5, 3, 2
    full = make_asset(H=H, W=W, K=K, C=C, M=M, seed=5)
    cat = Catalog(tmp_path)
    staging = cat.create_staging(
        "tiled",
        shape=(H, W),
        model="paper",
        param_shapes={"kd": (C,), "ks": (C,), "normal": (3,), "shininess": (), "lobe": ()},
        param_dtypes={"lobe": np.uint8},
        channels=C,
        n_lights=K,
        n_components=M,
        coeff_bits=8,
        tile=T,
    )
    g = store.open_staging(staging)
    assert g["params/kd"].chunks == (T, T, C) and g["coeffs"].chunks == (T, T, M)
    assert g["params/kd"].dtype == np.float16 and g["params/shininess"].dtype == np.float32
    order = [(r, c) for r in range(0, H, T) for c in range(0, W, T)]
    for i, (r, c) in enumerate(reversed(order)):  # any order: tiles are independent chunks
        rs, cs = slice(r, min(r + T, H)), slice(c, min(c + T, W))
        if i % 2:  # a map at a time, or (as the pipeline's workers write) every map of the tile at once
            for name, value in full.params.items():
                store.write_param_tile(g, name, rs, cs, value[rs, cs])
            g["coeffs"][rs, cs] = full.coeffs.q[rs, cs]
        else:
            store.write_tile(staging, rs, cs, {**{f"params/{name}": value[rs, cs]
                                                  for name, value in full.params.items()},
                                               "coeffs": full.coeffs.q[rs, cs]})
    v = cat.publish("tiled", staging, store.asset_meta(full), record())
    assert v == 1 and not staging.exists()
    assert (tmp_path / "assets" / "tiled" / "v1.zarr" / "zarr.json").is_file()
    back = cat.load_asset("tiled")
    for name, value in full.params.items():
        expect = value.astype(store.storage_dtype(name, value.dtype)).astype(value.dtype)
        if name == "normal":
            expect = expect / np.linalg.norm(expect, axis=-1, keepdims=True)
        np.testing.assert_allclose(back.params[name], expect, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(back.coeffs.q, full.coeffs.q)


def test_a_written_tile_flushes_early_exactly_the_chunk_files_it_wrote(tmp_path, monkeypatch):
    """write_tile hands the files of the chunks it wrote to flush_early: no more, no fewer."""
    H, W, T, C, M = 11, 13, 4, 3, 2
    staging = Catalog(tmp_path).create_staging(
        "tiled", shape=(H, W), model="paper", param_shapes={"kd": (C,), "shininess": ()}, channels=C,
        n_lights=5, n_components=M, coeff_bits=8, tile=T)
    flushed = []
    monkeypatch.setattr(store, "flush_early", lambda files: flushed.extend(files))

    def files():
        return {p for p in staging.rglob("*") if p.is_file()}

    for rs, cs in [(slice(8, 11), slice(12, 13)), (slice(0, 4), slice(4, 8))]:  # an edge tile, an inner one
        before = files()
        h, w = rs.stop - rs.start, cs.stop - cs.start
        store.write_tile(staging, rs, cs, {"params/kd": np.full((h, w, C), 0.5),
                                           "params/shininess": np.ones((h, w)), "coeffs": np.ones((h, w, M))})
        assert sorted(flushed) == sorted(files() - before) and len(flushed) == 3
        flushed.clear()


def test_an_early_flush_leaves_a_file_removed_meanwhile_to_the_seal(tmp_path):
    gone = tmp_path / "gone"
    with pytest.raises(FileNotFoundError):
        store._fsync_file(gone)  # what the seal's own pass raises
    assert store._fsync_quietly(gone) is None  # what the background thread does


def test_float16_storage_costs_under_one_grey_level():
    """The dtype decision, checked: Lambert + Blinn-Phong (n up to 200) from stored vs exact maps."""
    a = make_asset(H=64, W=64, M=0, seed=6)
    a.params["shininess"][:] = np.linspace(5, 200, 64 * 64, dtype=np.float32).reshape(64, 64)
    stored = {k: v.astype(store.storage_dtype(k, v.dtype)).astype(np.float32) for k, v in a.params.items()}
    stored["normal"] /= np.linalg.norm(stored["normal"], axis=-1, keepdims=True)
    worst = sq = 0.0
    lights = arc_dirs(25).astype(np.float64)
    for L in lights:
        H_ = (L + [0, 0, 1]) / np.linalg.norm(L + [0, 0, 1])

        def shade(p, L=L, H_=H_):
            nl = np.maximum(p["normal"] @ L, 0)[..., None]
            nh = np.maximum(p["normal"] @ H_, 0)[..., None]
            return np.clip(p["kd"] * nl + p["ks"] * nh ** p["shininess"][..., None], 0, 1)

        g_exact = 255 * encode(shade(a.params), "srgb")
        g_stored = 255 * encode(shade(stored), "srgb")
        worst = max(worst, float(np.abs(g_exact - g_stored).max()))
        sq += float(np.mean((g_exact - g_stored) ** 2))
    rms = (sq / len(lights)) ** 0.5
    # invisible next to fit errors of several grey levels
    assert rms < 0.05 and worst < 1.0, (rms, worst)
    assert rms > 0.001  # the maps really went through float16


def test_new_staging_removes_the_folders_of_dead_writers_only(tmp_path):
    cat = Catalog(tmp_path)
    args = store.staging_args(make_asset(seed=7))
    mine = cat.create_staging("oil.v2-b", **args)
    assert store.staging_writer_pid(mine) == os.getpid()
    dead = cat.create_staging("oil.v2-b", **args)
    # the same folder as a writer that died would have left it (ids may hold '.' and '-')
    dead = dead.rename(dead.with_name(dead.name.replace(f".{os.getpid()}.zarr", ".999999999.zarr")))
    other_live = dead.with_name(f"water-{'ab' * 16}.{os.getppid()}.zarr")
    other_live.mkdir()
    unnamed = dead.with_name(f"tempera-{'cd' * 16}.zarr")  # named before pids were recorded
    unnamed.mkdir()
    assert store.staging_writer_pid(dead) == 999999999 and store.staging_writer_pid(unnamed) is None
    new = cat.create_staging("oil.v2-b", **args)
    assert sorted(p.name for p in cat.staging_dir.iterdir()) == sorted(
        p.name for p in (mine, other_live, unnamed, new)
    )
    assert not dead.exists()
    # the live folder is still publishable
    a = make_asset(seed=7)
    store.write_arrays(store.open_staging(mine), a)
    assert cat.publish("oil.v2-b", mine, store.asset_meta(a), record()) == 1


def test_staging_checks(tmp_path):
    cat = Catalog(tmp_path)
    a = make_asset(seed=7)
    staging = cat.create_staging("oil", **store.staging_args(a))
    store.write_arrays(store.open_staging(staging), a)
    meta = store.asset_meta(a)
    with pytest.raises(CatalogError, match="residual_basis has shape"):
        cat.publish("oil", staging, {**meta, "residual_basis": np.zeros((2, 4, 3))}, record())
    with pytest.raises(CatalogError, match="belongs to asset 'oil'"):
        cat.publish("other", staging, meta, record())
    with pytest.raises(CatalogError, match="made by create_staging"):
        cat.publish("oil", tmp_path / "elsewhere.zarr", meta, record())
    with pytest.raises(CatalogError, match="float16 range"):
        store.write_param_tile(
            store.open_staging(staging), "kd", slice(0, 1), slice(0, 1), np.full((1, 1, 3), 1e6)
        )
    # a tile's maps written together: one out of range, and none of them is written
    before = np.asarray(store.open_staging(staging)["params/shininess"][0:2, 0:2])
    with pytest.raises(CatalogError, match="'kd' exceeds the float16 range"):
        store.write_tile(staging, slice(0, 2), slice(0, 2), {"params/shininess": before + 7.0,
                                                             "params/kd": np.full((2, 2, 3), 1e6)})
    np.testing.assert_array_equal(store.open_staging(staging)["params/shininess"][0:2, 0:2], before)
    with pytest.raises(CatalogError, match="not an asset version folder"):
        store.write_tile(tmp_path / "elsewhere.zarr", slice(0, 1), slice(0, 1),
                         {"coeffs": np.zeros((1, 1, 3))})
    assert cat.publish("oil", staging, meta, record()) == 1
    # a sealed group refuses further writes, and data that is not the registered folder is refused
    with pytest.raises(CatalogError, match="sealed"):
        store.open_staging(tmp_path / "assets" / "oil" / "v1.zarr")
    sealed = tmp_path / "assets" / "oil" / "v1.zarr"
    with pytest.raises(CatalogError, match="sealed"):
        store.write_tile(sealed, slice(0, 1), slice(0, 1), {"params/shininess": np.ones((1, 1))})
    with pytest.raises(CatalogError, match="uuid differs"):
        store.load_asset(tmp_path / "assets" / "oil" / "v1.zarr", expect_uuid="0" * 32)


def test_fsync_tree_flushes_every_file_before_any_folder(tmp_path, monkeypatch):
    """Files are flushed in threads; the folders after all of them; a failed flush is raised."""
    import threading

    for sub in ("a", "a/b", "c"):
        (tmp_path / sub).mkdir(parents=True, exist_ok=True)
    files = {tmp_path / f"{sub}/f{i}" for sub in ("a", "a/b", "c", ".") for i in range(12)}
    for f in files:
        f.write_bytes(b"x")
    order, lock = [], threading.Lock()

    def record_file(path):
        with lock:
            order.append(("file", path, threading.current_thread().name))

    monkeypatch.setattr(store, "_fsync_file", record_file)
    monkeypatch.setattr(store, "_fsync_dir", lambda path: order.append(("dir", path, "")))
    store.fsync_tree(tmp_path)
    assert {p for kind, p, _ in order if kind == "file"} == files and len(order) == len(files) + 4
    kinds = [kind for kind, _, _ in order]
    assert kinds == ["file"] * len(files) + ["dir"] * 4
    assert all(name.startswith("fsync") for kind, _, name in order if kind == "file")
    # bottom-up: a folder after the folders inside it
    dirs = [p for kind, p, _ in order if kind == "dir"]
    assert dirs.index(tmp_path / "a/b") < dirs.index(tmp_path / "a") < dirs.index(tmp_path)

    def failing(path):
        raise OSError(5, "Input/output error", str(path))

    monkeypatch.setattr(store, "_fsync_file", failing)
    with pytest.raises(OSError, match="Input/output error"):
        store.fsync_tree(tmp_path)
