"""Tiled commands: windowed asset reading, PNG and EXR written in strips, bounded memory."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from catalog import tiled
from catalog.api import Catalog
from catalog.cli import main
from catalog.exr import ExrStripWriter, read_exr, write_exr
from paintlight import render as prender
from paintlight.errors import CatalogError
from tests.catalog_support import REPO, make_asset, record


def run(home, *args, env=None):
    result = CliRunner(env=env).invoke(main, [*map(str, args), "--home", str(home)])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


# ------------------------------------------------------------------------------ writers


def test_exr_strips_equal_the_whole_image_writer(tmp_path):
    rng = np.random.default_rng(0)
    H, W = 41, 23  # 41 rows: two full 16-line blocks and a short one
    ch = {
        "kd.R": rng.random((H, W), dtype=np.float32),  # incompressible: stored raw
        "lobe": np.ones((H, W), np.float32),  # compressible: deflated
        "normal.X": np.linspace(-1, 1, H * W, dtype=np.float32).reshape(H, W),
    }
    attrs = {"paintlight_asset": "oil", "paintlight_version": "3"}
    with ExrStripWriter(tmp_path / "s.exr", list(ch), W, H, attrs) as w:
        for a, b in [(0, 1), (1, 17), (17, 40), (40, 41)]:
            w.write_rows({n: v[a:b] for n, v in ch.items()})
    write_exr(tmp_path / "whole.exr", ch, attrs)
    got, header = read_exr(tmp_path / "s.exr")
    whole, _ = read_exr(tmp_path / "whole.exr")
    assert sorted(got) == sorted(ch)
    for n in ch:
        np.testing.assert_array_equal(got[n], ch[n])
        np.testing.assert_array_equal(got[n], whole[n])
    assert header["paintlight_version"] == "3" and str(header["compression"]).endswith("ZIP_COMPRESSION")
    # the constant channel really was compressed: the file is smaller than its raw pixels
    assert (tmp_path / "s.exr").stat().st_size < 3 * H * W * 4


def test_exr_writer_refuses_a_short_or_long_image(tmp_path):
    w = ExrStripWriter(tmp_path / "short.exr", ["Y"], 4, 20)
    w.write_rows({"Y": np.zeros((5, 4), np.float32)})
    with pytest.raises(CatalogError, match="5 of 20 rows"):
        w.close()
    w2 = ExrStripWriter(tmp_path / "long.exr", ["Y"], 4, 3)
    with pytest.raises(CatalogError, match="more than"):
        w2.write_rows({"Y": np.zeros((4, 4), np.float32)})
    w2.abort()
    w3 = ExrStripWriter(tmp_path / "bad.exr", ["Y"], 4, 3)
    with pytest.raises(CatalogError, match=r"share one \(h, 4\)"):
        w3.write_rows({"Y": np.zeros((3, 5), np.float32)})
    w3.abort()


@pytest.mark.parametrize("channels", [1, 3])
def test_png_strips_round_trip(tmp_path, monkeypatch, channels):
    monkeypatch.setattr(tiled, "_IDAT_BYTES", 1000)  # several IDAT chunks
    rng = np.random.default_rng(channels)
    H, W = 57, 31
    img = rng.integers(0, 256, (H, W, channels), dtype=np.uint8)
    with tiled.PngStripWriter(tmp_path / "a.png", W, H, channels) as w:
        for a, b in [(0, 10), (10, 11), (11, 57)]:
            w.write_rows(img[a:b])
    with Image.open(tmp_path / "a.png") as im:
        got = np.asarray(im)
    np.testing.assert_array_equal(got.reshape(H, W, channels), img)
    short = tiled.PngStripWriter(tmp_path / "b.png", W, H, channels)
    short.write_rows(img[:3])
    with pytest.raises(CatalogError, match="3 of 57 rows"):
        short.close()
    assert short._f.closed


def test_bands_cover_the_rows_in_whole_render_blocks():
    step = prender.DEFAULT_CHUNK_PIXELS // 1000
    b = list(tiled.bands(1001, 1000, band_pixels=3 * step * 1000 + 5))
    assert b[0] == (0, 3 * step) and b[-1][1] == 1001
    assert all(r1 == n0 for (_, r1), (n0, _) in zip(b, b[1:], strict=False))
    assert all((r1 - r0) % step == 0 for r0, r1 in b[:-1])


# ------------------------------------------------------------------------------ windowed asset


@pytest.fixture()
def wide_home(tmp_path):
    """An asset wide enough for several render blocks per band and several bands per image."""
    h = tmp_path / "home"
    with Catalog(h) as cat:
        cat.write_asset("wide", make_asset(H=70, W=2048, K=6, M=3, seed=4), record(seed=4), tile=32)
        a = make_asset(H=33, W=40, K=6, M=2, seed=5)
        a.light_kind, a.light_positions_mm = "positions", a.light_dirs * 400  # per-pixel directions
        cat.write_asset("pos", a, record(seed=5), tile=16)
    return h


def test_open_asset_windows_equal_the_loaded_asset(wide_home):
    with Catalog(wide_home) as cat:
        full, lazy = cat.load_asset("wide"), cat.open_asset("wide")
    for name, v in full.params.items():
        windows = [(slice(3, 50), slice(100, 700)), (slice(60, 70),), (5,), (slice(None), slice(2000, None))]
        for key in windows:
            np.testing.assert_array_equal(lazy.params[name][key], v[key])
        assert lazy.params[name].dtype == v.dtype and lazy.params[name].shape == v.shape
    r, c = np.array([0, 31, 32, 69]), np.array([7, 2047, 1000])
    np.testing.assert_array_equal(lazy.params["normal"][np.ix_(r, c)], full.params["normal"][np.ix_(r, c)])
    np.testing.assert_array_equal(lazy.coeffs.q[10:40], full.coeffs.q[10:40])
    # the per-painting fields are in memory
    assert isinstance(lazy.residual_basis, np.ndarray) and isinstance(lazy.light_dirs, np.ndarray)


def test_band_renders_are_the_whole_render_bit_for_bit(wide_home, tmp_path):
    L = np.array([0.2, 0.1, 0.95])
    with Catalog(wide_home) as cat:
        full, lazy = cat.load_asset("wide"), cat.open_asset("wide")
    expect = prender.relight(full, L)
    bands = list(tiled.bands(70, 2048, band_pixels=65536))
    assert len(bands) == 3  # 32, 32 and 6 rows
    for kind in ("exr", "png"):
        tiled.render_file(lazy, L, tmp_path / f"r.{kind}", kind, band_pixels=65536)
    got, _ = read_exr(tmp_path / "r.exr")
    np.testing.assert_array_equal(np.stack([got[c] for c in "RGB"], axis=-1), expect)
    with Image.open(tmp_path / "r.png") as im:
        np.testing.assert_array_equal(np.asarray(im), prender.render_display(full, L))


def test_cli_render_export_publish_of_positions_asset_by_bands(wide_home, tmp_path):
    """Per-pixel light directions depend on the pixel's place in the whole painting: a band must
    be rendered with its own rows' positions, not as if it were a painting of its own."""
    env = {"PAINTLIGHT_BAND_PIXELS": "200"}  # 5 rows per band
    out = tmp_path / "p.exr"
    r = run(wide_home, "render", "pos", "--light", "30,-20,400", "-o", out, env=env)
    assert r.exit_code == 0, r.output
    assert r.stderr == ""  # a render this quick reports no progress
    full = Catalog(wide_home).load_asset("pos")
    got, _ = read_exr(out)
    np.testing.assert_allclose(
        np.stack([got[c] for c in "RGB"], -1), prender.relight(full, np.array([30.0, -20, 400])), atol=1e-6
    )
    r = run(wide_home, "export", "pos", "--format", "exr", "-o", tmp_path / "m.exr", "--silent", env=env)
    assert r.exit_code == 0 and r.stderr == ""
    maps, _ = read_exr(tmp_path / "m.exr")
    np.testing.assert_array_equal(maps["shininess"], full.params["shininess"])
    r = run(wide_home, "export", "pos", "--format", "png", "-o", tmp_path / "prev", "--silent", env=env)
    assert r.exit_code == 0, r.output
    with Image.open(tmp_path / "prev" / "shininess.png") as im:
        shin = np.asarray(im)
    s = full.params["shininess"]
    expect = np.clip(np.rint(255 * np.log1p(s) / np.log1p(s.max())), 0, 255)
    assert np.abs(shin.astype(int) - expect).max() <= 1
    index = json.loads((tmp_path / "prev" / "index.json").read_text())
    assert f"{s.max():.4g}" in index["files"]["shininess.png"]
    r = run(wide_home, "publish", "pos", "-o", tmp_path / "bundle", "--silent", "--tile", "16")
    assert r.exit_code == 0, r.output
    man = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    shin_plane = next(p for p in man["planes"] if p["name"] == "shininess")
    assert shin_plane["bias"] == pytest.approx(float(s.min()), rel=1e-6)


