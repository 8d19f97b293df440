"""``workflow ingest``: every bad input through the real CLI, the store layout, revisions, atomicity."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from paintlight.errors import InputError
from tests.test_capture import make_capture
from workflow.capture import capture_store_path, list_captures, open_capture
from workflow.cli import main
from workflow.imageio import read_image, write_image
from workflow.tiles import tile_grid

# the real captures: $PAINTLIGHT_REALRTI, else ../shared/data/realrti next to the repository
REALRTI = Path(os.environ.get("PAINTLIGHT_REALRTI")
               or Path(__file__).resolve().parents[2] / "shared" / "data" / "realrti")


def listing(home: Path):
    """Every file and folder under home with size and mtime: equal listings = untouched home."""
    if not home.exists():
        return None
    out = []
    for root, dirs, files in os.walk(home):
        for n in sorted(dirs + files):
            p = Path(root) / n
            st = p.lstat()
            out.append((str(p.relative_to(home)), st.st_size if p.is_file() else -1, st.st_mtime_ns))
    return sorted(out)


def run_ingest(collection, home, *extra):
    return CliRunner().invoke(main, ["ingest", str(collection), "--home", str(home), *extra])


@pytest.fixture(scope="module")
def template_home(tmp_path_factory):
    """A home that already holds one ingested capture ("keep"), so 'unchanged' is not trivial."""
    base = tmp_path_factory.mktemp("template")
    make_capture(base / "coll" / "keep", n=6, size=(20, 24), seed=9)
    r = run_ingest(base / "coll", base / "home", "--tile", "16")
    assert r.exit_code == 0, r.output
    return base / "home"


@pytest.fixture
def setup(tmp_path, template_home):
    home = tmp_path / "home"
    shutil.copytree(template_home, home)
    cap = make_capture(tmp_path / "coll" / "bad")
    return tmp_path / "coll", cap, home


def _lp_lines(cap):
    return (cap / "lights.lp").read_text().splitlines()


def _write_lp(cap, lines):
    (cap / "lights.lp").write_text("\n".join(lines) + "\n")


def _set_light(value):
    def f(cap):
        lines = _lp_lines(cap)
        name = lines[3].split()[0]
        lines[3] = f"{name} {value}"
        _write_lp(cap, lines)

    return f


def _replace_name(new):
    def f(cap):
        lines = _lp_lines(cap)
        lines[4] = new + " " + " ".join(lines[4].split()[1:])
        _write_lp(cap, lines)

    return f


def _symlink_out(cap):
    outside = cap.parent.parent / "elsewhere.png"
    shutil.copy(cap / "img03.png", outside)
    (cap / "img03.png").unlink()
    os.symlink(outside, cap / "img03.png")


def _truncate(cap):
    d = (cap / "img02.png").read_bytes()
    (cap / "img02.png").write_bytes(d[: len(d) // 2])


def _fewer(cap):
    lines = _lp_lines(cap)
    _write_lp(cap, ["5", *lines[1:6]])


# Each case: (mutation, file the message must name, line or None, fragment of the message, extra args)
BAD = {
    "count disagrees": (
        lambda c: _write_lp(c, ["9", *_lp_lines(c)[1:]]),
        "lights.lp",
        1,
        "says 9 lights but the file lists 8",
        (),
    ),
    "missing image": (
        lambda c: (c / "img05.png").unlink(),
        "lights.lp",
        7,
        "'img05.png' listed here does not exist",
        (),
    ),
    "listed twice": (_replace_name("img01.png"), "lights.lp", 5, "listed twice (lines 3 and 5)", ()),
    "different sizes": (
        lambda c: write_image(c / "img04.png", np.zeros((50, 64, 3), np.uint8)),
        "img04.png",
        None,
        "is 64 x 50 but img00.png is 64 x 48",
        (),
    ),
    "non-numeric light": (_set_light("0.1 zero 0.9"), "lights.lp", 4, "light y = 'zero' is not a number", ()),
    "zero light": (_set_light("0 0 0"), "lights.lp", 4, "is zero", ()),
    "non-finite light": (_set_light("0.1 nan 0.9"), "lights.lp", 4, "is not finite", ()),
    "infinite light": (_set_light("inf 0 0.9"), "lights.lp", 4, "is not finite", ()),
    "below horizon": (_set_light("0.6 0.8 -0.01"), "lights.lp", 4, "below the horizon", ()),
    "fewer than 6 lights": (_fewer, "lights.lp", 1, "only 5 lights; a capture needs at least 6", ()),
    "dot-dot path": (
        _replace_name("../keep/img00.png"),
        "lights.lp",
        5,
        "points outside the capture folder",
        (),
    ),
    "absolute path": (_replace_name("/etc/hostname"), "lights.lp", 5, "is an absolute path", ()),
    "symlink out": (_symlink_out, "lights.lp", 5, "symlink that points outside the capture folder", ()),
    "corrupt image": (
        lambda c: (c / "img06.png").write_bytes(b"\x89PNG garbage" * 20),
        "img06.png",
        None,
        "corrupt",
        (),
    ),
    "truncated image": (_truncate, "img02.png", None, "truncated PNG", ()),
    "above pixel limit": (
        lambda c: None,
        "img00.png",
        None,
        "above the limit of 3,000",
        ("--max-pixels", "3000"),
    ),
    "toml unknown key": (
        lambda c: (c / "capture.toml").write_text('title = "x"\npainter = "y"\n'),
        "capture.toml",
        2,
        "unknown key 'painter'",
        (),
    ),
    "toml wrong type": (
        lambda c: (c / "capture.toml").write_text('year = 1900\nwidth_mm = "wide"\n'),
        "capture.toml",
        2,
        "width_mm must be a positive number",
        (),
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_exits_2_names_file_and_writes_nothing(setup, case):
    coll, cap, home = setup
    mutate, fname, line, fragment, extra = BAD[case]
    mutate(cap)
    before = listing(home)
    r = run_ingest(coll, home, "--tile", "16", *extra)
    assert r.exit_code == 2, r.output
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1, r.stderr
    where = f"{fname}:{line}:" if line is not None else f"{fname}:"
    assert err[0].startswith("error: bad: ") and where in err[0] and fragment in err[0], err[0]
    assert str(cap) in err[0]  # the capture folder as given
    assert listing(home) == before
    assert not capture_store_path(home, "bad").exists()


def test_folder_with_images_but_no_lp(setup):
    coll, cap, home = setup
    (cap / "lights.lp").unlink()
    before = listing(home)
    r = run_ingest(coll, home)
    assert r.exit_code == 2
    assert "error: bad: " in r.stderr and "images but no .lp" in r.stderr
    assert listing(home) == before


def test_bad_input_into_a_fresh_home_creates_nothing(tmp_path):
    cap = make_capture(tmp_path / "coll" / "bad")
    _fewer(cap)
    r = run_ingest(tmp_path / "coll", tmp_path / "fresh")
    assert r.exit_code == 2 and not (tmp_path / "fresh").exists()


def test_one_bad_capture_does_not_stop_the_good_ones(tmp_path):
    coll = tmp_path / "coll"
    make_capture(coll / "good", seed=1)
    bad = make_capture(coll / "bad", seed=2)
    _truncate(bad)
    r = run_ingest(coll, tmp_path / "home", "--tile", "32")
    assert r.exit_code == 2
    assert "good: valid: 8 images 64 x 48 x 3 uint8" in r.stdout and "good: written" in r.stdout
    assert "error: bad:" in r.stderr and "img02.png" in r.stderr
    assert list_captures(tmp_path / "home") == ["good"]
    assert sorted(p.name for p in (tmp_path / "home" / "captures").iterdir()) == ["good.zarr"]


def test_corrupt_pixels_found_only_while_decoding_leave_no_store(tmp_path):
    coll = tmp_path / "coll"
    cap = make_capture(coll / "c", seed=3)
    make_capture(coll / "ok", seed=4)
    # Flip bytes inside the compressed data: header and IEND intact, so validation passes.
    d = bytearray((cap / "img04.png").read_bytes())
    mid = len(d) // 2
    d[mid : mid + 64] = bytes(64)
    (cap / "img04.png").write_bytes(bytes(d))
    r = run_ingest(coll, tmp_path / "home")
    assert r.exit_code == 2
    assert "c: valid" in r.stdout and "error: c:" in r.stderr and "img04.png" in r.stderr
    assert list_captures(tmp_path / "home") == ["ok"]
    assert not (tmp_path / "home" / "captures" / ".staging").exists()
    assert not capture_store_path(tmp_path / "home", "c").exists()


def test_store_layout_and_tiles_equal_source_pixels(tmp_path):
    coll = tmp_path / "coll"
    cap = make_capture(
        coll / "c16",
        n=7,
        size=(40, 50),
        dtype=np.uint16,
        suffix=".tif",
        toml='title = "T"\nmedium = "oil"\nwidth_mm = 500\nlights = "positions"\n',
        seed=5,
    )
    # positions in mm: scale the unit directions of the helper to 800 mm
    lines = (cap / "lights.lp").read_text().splitlines()
    lines = [lines[0]] + [
        f"{ln.split()[0]} " + " ".join(str(800 * float(v)) for v in ln.split()[1:]) for ln in lines[1:]
    ]
    (cap / "lights.lp").write_text("\n".join(lines) + "\n")
    r = run_ingest(coll, tmp_path / "home", "--tile", "16")
    assert r.exit_code == 0, r.output
    s = open_capture(capture_store_path(tmp_path / "home", "c16"))
    assert s.shape == (40, 50, 7, 3) and s.images.dtype == np.uint16 and s.images.chunks == (16, 16, 7, 3)
    a = s.attrs
    assert a["complete"] is True and a["schema_version"] == 1 and a["id"] == "c16"
    assert a["light_kind"] == "positions" and a["saturation"] == 65535 and a["colorspace"] == "srgb"
    assert (a["height"], a["width"], a["channels"], a["dtype"], a["tile"]) == (40, 50, 3, "uint16", 16)
    assert a["width_mm"] == 500 and a["height_mm"] == pytest.approx(400.0) and a["camera_mm"] is None
    assert a["metadata"]["medium"] == "oil" and a["image_files"][2] == "img02.tif"
    assert sorted(a["inputs"]) == sorted(
        ["capture.toml", "lights.lp"] + [f"img{k:02d}.tif" for k in range(7)]
    )
    import hashlib

    assert a["inputs"]["img03.tif"] == hashlib.sha256((cap / "img03.tif").read_bytes()).hexdigest()
    np.testing.assert_allclose(np.linalg.norm(s.light_dirs_nominal(), axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(a["lights"])[0], [400.0, 0.0, 640.0], atol=1e-3)
    tiles = [t.slices for t in tile_grid(s.shape[0], s.shape[1], s.tile)]
    assert len(tiles) == 3 * 4 and tiles[-1] == (slice(32, 40), slice(48, 50))
    full = np.stack([read_image(cap / n)[0] for n in a["image_files"]], axis=2)  # (H, W, K, C)
    for rows, cols in tiles:
        np.testing.assert_array_equal(s.read_tile(rows, cols), full[rows, cols])
    json.dumps(a)  # attributes are plain JSON


def test_reingest_unchanged_is_a_noop_and_changed_input_is_a_new_revision(tmp_path):
    coll = tmp_path / "coll"
    cap = make_capture(coll / "c", seed=6)
    home = tmp_path / "home"
    assert run_ingest(coll, home).exit_code == 0
    rev1 = open_capture(capture_store_path(home, "c")).attrs["revision"]
    before = listing(home)
    r = run_ingest(coll, home)
    assert r.exit_code == 0 and "c: unchanged" in r.stdout
    assert listing(home) == before
    img = np.full((48, 64, 3), 77, np.uint8)
    write_image(cap / "img01.png", img)
    r = run_ingest(coll, home)
    assert r.exit_code == 0 and "c: new revision" in r.stdout
    s = open_capture(capture_store_path(home, "c"))
    assert s.attrs["revision"] != rev1
    np.testing.assert_array_equal(s.images[:, :, 1], img)
    # metadata alone changes the revision too
    (cap / "capture.toml").write_text('title = "renamed"\n')
    run_ingest(coll, home)
    assert open_capture(capture_store_path(home, "c")).attrs["revision"] != s.attrs["revision"]
    assert sorted(p.name for p in (home / "captures").iterdir()) == ["c.zarr"]


def test_interrupted_ingest_leaves_no_store_and_keeps_the_old_one(tmp_path, monkeypatch):
    import workflow.ingest as ing

    coll = tmp_path / "coll"
    cap = make_capture(coll / "c", seed=7)
    home = tmp_path / "home"
    real = ing.iter_bands
    calls = {"n": 0}

    def failing(path, band_rows, max_pixels=None):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt  # as if the user pressed Ctrl-C mid-write
        return real(path, band_rows, max_pixels)

    monkeypatch.setattr(ing, "iter_bands", failing)
    with pytest.raises(KeyboardInterrupt):
        ing.ingest_collection(coll, home)
    assert not capture_store_path(home, "c").exists()
    assert not home.exists()  # nothing was left behind, not even empty folders
    # With a previous revision in place, an interrupted re-ingest keeps it intact.
    monkeypatch.setattr(ing, "iter_bands", real)
    ing.ingest_collection(coll, home)
    old = open_capture(capture_store_path(home, "c")).attrs["revision"]
    write_image(cap / "img00.png", np.zeros((48, 64, 3), np.uint8))
    calls["n"] = 0
    monkeypatch.setattr(ing, "iter_bands", failing)
    with pytest.raises(KeyboardInterrupt):
        ing.ingest_collection(coll, home)
    assert open_capture(capture_store_path(home, "c")).attrs["revision"] == old
    assert sorted(p.name for p in (home / "captures").iterdir()) == ["c.zarr"]


def test_stale_staging_from_a_dead_process_is_removed(tmp_path):
    coll = tmp_path / "coll"
    make_capture(coll / "c", seed=8)
    stale = tmp_path / "home" / "captures" / ".staging" / "c.999999999.deadbeef"
    (stale / "store.zarr").mkdir(parents=True)
    assert run_ingest(coll, tmp_path / "home").exit_code == 0
    assert not stale.exists() and list_captures(tmp_path / "home") == ["c"]


def test_incomplete_store_is_never_opened(tmp_path):
    import zarr

    p = tmp_path / "captures" / "x.zarr"
    zarr.create_group(store=str(p), attributes={"complete": False, "schema_version": 1})
    from paintlight.errors import InputError

    with pytest.raises(InputError, match="incomplete"):
        open_capture(p)
    assert list_captures(tmp_path) == []


def test_bad_tile_and_limit_are_usage_errors(tmp_path):
    make_capture(tmp_path / "coll" / "c")
    r = run_ingest(tmp_path / "coll", tmp_path / "home", "--tile", "3")
    assert r.exit_code == 2 and "tile size must be" in r.stderr
    r = run_ingest(tmp_path / "coll", tmp_path / "home", "--max-pixels", "0")
    assert r.exit_code == 2 and "max_pixels must be positive" in r.stderr
    assert not (tmp_path / "home").exists()


@pytest.mark.realdata
def test_real_captures(tmp_path):
    if not REALRTI.is_dir():
        pytest.skip(f"real captures not found at {REALRTI} (set PAINTLIGHT_REALRTI)")
    from workflow.ingest import ingest_collection

    results = {r.id: r for r in ingest_collection(REALRTI, tmp_path / "home")}
    for cid in ("item5", "item6", "item10"):
        assert results[cid].status == "written", results[cid].message
        s = open_capture(capture_store_path(tmp_path / "home", cid))
        lp = (REALRTI / cid / "dirs.lp").read_text().split()
        k = int(lp[0])
        assert s.shape[2:] == (k, 3) and len(s.attrs["image_files"]) == k
        first, info = read_image(REALRTI / cid / s.attrs["image_files"][0])
        assert s.shape[:2] == first.shape[:2]
        np.testing.assert_allclose(np.linalg.norm(s.light_dirs_nominal(), axis=1), 1.0, rtol=1e-6)
        rows, cols = tile_grid(s.shape[0], s.shape[1], s.tile)[-1].slices
        j = k // 2
        img, _ = read_image(REALRTI / cid / s.attrs["image_files"][j])
        np.testing.assert_array_equal(s.read_tile(rows, cols)[:, :, j], img[rows, cols])
        assert s.attrs["colorspace"] == "srgb" and s.attrs["saturation"] == 255
    assert results["item5"].revision != results["item6"].revision
    # item7's dome has a light a hair below the horizon (z = -0.001191, line 18): refused by name.
    bad = results["item7"]
    assert bad.status == "error" and bad.error.line == 18 and "below the horizon" in bad.message
    assert not capture_store_path(tmp_path / "home", "item7").exists()
    again = {r.id: r.status for r in ingest_collection(REALRTI, tmp_path / "home")}
    assert again == {"item5": "unchanged", "item6": "unchanged", "item10": "unchanged", "item7": "error"}


def test_synth_collection_ingests_whole(tmp_path):
    coll, home = tmp_path / "demo", tmp_path / "home"
    r = CliRunner().invoke(main, ["synth", str(coll), "--size", "40", "30", "--seed", "1"])
    assert r.exit_code == 0, r.output
    r = run_ingest(coll, home, "--tile", "16")
    assert r.exit_code == 0, r.output
    assert list_captures(home) == ["dome", "oil", "watercolour"]
    want = {
        "oil": ("uint8", "positions", 43),
        "watercolour": ("uint8", "positions", 36),
        "dome": ("uint16", "directions", 48),
    }
    for cid, (dtype, kind, k) in want.items():
        s = open_capture(capture_store_path(home, cid))
        assert (s.attrs["dtype"], s.attrs["light_kind"], s.shape) == (dtype, kind, (30, 40, k, 3))
        rows, cols = tile_grid(s.shape[0], s.shape[1], s.tile)[-1].slices
        img, _ = read_image(coll / cid / s.attrs["image_files"][k - 1])
        np.testing.assert_array_equal(s.read_tile(rows, cols)[:, :, k - 1], img[rows, cols])
    oil = open_capture(capture_store_path(home, "oil"))
    assert oil.attrs["metadata"]["medium"] == "oil" and oil.attrs["width_mm"] == 400.0
    np.testing.assert_allclose(np.linalg.norm(oil.attrs["lights"], axis=1), 1000.0, rtol=1e-6)
    assert not (coll.parent / "demo.truth" / "oil.npz").is_relative_to(coll)


@pytest.mark.realdata
def test_real_item7_ingests_with_horizon_lights_dropped(tmp_path):
    if not (REALRTI / "item7").is_dir():
        pytest.skip(f"real capture item7 not found at {REALRTI / 'item7'} (set PAINTLIGHT_REALRTI)")
    home = tmp_path / "home"
    r = run_ingest(REALRTI / "item7", home, "--drop-below-horizon")
    assert r.exit_code == 0, r.stderr
    assert "left out below the horizon" in r.output and "line 18" in r.output
    s = open_capture(capture_store_path(home, "item7"))
    k_file = int((REALRTI / "item7" / "dirs.lp").read_text().split()[0])
    dropped = s.attrs["dropped_lights"]
    assert len(dropped) >= 1 and s.shape[2] == k_file - len(dropped)
    assert (s.light_dirs_nominal()[:, 2] > 0).all()


@pytest.mark.parametrize("threads, band_bytes, staging, suffix", [
    ("1", None, "memory", ".png"), ("3", 1, "memory", ".png"), ("1", None, "file", ".png"),
    ("3", 1, "file", ".png"), ("2", None, "memory", ".jpg"), ("2", None, "file", ".jpg"),
])
def test_store_is_the_same_whatever_the_threads_band_size_and_staging(
        tmp_path, monkeypatch, threads, band_bytes, staging, suffix):
    """Decoding in threads, cutting bands by column groups and staging in memory (a JPEG decoded
    in place there) or in a file change nothing in the stored pixels."""
    import workflow.ingest as ing

    coll = tmp_path / "coll"
    cap = make_capture(coll / "c", n=6, size=(37, 53), seed=12, suffix=suffix)
    monkeypatch.setenv("PAINTLIGHT_INGEST_THREADS", threads)
    monkeypatch.setenv("PAINTLIGHT_INGEST_MEMORY", "0" if staging == "file" else str(1 << 30))
    made = []  # which staging area the ingest used
    for name in ("_MemoryImages", "_StagedImages"):
        original = getattr(ing, name).__init__

        def recording_init(self, *args, _original=original, _name=name):
            made.append(_name)
            _original(self, *args)

        monkeypatch.setattr(getattr(ing, name), "__init__", recording_init)
    if band_bytes is not None:  # one tile column per read: the per-row read path
        monkeypatch.setattr(ing, "BAND_BYTES", band_bytes)
    r = run_ingest(coll, tmp_path / "home", "--tile", "16")
    assert r.exit_code == 0, r.output
    s = open_capture(capture_store_path(tmp_path / "home", "c"))
    full = np.stack([read_image(cap / n)[0] for n in s.attrs["image_files"]], axis=2)
    np.testing.assert_array_equal(s.images[:, :], full)
    assert s.images.chunks == (16, 16, 6, 3)
    # every chunk is on disk and listed (none left out as "all fill value")
    chunk_files = [p for p in (s.path / "images" / "c").rglob("*") if p.is_file()]
    assert len(chunk_files) == 3 * 4
    assert not list((tmp_path / "home" / "captures").glob(".staging/*"))
    assert made == ["_MemoryImages" if staging == "memory" else "_StagedImages"]


def test_8bit_store_is_compressed_only_where_it_pays(tmp_path):
    """Noise-like photographs are stored as they are (with their crc32c), smooth ones with zstd;
    either reads back the same pixels."""
    from catalog import integrity

    coll = tmp_path / "coll"
    make_capture(coll / "noisy", n=6, size=(40, 56), seed=3)  # random pixels: incompressible
    smooth = coll / "smooth"
    smooth.mkdir(parents=True)
    yy, xx = np.mgrid[0:40, 0:56]
    lines = ["6"]
    for k in range(6):
        # flat patches: 8-bit values that repeat, as a smooth synthetic painting's do
        img = np.stack([xx // 8 * 20 + k, yy // 8 * 30 + k, (xx + yy) // 16 * 10 + 2 * k], axis=-1)
        img = img.astype(np.uint8)
        write_image(smooth / f"img{k:02d}.png", img)
        a = 2 * np.pi * k / 6
        lines.append(f"img{k:02d}.png {0.5 * np.cos(a):.6f} {0.5 * np.sin(a):.6f} 0.8")
    (smooth / "lights.lp").write_text("\n".join(lines) + "\n")
    r = run_ingest(coll, tmp_path / "home", "--tile", "16")
    assert r.exit_code == 0, r.output
    for cid, codecs in (("noisy", ["bytes", "crc32c"]), ("smooth", ["bytes", "zstd", "crc32c"])):
        path = capture_store_path(tmp_path / "home", cid)
        meta = json.loads((path / "images" / "zarr.json").read_text())
        assert [c["name"] for c in meta["codecs"]] == codecs
        s = open_capture(path)
        full = np.stack([read_image(coll / cid / n)[0] for n in s.attrs["image_files"]], axis=2)
        np.testing.assert_array_equal(s.images[:, :], full)
    assert integrity.verify_store(capture_store_path(tmp_path / "home", "noisy")).ok


def test_memory_staging_budget(monkeypatch):
    """Memory staging takes at most MEMORY_STAGING_BYTES and a quarter of the available memory;
    the environment variable overrides both, and a bad value is one clear error."""
    import workflow.ingest as ing

    monkeypatch.delenv("PAINTLIGHT_INGEST_MEMORY", raising=False)
    monkeypatch.setattr(ing, "_available_memory", lambda: 4 << 30)
    assert ing.staging_memory_bytes() == 1 << 30
    monkeypatch.setattr(ing, "_available_memory", lambda: 64 << 30)
    assert ing.staging_memory_bytes() == ing.MEMORY_STAGING_BYTES
    monkeypatch.setattr(ing, "_available_memory", lambda: None)
    assert ing.staging_memory_bytes() == ing.MEMORY_STAGING_BYTES
    monkeypatch.setenv("PAINTLIGHT_INGEST_MEMORY", "12345")
    assert ing.staging_memory_bytes() == 12345
    for bad in ("lots", "-1"):
        monkeypatch.setenv("PAINTLIGHT_INGEST_MEMORY", bad)
        with pytest.raises(InputError, match="PAINTLIGHT_INGEST_MEMORY"):
            ing.staging_memory_bytes()


def test_bad_thread_setting_is_one_clear_error(tmp_path, monkeypatch):
    make_capture(tmp_path / "coll" / "c", n=6, seed=13)
    monkeypatch.setenv("PAINTLIGHT_INGEST_THREADS", "many")
    r = run_ingest(tmp_path / "coll", tmp_path / "home")
    assert r.exit_code == 2 and "PAINTLIGHT_INGEST_THREADS" in r.output
    assert not (tmp_path / "home" / "captures" / "c.zarr").exists()
