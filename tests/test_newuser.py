"""What a new user following the README trips over: the home, selection, lights, names, the docs.

Each test drives a command (``make``, ``workflow``, ``catalog``) the way the README tells a user to,
on tiny synthetic captures, and checks what it wrote, printed and returned.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from bench.pipeline import store_from_synth
from catalog.api import Catalog
from catalog.cli import main as catalog_main
from paintlight.lightcheck import FAR_ANGLE_DEG
from paintlight.synth import make_dome, make_oil
from tests.catalog_support import make_asset, record
from workflow.cli import main as workflow_main
from workflow.evaluate_charts import chart_psnr_vs

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
needs_make = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")


def one_line_error(res, *needles):
    assert res.exit_code == 2, (res.exit_code, res.output)
    err = res.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    for n in needles:
        assert n in err, err
    return err


def make_cmd(*args, cwd, env_home=None):
    """``make -f REPO/Makefile ...`` from ``cwd``, using this interpreter's environment as the venv."""
    env = {k: v for k, v in os.environ.items() if k != "PAINTLIGHT_HOME"}
    if env_home is not None:
        env["PAINTLIGHT_HOME"] = str(env_home)
    return subprocess.run(
        ["make", "-s", "-f", str(REPO / "Makefile"), "-o", ".venv/.installed", f"BIN={BIN}", *args],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )


# ------------------------------------------------------------------------------ 1, 2, 8: make


@needs_make
def test_make_help_shows_values_not_variable_names(tmp_path):
    res = make_cmd("help", "PAINTLIGHT_HOME=/data/pl", cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert "$(" not in res.stdout
    lines = {line.split()[1]: line for line in res.stdout.splitlines()}
    assert "/data/pl/captures/" in lines["ingest"]
    assert "never /data/pl" in lines["clean"]
    assert "bench-results/*.json" in lines["bench"]
    assert "WORKERS=2" in lines["run"]


@needs_make
def test_make_ingest_writes_into_paintlight_home_from_env_or_command_line(tmp_path):
    coll = tmp_path / "coll"
    res = CliRunner().invoke(workflow_main, ["synth", str(coll), "--size", "24", "18"])
    assert res.exit_code == 0, res.output
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    res = make_cmd("ingest", f"COLLECTION={coll}", cwd=cwd, env_home=tmp_path / "env-home")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in (tmp_path / "env-home" / "captures").glob("*.zarr")) == [
        "dome.zarr", "oil.zarr", "watercolour.zarr"]
    res = make_cmd("ingest", f"COLLECTION={coll}", f"PAINTLIGHT_HOME={tmp_path / 'arg-home'}", cwd=cwd)
    assert res.returncode == 0, res.stderr
    assert len(list((tmp_path / "arg-home" / "captures").glob("*.zarr"))) == 3
    assert list(cwd.iterdir()) == []  # nothing went to ./paintlight-data


@needs_make
def test_make_demo_keeps_its_collection_under_demo_output():
    res = make_cmd("-n", "demo", cwd=REPO)
    assert res.returncode == 0, res.stderr
    synth = [line for line in res.stdout.splitlines() if " synth " in line]
    assert len(synth) == 1 and synth[0].split()[2] == "demo-output/collection"
    commands = [line for line in res.stdout.splitlines() if line.startswith(str(BIN))]
    assert len(commands) >= 8 and not any("--home" in c for c in commands)  # make exports PAINTLIGHT_HOME
    ignored = subprocess.run(["git", "check-ignore", "demo-output/collection", "demo-collection/"],
                             cwd=REPO, capture_output=True, text=True, timeout=30)
    assert ignored.stdout.split() == ["demo-output/collection", "demo-collection/"]


def test_pyproject_licence_is_an_spdx_string():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"
    assert any(d.startswith("matplotlib") for d in project["dependencies"])  # evaluate draws charts


# ------------------------------------------------------------------------------ 3, 9: workflow run


def run(home, *args):
    return CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--serial", *map(str, args)])


