"""Chunk files read and written without zarr's machinery (catalog.chunkfile): zarr's bytes, zarr's values."""

from __future__ import annotations

import numpy as np
import pytest

from bench.pipeline import store_from_synth
from catalog import store
from catalog.api import Catalog
from catalog.chunkfile import ChunkLayout
from paintlight.errors import CatalogError
from paintlight.synth import make_dome
from tests.catalog_support import make_asset, record
from workflow.executors import SerialExecutor, one_blas_thread, run_batch

H, W, T = 37, 29, 16  # edge tiles on both axes


def _staging(cat: Catalog):
    return cat.create_staging(
        "c", shape=(H, W), model="paper",
        param_shapes={"kd": (3,), "shininess": (), "lobe": (), "planes": (5,)},
        channels=3, n_lights=7, n_components=4, coeff_bits=16, tile=T,
        param_dtypes={"lobe": np.dtype(np.uint8), "planes": np.dtype(np.uint8)},
    )


def _chunk_files(root) -> list:
    files = (p.relative_to(root) for p in root.rglob("*") if p.is_file())
    return sorted(p for p in files if "c" in p.parts)


def _tiles():
    return [(slice(r, min(r + T, H)), slice(c, min(c + T, W)))
            for r in range(0, H, T) for c in range(0, W, T)]


def _maps(rng, rs, cs):
    h, w = rs.stop - rs.start, cs.stop - cs.start
    return {"params/kd": rng.random((h, w, 3)), "params/shininess": rng.random((h, w)) * 50,
            "params/lobe": rng.integers(0, 2, (h, w)), "params/planes": rng.integers(0, 256, (h, w, 5)),
            "coeffs": rng.integers(0, 65536, (h, w, 4))}


def test_written_tiles_are_the_files_zarr_writes_and_read_back_through_zarr(tmp_path):
    """float16, float32, uint8 and uint16 maps, zstd-compressed, with edge chunks padded as zarr pads them."""
    rng = np.random.default_rng(0)
    cat = Catalog(tmp_path)
    ours, theirs = _staging(cat), _staging(cat)
    written = {}
    for rs, cs in _tiles():
        maps = _maps(rng, rs, cs)
        store.write_tile(ours, rs, cs, maps)
        store._write_tile_zarr(theirs, rs, cs, maps)
        for key, v in maps.items():
            written.setdefault(key, {})[(rs.start, cs.start)] = v
    ours_files = _chunk_files(ours)
    assert len(ours_files) == len(_tiles()) * 5
    assert ours_files == _chunk_files(theirs)
    for rel in ours_files:
        assert (ours / rel).read_bytes() == (theirs / rel).read_bytes(), rel
    group = store.open_staging(ours)
    for key, tiles in written.items():
        arr = np.asarray(group[key][...])
        for (r, c), v in tiles.items():
            h, w = v.shape[:2]
            np.testing.assert_array_equal(arr[r:r + h, c:c + w], v.astype(arr.dtype))


def test_a_tile_of_maps_is_written_whole_or_not_at_all(tmp_path):
    cat = Catalog(tmp_path)
    staging = _staging(cat)
    rs, cs = slice(0, T), slice(T, W)  # one whole (edge) chunk of every map: written here, not by zarr
    maps = _maps(np.random.default_rng(1), rs, cs)
    maps["params/kd"] = np.full((T, W - T, 3), 1e6)  # beyond float16
    with pytest.raises(CatalogError, match="'kd' exceeds the float16 range"):
        store.write_tile(staging, rs, cs, maps)
    maps["params/kd"] = np.zeros((T, 3, 3))
    with pytest.raises(CatalogError, match=r"a tile of 'params/kd' must have shape \(16, 13, 3\)"):
        store.write_tile(staging, rs, cs, maps)
    assert not _chunk_files(staging)
    # a region that is not one chunk goes through zarr, with the same values
    part = _maps(np.random.default_rng(2), slice(3, 20), slice(0, 5))
    store.write_tile(staging, slice(3, 20), slice(0, 5), part)
    back = np.asarray(store.open_staging(staging)["coeffs"][3:20, 0:5])
    np.testing.assert_array_equal(back, part["coeffs"])