def test_bad_band_size_is_one_line_exit_2(wide_home, tmp_path):
    r = run(wide_home, "render", "pos", "--light", "0,0,400", "-o", tmp_path / "x.png",
            env={"PAINTLIGHT_BAND_PIXELS": "lots"})
    assert r.exit_code == 2 and "PAINTLIGHT_BAND_PIXELS" in r.stderr
    assert not (tmp_path / "x.png").exists()


# ------------------------------------------------------------------------------ bounded memory


def _peak(tmp_path, home, *args, band="65536") -> float:
    out = tmp_path / "peak.json"
    # glibc serves freed large blocks again from its heap once it has raised its mmap threshold,
    # so the peak of a long run carries heap fragmentation that depends on how many blocks were
    # allocated; a fixed threshold returns them to the system and the peak measures what is held
    env = dict(os.environ, PAINTLIGHT_HOME=str(home), PAINTLIGHT_BAND_PIXELS=band,
               MALLOC_MMAP_THRESHOLD_="131072")
    proc = subprocess.run([sys.executable, "-m", "bench.peak", str(out), *args, "--silent"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text())["peak_rss_mb"]


@pytest.mark.slow
def test_render_export_publish_memory_does_not_grow_with_the_painting(tmp_path):
    """Peak RSS of render, export and publish at 0.4 and 3.2 megapixels (8x the pixels, same width).

    Loading the larger asset whole would add about 8 x 0.4 M x 65 bytes = 180 MB (float32 maps and
    the float output); by bands the peak may grow only by noise.
    """
    from bench.scale import write_asset

    W = 1024
    peaks = {}
    for H in (400, 3200):
        home = tmp_path / f"h{H}"
        write_asset(home, "a", H, W, tile=64)
        peaks[H] = {
            "render": _peak(tmp_path, home, "catalog", "render", "a", "--light", "0.3,0.1,0.95",
                            "-o", str(tmp_path / "r.exr")),
            "export": _peak(tmp_path, home, "catalog", "export", "a", "--format", "exr",
                            "-o", str(tmp_path / f"m{H}.exr")),
            "publish": _peak(tmp_path, home, "catalog", "publish", "a", "-o", str(tmp_path / f"b{H}")),
        }
    for cmd in ("render", "export", "publish"):
        growth = peaks[3200][cmd] - peaks[400][cmd]
        assert growth < 40.0, (cmd, peaks)


def test_band_progress_speaks_only_for_long_stages():
    import io
    import time

    out = io.StringIO()
    p = tiled.BandProgress(stream=out, delay=0.05, every=0.0)
    p("quick", 5, 10)
    p("quick", 10, 10)
    assert out.getvalue() == ""  # done within the delay: nothing said
    p("slow", 1, 4)
    time.sleep(0.06)
    p("slow", 2, 4)
    p("slow", 4, 4)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("slow: 2/4 rows (50%), about ") and lines[0].endswith(" s left")
    assert lines[1].startswith("slow: 4/4 rows done in ")
    silent = io.StringIO()
    q = tiled.BandProgress(silent=True, stream=silent, delay=0.0, every=0.0)
    q("x", 1, 2)
    q("x", 2, 2)
    assert silent.getvalue() == ""