def run_json(home, *args) -> dict:
    res = run(home, "--json", *args)
    assert res.exit_code == 0, res.output
    return {c["id"]: c for c in json.loads(res.stdout)["captures"]}


def test_run_only_the_named_captures_and_name_an_older_version(tmp_path):
    home = tmp_path / "home"
    store_from_synth(home, make_oil(40, 30, seed=1), 32)
    store_from_synth(home, make_dome(30, 24, seed=2), 32)
    first = run_json(home, "oil", "--components", "2")
    assert list(first) == ["oil"] and first["oil"]["status"] == "published"
    with Catalog(home) as cat:
        assert cat.ids() == ["oil"]
    run_json(home, "dome", "--components", "2")
    second = run_json(home, "oil", "--components", "3")
    assert second["oil"]["version"] == 2
    # every capture, the first settings again: oil's version 1 has them, dome's latest has them
    res = run(home, "--components", "2", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["published"] == 0 and out["matches_older"] == 1 and out["up_to_date"] == 1
    by_id = {c["id"]: c for c in out["captures"]}
    assert (by_id["oil"]["status"], by_id["oil"]["version"]) == ("matches older", 1)
    assert (by_id["dome"]["status"], by_id["dome"]["version"]) == ("up to date", 1)
    res = run(home, "oil", "--components", "2")
    assert res.exit_code == 0, res.output
    assert "oil: version 1 already has this capture revision and these settings" in res.stderr
    assert "workflow run --refit oil" in res.stderr
    assert res.stdout.splitlines()[1].split()[:2] == ["oil", "matches"]
    with Catalog(home) as cat:
        assert cat.versions("oil") == [1, 2] and cat.versions("dome") == [1]
    one_line_error(run(home, "nope"), "no ingested capture nope", "ingested: dome, oil")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--serial", "--workers", "3"], "--serial and --workers exclude each other"),
        (["--scheduler", "tcp://127.0.0.1:9", "--workers", "3"],
         "--scheduler and --workers exclude each other"),
        (["--serial", "--scheduler", "tcp://127.0.0.1:9"], "--serial and --scheduler exclude each other"),
        (["--components", "2", "--target-rms", "3"], "--components and --target-rms exclude each other"),
    ],
)
def test_contradictory_run_flags_are_refused_before_anything_happens(tmp_path, args, message):
    home = tmp_path / "home"
    res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), *args])
    one_line_error(res, message)
    assert not home.exists()


# ------------------------------------------------------------------------------ 4: render lights


@pytest.fixture()
def lights_home(tmp_path):
    """``dome``: directions on an arc in the x-z plane; ``arc``: the same lights as positions 900 mm away."""
    home = tmp_path / "home"
    with Catalog(home) as cat:
        cat.write_asset("dome", make_asset(seed=1), record(seed=1))
        a = make_asset(seed=2)
        a.light_kind, a.light_positions_mm = "positions", a.light_dirs.astype(np.float64) * 900.0
        cat.write_asset("arc", a, record(seed=2))
    return home


def render(home, asset_id, light, out):
    return CliRunner().invoke(catalog_main, ["render", asset_id, "--light", light, "-o", str(out),
                                             "--home", str(home)])


def test_render_refuses_a_light_below_the_horizon(lights_home, tmp_path):
    out = tmp_path / "x.png"
    one_line_error(render(lights_home, "dome", "0.5,0.5,-0.2", out), "below the horizon", "e.g. 0,0,1")
    one_line_error(render(lights_home, "arc", "100,0,-50", out), "below the painting's plane")
    assert not out.exists()


def test_render_refuses_a_direction_given_to_a_positions_capture(lights_home, tmp_path):
    out = tmp_path / "x.png"
    err = one_line_error(render(lights_home, "arc", "0.6,0,0.8", out), "positions in mm",
                         "900 to 900 mm away")
    assert "--light 540,0,720" in err  # the same direction at the captured distance
    assert not out.exists()
    res = render(lights_home, "arc", "540,0,720", out)
    assert res.exit_code == 0 and res.stderr == "" and out.exists()