def test_checked_reads_of_a_version_are_zarrs_reads(tmp_path):
    """Every selection within one chunk is read here (writable, as zarr's); the values are zarr's."""
    cat = Catalog(tmp_path)
    cat.write_asset("oil", make_asset(H=21, W=18, K=5, C=3, M=3, seed=4), record(), tile=8)
    reader = store.open_version(tmp_path / "assets" / "oil" / "v1.zarr")
    names = ["coeffs", *(f"params/{n}" for n in reader.param_names())]
    if True:
        for name in names:
            arr = reader.array(name)
            assert arr._layout is not None and arr._layout.zstd_level is not None, name
            ch = arr.chunks
            sels = [(slice(0, ch[0]), slice(0, ch[1])), (slice(ch[0], None), slice(ch[1], None)),
                    (slice(1, 3), slice(2, 5)), (2, slice(None, 4)), (slice(0, 21), slice(0, 18)), (-1, -1),
                    (slice(21, None), slice(0, 4))]  # the last: nothing
            for sel in sels:
                got, want = arr[sel], np.asarray(arr.array[sel])
                np.testing.assert_array_equal(got, want)
                assert got.dtype == want.dtype and got.flags.writeable


def test_checked_reads_of_a_capture_are_zarrs_reads(tmp_path):
    from workflow.capture import capture_store_path, open_capture

    cap = make_dome(40, 30, seed=3)
    store_from_synth(tmp_path, cap, 16)
    images = open_capture(capture_store_path(tmp_path, cap.id)).images
    assert images._layout is not None
    for sel in [(slice(16, 32), slice(0, 16)), (slice(16, 30), slice(32, 40)),
                (slice(3, 9), slice(20, 31), 4), (slice(0, 30), slice(0, 40))]:
        got = images[sel]
        np.testing.assert_array_equal(got, np.asarray(images.array[sel]))
        assert got.flags.writeable


def test_layouts_left_to_zarr(tmp_path):
    """Anything but bytes [+ zstd] + crc32c on a regular grid, little-endian, is zarr's to read and write."""
    import zarr
    from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, TransposeCodec, ZstdCodec

    g = zarr.create_group(store=str(tmp_path / "g.zarr"), zarr_format=3)

    def layout(**kw):
        kw.setdefault("compressors", [ZstdCodec(level=1), Crc32cCodec()])
        arr = g.create_array(f"a{len(list(g.array_keys()))}", shape=(8, 8), chunks=(4, 4),
                             dtype=kw.pop("dtype", "float32"), **kw)
        return ChunkLayout.from_metadata(arr.metadata.to_dict())

    plain = layout()
    assert plain == ChunkLayout((8, 8), (4, 4), np.dtype(np.float32), 0.0, 1, "/")
    # uncompressed, as ingest stores photographs that zstd does not shrink: zarr's file, decoded here
    raw = g.create_array("raw", shape=(6, 5, 3), chunks=(4, 4, 3), dtype="uint16",
                         compressors=[Crc32cCodec()])
    values = np.arange(90, dtype=np.uint16).reshape(6, 5, 3)
    raw[...] = values
    lay = ChunkLayout.from_metadata(raw.metadata.to_dict())
    assert lay.zstd_level is None and lay.dtype == np.uint16
    edge = lay.decode(bytearray((tmp_path / "g.zarr" / "raw" / "c" / "1" / "1" / "0").read_bytes()))
    np.testing.assert_array_equal(edge[:2, :1], values[4:, 4:])
    assert edge.shape == (4, 4, 3) and not edge[2:].any()  # padded with the fill value
    assert layout(compressors=[ZstdCodec(level=1, checksum=True), Crc32cCodec()]) is None
    assert layout(compressors=[BloscCodec(), Crc32cCodec()]) is None
    assert layout(compressors=[ZstdCodec(level=1)]) is None  # no checksum
    assert layout(serializer=BytesCodec(endian="big"), dtype="uint16") is None
    assert layout(filters=[TransposeCodec(order=(1, 0))]) is None
    assert layout(shards=(8, 8)) is None
    assert layout(fill_value=float("nan")) is None
    assert plain.chunk_of((slice(4, 8), slice(0, 4))) == (1, 0)
    assert plain.chunk_of((slice(4, 7), slice(0, 4))) is None  # not the whole chunk
    assert plain.chunk_of((slice(2, 6), slice(0, 4))) is None  # across two
    with pytest.raises(ValueError, match="the chunk 64"):
        smaller = ChunkLayout((8, 8), (2, 4), np.dtype(np.float32), 0, 1, "/")
        plain.decode(bytearray(smaller.encode(np.ones((2, 4)))))


def _blas_threads(_job, _item):
    from threadpoolctl import threadpool_info

    return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}


def test_stage_functions_run_with_one_blas_thread_in_every_executor():
    """The serial oracle and a cluster's batch compute with one BLAS thread whatever the process has."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def union(a, b):
        return a | b

    with threadpool_limits(limits=2, user_api="blas"):
        assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {2}
        serial = SerialExecutor().map_reduce("s", _blas_threads, (None,), [0, 1, 2], union, lambda *a: None)
        assert serial == {1}
        assert run_batch(_blas_threads, (None,), [0, 1], union) == {1}
        with one_blas_thread():
            assert _blas_threads(None, None) == {1}
        assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {2}
