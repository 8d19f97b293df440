"""The ``catalog`` command: exit codes, one-line errors, JSON fields, render and export files."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from catalog import db
from catalog.api import Catalog
from catalog.cli import main
from catalog.exr import read_exr
from paintlight import render as prender
from paintlight.color import encode, to_uint8
from tests.catalog_support import make_asset, record


def run(home, *args):
    result = CliRunner().invoke(main, [*map(str, args), "--home", str(home)])
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


def assert_one_line_error(result, *needles):
    assert result.exit_code == 2, (result.exit_code, result.output)
    err = result.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in result.output, err
    for n in needles:
        assert n in err, err


@pytest.fixture()
def home(tmp_path):
    h = tmp_path / "home"
    cat = Catalog(h)
    md = {"title": "Girl", "artist": "Vermeer", "year": 1665, "medium": "oil"}
    cat.write_asset("oil", make_asset(seed=1, metadata=md), record(seed=1, fit_rms=4.5))
    cat.write_asset("oil", make_asset(seed=2, metadata=md), record(seed=2, fit_rms=3.5))
    diffuse = make_asset(seed=3, model="diffuse", M=0, metadata={"title": "Sea", "medium": "watercolour"})
    diffuse.residual_mean = None  # pure Lambert: renders are known in closed form
    cat.write_asset("water", diffuse, record(seed=3, fit_rms=2.0))
    cat.close()
    return h


def test_list_show_history_json(home):
    r = run(home, "list", "--json")
    assert r.exit_code == 0
    rows = json.loads(r.stdout)
    assert [(d["id"], d["version"], d["n_versions"]) for d in rows] == [("oil", 2, 2), ("water", 1, 1)]

    d = json.loads(run(home, "show", "oil", "--json").stdout)
    for key in (
        "id",
        "version",
        "created",
        "model",
        "components",
        "metrics",
        "inputs",
        "settings",
        "provenance",
        "metadata",
        "schema_version",
    ):
        assert key in d
    assert (d["id"], d["version"], d["model"], d["components"]) == ("oil", 2, "paper", 2)
    assert d["metrics"]["fit_rms"] == 3.5 and d["metrics"]["heldout_rms"] == 4.5
    assert d["metrics"]["bytes_per_pixel"] == 25.0 and d["metrics"]["fit_seconds"] == 1.5
    assert "heldout_ssim" not in d["metrics"]  # not measured: absent
    assert d["inputs"] == {"img01.png": f"{2:064x}"} and d["metadata"]["artist"] == "Vermeer"
    assert d["provenance"]["package_version"] == "0.1.0"

    d1 = json.loads(run(home, "show", "oil", "--version", "1", "--json").stdout)
    assert d1["version"] == 1 and d1["metrics"]["fit_rms"] == 4.5
    h = json.loads(run(home, "history", "oil", "--json").stdout)
    assert [x["version"] for x in h] == [1, 2]
    text = run(home, "show", "oil").stdout
    assert "oil v2" in text and "fit_rms: 3.5000" in text


def test_tag_then_version_name_everywhere(home):
    r = run(home, "tag", "oil", "1", "spring")
    assert r.exit_code == 0 and "spring -> v1" in r.stdout
    assert json.loads(run(home, "show", "oil", "--version", "spring", "--json").stdout)["version"] == 1
    assert_one_line_error(run(home, "tag", "oil", "2", "spring"), "already names version 1")
    assert run(home, "tag", "oil", "2", "spring", "--force").exit_code == 0
    assert json.loads(run(home, "show", "oil", "--version", "spring", "--json").stdout)["version"] == 2
    assert_one_line_error(run(home, "tag", "oil", "1", "../../etc"), "invalid tag name")
    assert_one_line_error(run(home, "tag", "oil", "1", "v9"), "reads as a version")


def test_diff(home):
    r = run(home, "diff", "oil", "1", "2")
    assert r.exit_code == 0
    assert "metrics.fit_rms: 4.5000 -> 3.5000  (-1)" in r.stdout and "settings.seed: 1 -> 2" in r.stdout
    assert "input changed: img01.png" in r.stdout
    d = json.loads(run(home, "diff", "oil", "v1", "v2", "--json").stdout)
    assert d["metrics"]["fit_rms"] == {"from": 4.5, "to": 3.5, "delta": -1.0}
    assert d["changes"]["capture_revision"] == {"from": "rev1", "to": "rev2"}


def test_query_json_and_csv(home):
    r = run(home, "query", "--where", "medium", "=", "oil", "--where", "fit_rms", "<", "4", "--json")
    assert r.exit_code == 0
    assert [(d["id"], d["version"]) for d in json.loads(r.stdout)] == [("oil", 2)]
    r = run(home, "query", "--where", "fit_rms", "<", "5", "--all-versions", "--csv")
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert [(x["id"], x["version"], x["fit_rms"]) for x in rows] == [
        ("oil", "1", "4.5"),
        ("oil", "2", "3.5"),
        ("water", "1", "2.0"),
    ]
    r = run(home, "query", "--where", "medium", "=", "oil' OR '1'='1", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout) == []
    assert_one_line_error(
        run(home, "query", "--where", "colour", "=", "red"), "unknown field 'colour'", "fields:"
    )
    assert_one_line_error(run(home, "query", "--where", "fit_rms", "~", "1"), "unknown operator '~'")
    assert_one_line_error(
        run(home, "query", "--where", "fit_rms", "<", "1; DROP TABLE tags"), "is not a number"
    )
    assert_one_line_error(run(home, "query", "--json", "--csv"), "exclusive")


def test_unknown_and_hostile_names_exit_2(home, tmp_path):
    assert_one_line_error(run(home, "show", "nope"), "no asset 'nope'", "assets: oil, water")
    assert_one_line_error(run(home, "show", "oil", "--version", "7"), "no version 7 (versions 1-2)")
    assert_one_line_error(run(home, "show", "oil", "--version", "x' OR 1=1 --"), "no version or tag")
    assert_one_line_error(run(home, "show", "../../etc/passwd"), "invalid asset id")
    assert_one_line_error(run(home, "history", "a/b"), "invalid asset id")
    assert_one_line_error(run(tmp_path / "nowhere", "list"), "no catalog here")
    assert not (tmp_path / "nowhere").exists()


def test_corrupt_and_foreign_databases_exit_2(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / db.DB_NAME).write_bytes(b"\x00garbage" * 500)
    assert_one_line_error(run(tmp_path / "a", "list"), "not a SQLite database")
    import sqlite3

    (tmp_path / "b").mkdir()
    conn = sqlite3.connect(tmp_path / "b" / db.DB_NAME)
    conn.execute("CREATE TABLE orders (id INTEGER)")
    conn.commit()
    conn.close()
    assert_one_line_error(run(tmp_path / "b", "show", "oil"), "tables: orders")


def test_render_png_and_exr_match_paintlight_render(home, tmp_path):
    L = np.array([0.3, -0.2, 0.9])
    out = tmp_path / "relit.png"
    r = run(home, "render", "oil", "--light", "0.3,-0.2,0.9", "-o", out)
    assert r.exit_code == 0, r.output
    asset = Catalog(home).load_asset("oil")
    np.testing.assert_array_equal(np.asarray(Image.open(out)), prender.render_display(asset, L))
    exr = tmp_path / "relit.exr"
    assert run(home, "render", "oil", "--light", "0.3,-0.2,0.9", "--version", "1", "-o", exr).exit_code == 0
    channels, header = read_exr(exr)
    v1 = Catalog(home).load_asset("oil", 1)
    expect = prender.relight(v1, L)
    got = np.stack([channels[c] for c in "RGB"], axis=-1)
    np.testing.assert_array_equal(got, expect)
    assert header["paintlight_version"] == "1"


def test_render_of_a_lambertian_asset_is_kd_times_n_dot_l(home, tmp_path):
    """Known truth: no lobe, no residual: linear EXR = kd * max(N.L, 0); PNG = its sRGB encoding."""
    L = np.array([-0.4, 0.1, 0.8])
    Lu = L / np.linalg.norm(L)
    truth = make_asset(seed=3, model="diffuse", M=0).params
    expect = np.clip(truth["kd"] * np.maximum(truth["normal"] @ Lu, 0)[..., None], 0, 1)
    r = run(home, "render", "water", "--light", "-0.4,0.1,0.8", "-o", tmp_path / "w.exr")
    assert r.exit_code == 0, r.output
    channels, _ = read_exr(tmp_path / "w.exr")
    got = np.stack([channels[c] for c in "RGB"], axis=-1)
    assert np.abs(got - expect).max() < 2e-3  # kd and normal went through float16
    assert run(home, "render", "water", "--light", "-0.4,0.1,0.8", "-o", tmp_path / "w.png").exit_code == 0
    png = np.asarray(Image.open(tmp_path / "w.png")).astype(int)
    assert np.abs(png - to_uint8(encode(expect, "srgb")).astype(int)).max() <= 1


def test_failed_render_leaves_nothing(home, tmp_path):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    keep = out_dir / "keep.png"
    keep.write_bytes(b"old")
    assert_one_line_error(run(home, "render", "oil", "--light", "1,2", "-o", keep), "three numbers")
    assert_one_line_error(
        run(home, "render", "oil", "--light", "0,0,1", "-o", out_dir / "x.tif"), ".png or .exr"
    )
    assert_one_line_error(
        run(home, "render", "oil", "--light", "0,0,1", "--version", "9", "-o", keep), "no version 9"
    )
    # a render that fails half way (positions without the painting's size) keeps the old file
    cat = Catalog(home)
    a = make_asset(seed=5)
    a.light_kind, a.light_positions_mm = "positions", a.light_dirs * 500
    a.width_mm = None
    cat.write_asset("pos", a, record())
    assert_one_line_error(run(home, "render", "pos", "--light", "0,0,500", "-o", keep), "width_mm")
    assert keep.read_bytes() == b"old" and sorted(p.name for p in out_dir.iterdir()) == ["keep.png"]


def test_export_exr_named_channels(home, tmp_path):
    out = tmp_path / "maps.exr"
    r = run(home, "export", "oil", "--format", "exr", "-o", out)
    assert r.exit_code == 0, r.output
    channels, header = read_exr(out)
    assert sorted(channels) == sorted(
        [
            "kd.R",
            "kd.G",
            "kd.B",
            "ks.R",
            "ks.G",
            "ks.B",
            "normal.X",
            "normal.Y",
            "normal.Z",
            "shininess",
            "lobe",
        ]
    )
    asset = Catalog(home).load_asset("oil")
    np.testing.assert_array_equal(channels["kd.G"], asset.params["kd"][..., 1])
    np.testing.assert_array_equal(channels["normal.Z"], asset.params["normal"][..., 2])
    np.testing.assert_array_equal(channels["lobe"], asset.params["lobe"].astype(np.float32))
    assert all(c.dtype == np.float32 for c in channels.values())
    assert header["paintlight_model"] == "paper" and header["paintlight_asset"] == "oil"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_export_png_preview_set(home, tmp_path):
    out = tmp_path / "preview"
    assert run(home, "export", "oil", "--format", "png", "-o", out).exit_code == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["index.json", "kd.png", "ks.png", "lobe.png", "normal.png", "relit.png", "shininess.png"]
    asset = Catalog(home).load_asset("oil")
    kd = np.asarray(Image.open(out / "kd.png"))
    np.testing.assert_array_equal(kd, to_uint8(encode(asset.params["kd"], "srgb")))
    lobe = np.asarray(Image.open(out / "lobe.png"))
    np.testing.assert_array_equal(lobe, np.where(asset.params["lobe"] > 0, 255, 0))
    index = json.loads((out / "index.json").read_text())
    assert index["version"] == 2 and "normal.png" in index["files"]
    # an existing non-empty folder is refused, untouched
    assert_one_line_error(run(home, "export", "oil", "--format", "png", "-o", out), "not an empty folder")
    assert len(list(out.iterdir())) == 7


def test_export_ptm(home, tmp_path):
    Catalog(home).write_asset("arc8", make_asset(H=5, W=7, K=8, seed=8), record())  # a PTM needs >= 6 lights
    out = tmp_path / "arc8.ptm"
    r = run(home, "export", "arc8", "--format", "ptm", "-o", out)
    try:
        import catalog.ptm  # noqa: F401
    except ImportError:
        assert_one_line_error(r, "PTM export is not available")
        return
    assert r.exit_code == 0, r.output
    data = out.read_bytes()
    assert data.startswith(b"PTM_1.2\nPTM_FORMAT_RGB\n7\n5\n")
    header_len = len(b"\n".join(data.split(b"\n")[:6])) + 1
    assert len(data) - header_len == 5 * 7 * 3 * 6  # one byte per coefficient, 6 per channel
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "home") == ["arc8.ptm"]
    # too few lights: a clear error and no file
    assert_one_line_error(
        run(home, "export", "oil", "--format", "ptm", "-o", tmp_path / "oil.ptm"), "6 lights"
    )
    assert not (tmp_path / "oil.ptm").exists()


def test_cli_as_a_real_process(home):
    """The installed entry point: exit status and stderr from a separate process."""
    ok = subprocess.run(
        [sys.executable, "-m", "catalog.cli", "list", "--home", str(home)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ok.returncode == 0 and "oil" in ok.stdout and "water" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "catalog.cli", "show", "ghost", "--home", str(home)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no asset 'ghost'" in bad.stderr


LEAVER = """
import atexit, sys, click
from catalog.cliutil import run_then_leave

@click.command()
@click.argument("how")
def cli(how):
    atexit.register(lambda: print("exit handler ran", flush=True))
    sys.stdout.write("output without a newline")  # left in the buffer: the leaving flushes it
    if how == "fail":
        raise RuntimeError("an internal failure")
    if how == "status":
        raise SystemExit(3)

run_then_leave(cli)
"""


@pytest.mark.parametrize("how, status", [("ok", 0), ("status", 3), ("fail", 1)])
def test_console_scripts_leave_with_the_commands_status_after_every_exit_handler(tmp_path, how, status):
    """`workflow` and `catalog` end through run_then_leave: no interpreter teardown, nothing lost."""
    script = tmp_path / "leaver.py"
    script.write_text(LEAVER)
    r = subprocess.run([sys.executable, str(script), how], capture_output=True, text=True, timeout=60)
    assert r.returncode == status, r.stderr
    # the exit handler registered during the command ran, and the unterminated output was flushed
    assert r.stdout == "output without a newline" + "exit handler ran\n"
    assert ("RuntimeError: an internal failure" in r.stderr) == (how == "fail")