def test_render_warns_once_for_a_light_far_from_the_captured_ones(lights_home, tmp_path):
    # the captured lights lie in the x-z plane; (0, 0.95, 0.32) is 72 degrees from the nearest
    res = render(lights_home, "dome", "0,0.9,0.3", tmp_path / "far.png")
    assert res.exit_code == 0, res.output
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("warning: ")
    angle = float(re.search(r"is (\d+) degrees", res.stderr).group(1))
    assert angle == pytest.approx(np.degrees(np.arccos(0.3 / np.hypot(0.9, 0.3))), abs=0.5)
    assert angle > FAR_ANGLE_DEG
    assert (tmp_path / "far.png").exists()
    res = render(lights_home, "arc", "0,0,5000", tmp_path / "distant.png")
    assert res.exit_code == 0 and "far outside the captured 900 to 900 mm" in res.stderr
    res = render(lights_home, "dome", "0.3,0,0.95", tmp_path / "near.png")
    assert res.exit_code == 0 and res.stderr == ""


# ------------------------------------------------------------------------------ 5: export names


def test_export_png_to_a_png_name_writes_prefixed_files_beside_it(lights_home, tmp_path):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    args = ["export", "dome", "--format", "png", "-o", str(out_dir / "item6.png"), "--home", str(lights_home)]
    res = CliRunner().invoke(catalog_main, args)
    assert res.exit_code == 0, res.output
    names = sorted(p.name for p in out_dir.iterdir())
    assert names == ["item6.index.json", "item6.kd.png", "item6.ks.png", "item6.lobe.png",
                     "item6.normal.png", "item6.relit.png", "item6.shininess.png"]
    index = json.loads((out_dir / "item6.index.json").read_text())
    assert sorted(index["files"]) == [n for n in names if n.endswith(".png")]
    with Image.open(out_dir / "item6.kd.png") as im:
        assert np.asarray(im).shape == (6, 9, 3)
    # again: every name exists, so nothing is written and the files are untouched
    before = {p.name: p.stat().st_mtime_ns for p in out_dir.iterdir()}
    one_line_error(CliRunner().invoke(catalog_main, args), "would overwrite 7 existing file(s)")
    assert {p.name: p.stat().st_mtime_ns for p in out_dir.iterdir()} == before


def test_export_help_points_at_documentation_not_a_module():
    res = CliRunner().invoke(catalog_main, ["export", "--help"])
    assert res.exit_code == 0
    assert "catalog.exr" not in res.stdout and "docs/catalog.md" in res.stdout
    assert "NAME.<map>.png" in res.stdout


# ------------------------------------------------------------------------------ 6: docs and --help

COMMAND = re.compile(r"^(?:\.venv/bin/)?(workflow|catalog)\s+([a-z]+)\b(.*)$")
FLAG = re.compile(r"(?<![\w-])(--?[A-Za-z][\w-]*)")


def documented_commands(text: str) -> list[tuple[str, str, str]]:
    """``(tool, subcommand, rest of the usage)`` for every command line a markdown page names.

    In fenced blocks a command line goes on through its indented continuation lines; in prose,
    each backtick span that starts with ``workflow`` or ``catalog`` is one command.
    """
    found = []
    blocks = text.split("```")
    for i, block in enumerate(blocks):
        if i % 2:  # inside a fence
            current = None
            for line in block.splitlines()[1:]:
                m = COMMAND.match(line.strip())
                if m and not line.startswith((" ", "\t")):
                    current = [m[1], m[2], m[3]]
                    found.append(current)
                elif current is not None and line.startswith((" ", "\t")) and line.strip():
                    current[2] += " " + line.strip()
                else:
                    current = None
        else:
            for span in re.findall(r"`([^`\n]+)`", block):
                m = COMMAND.match(span.strip())
                if m:
                    found.append([m[1], m[2], m[3]])
    return [tuple(f) for f in found]


@pytest.mark.parametrize("page", ["README.md", "docs/catalog.md", "docs/architecture.md"])
def test_every_flag_the_docs_name_is_in_the_commands_help(page):
    mains = {"workflow": workflow_main, "catalog": catalog_main}
    commands = documented_commands((REPO / page).read_text())
    assert commands, page
    helps, missing = {}, []
    for tool, sub, usage in commands:
        if (tool, sub) not in helps:
            res = CliRunner().invoke(mains[tool], [sub, "--help"])
            assert res.exit_code == 0, f"{page}: `{tool} {sub}` is not a command ({res.output.strip()})"
            helps[tool, sub] = set(FLAG.findall(res.stdout))
        for flag in FLAG.findall(usage.replace("\\|", "|")):
            if flag not in helps[tool, sub]:
                missing.append(f"{tool} {sub} {flag}")
    assert not missing, f"{page} names flags that --help does not list: {missing}"


def test_the_docs_check_catches_a_flag_that_does_not_exist():
    text = "Run `workflow run --serial --turbo`.\n\n```\ncatalog render ID --light X,Y,Z\n    [--glow]\n```\n"
    assert documented_commands(text) == [("workflow", "run", " --serial --turbo"),
                                         ("catalog", "render", " ID --light X,Y,Z [--glow]")]


def test_readme_says_which_commands_take_home():
    helps = {(tool, sub): CliRunner().invoke(m, [sub, "--help"]).stdout
             for tool, m in (("workflow", workflow_main), ("catalog", catalog_main))
             for sub in m.list_commands(None)}
    without = sorted(f"{t} {s}" for (t, s), h in helps.items() if "--home" not in h)
    assert without == ["workflow calibrate", "workflow evaluate", "workflow synth"]
    readme = " ".join((REPO / "README.md").read_text().split())
    assert "`workflow synth`, `workflow calibrate` and `workflow evaluate` work on a collection" in readme


# ------------------------------------------------------------------------------ 7: real captures


def test_real_capture_tests_read_paintlight_realrti(tmp_path):
    elsewhere = tmp_path / "copy-of-realrti"
    env = {**os.environ, "PAINTLIGHT_REALRTI": str(elsewhere)}
    res = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-m", "realdata", "-p", "no:cacheprovider", "-rs",
         str(REPO / "tests" / "test_ingest.py")],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    skips = [line for line in res.stdout.splitlines() if line.startswith("SKIPPED")]
    assert len(skips) == 2 and all(str(elsewhere) in line for line in skips), res.stdout


# ------------------------------------------------------------------------------ 10: chart labels


def test_psnr_chart_labels_methods_in_one_legend_and_never_on_the_points(tmp_path, monkeypatch):
    import matplotlib.figure

    rows = [
        {"method": "ptm", "bytes_per_pixel": 18.0, "heldout_psnr": 30.0},
        {"method": "paper", "bytes_per_pixel": 25.0, "heldout_psnr": 36.0},
        {"method": "auto", "bytes_per_pixel": 25.0, "heldout_psnr": 36.0},  # the same point as paper
        {"method": "paper+k16", "bytes_per_pixel": 41.0, "heldout_psnr": 35.5},
        {"method": "hsh3", "bytes_per_pixel": 27.0, "heldout_psnr": 31.0},
    ]
    rows = [{**r, "capture": "c"} for r in rows]
    seen = {}
    real_savefig = matplotlib.figure.Figure.savefig

    def keep(fig, *a, **kw):
        seen["fig"] = fig
        return real_savefig(fig, *a, **kw)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    out = chart_psnr_vs(rows, "bytes_per_pixel", "bytes per pixel", tmp_path / "c.png")
    fig = seen["fig"]
    # no text on the axes (labels there overprint when methods coincide), one legend entry per method
    assert all(not ax.texts for ax in fig.axes)
    labels = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    assert labels == ["ptm", "paper", "auto", "paper+k16", "hsh3", "Pareto front"]
    with Image.open(out) as im:
        assert im.size[0] > 300
