"""The held-out evaluation: orderings that must hold on known synthetic truth, and its outputs.

Small captures (64 x 48) so the whole file runs in well under a minute on two cores.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from paintlight import synth
from workflow import evaluate as ev
from workflow import evaluate_stress as st

W, H = 64, 48


@pytest.fixture(scope="module")
def result():
    caps = [ev.from_synth(synth.make_oil(W, H, seed=1)), ev.from_synth(synth.make_watercolour(W, H, seed=1))]
    specs = ev.parse_methods(["ptm", "hsh3", "paper", "auto"], [0, 4, "sel"])
    return ev.run_evaluation(caps, specs, fig12_components=(0, 1, 2, 4, 8))


def _row(result, capture, method):
    rows = [r for r in result["results"] if r["capture"] == capture and r["method"] == method]
    assert len(rows) == 1, f"expected one {method} row on {capture}"
    assert rows[0]["error"] is None, rows[0]["error"]
    return rows[0]


def _selected(result, capture, model):
    rows = [r for r in result["results"] if r["capture"] == capture and r["model"] == model and r["selected"]]
    assert len(rows) == 1
    return rows[0]


def test_protocol_holds_out_every_sixth_light_from_index_two(result):
    oil = next(c for c in result["captures"] if c["id"] == "oil")
    assert oil["n_lights"] == 43
    assert oil["heldout_lights"] == [2, 8, 14, 20, 26, 32, 38]
    r = _row(result, "oil", "paper")
    assert (r["n_train"], r["n_test"]) == (36, 7)


def test_oil_paper_with_residuals_beats_ptm_on_heldout_lights(result):
    # PTM's biquadratic cannot make a narrow highlight: the lobe model must win on the oil
    paper_k = _row(result, "oil", "paper+k4")
    for ptm in ("ptm", "ptm+k4"):
        assert paper_k["heldout_psnr"] > _row(result, "oil", ptm)["heldout_psnr"] + 3.0
    assert paper_k["heldout_rms"] < _row(result, "oil", "ptm")["heldout_rms"]


def test_watercolour_auto_costs_no_more_bytes_than_paper_at_equal_accuracy(result):
    auto = _selected(result, "watercolour", "auto")
    paper = _selected(result, "watercolour", "paper")
    assert auto["bytes_per_pixel"] <= paper["bytes_per_pixel"]
    assert auto["heldout_psnr"] >= paper["heldout_psnr"] - 0.5
    # the watercolour has no specular at all: auto must drop the lobe almost everywhere
    assert auto["lobe_frac"] < 0.05


def test_bytes_per_pixel_follow_the_catalog_definition(result):
    # paper family: kd, ks, normal as float16 (2 * 9), shininess float32 (4), lobe uint8 (1): 23 + M
    for m, k in (("paper", 0), ("paper+k4", 4)):
        assert _row(result, "oil", m)["bytes_per_pixel"] == 23 + k
    # PTM: 6 float32 coefficients per channel
    assert _row(result, "oil", "ptm")["bytes_per_pixel"] == 6 * 3 * 4


def test_fig12_curve_agrees_with_the_per_method_renders(result):
    # component_curve (one pass) and relight (one render per light) are two routes to the same
    # number: they must agree for every count that both computed
    f = next(e for e in result["fig12"] if e["capture"] == "oil")
    assert f["model"] == "paper"
    assert f["components"][:3] == [0, 1, 2]
    for k, rms in zip(f["components"], f["heldout_rms"], strict=True):
        rows = [
            r
            for r in result["results"]
            if r["capture"] == "oil" and r["model"] == "paper" and r["components"] == k
        ]
        if rows:
            assert rows[0]["heldout_rms"] == pytest.approx(rms, rel=1e-3, abs=1e-3)
    # more residual components never fit the training lights worse
    assert np.all(np.diff(f["train_rms"]) <= 1e-6)


def test_pareto_front():
    pts = [(23, 40.0), (27, 41.0), (72, 30.0), (48, 41.0), (30, 45.0), (23, 39.0)]
    assert ev.pareto_front(pts) == [0, 1, 4]


def test_outputs_have_the_documented_fields(result, tmp_path):
    files = ev.write_outputs(result, tmp_path)
    names = ("results.json", "results.csv", "psnr_vs_bytes.png", "psnr_vs_time.png", "fig12_components.png")
    for name in names:
        p = tmp_path / name
        assert p.is_file() and p.stat().st_size > 0, name
    assert set(files) == {"json", "csv", "psnr_vs_bytes", "psnr_vs_time", "fig12"}
    data = json.loads((tmp_path / "results.json").read_text())
    for key in ("schema_version", "protocol", "machine", "captures", "results", "fig12", "summary", "fields"):
        assert key in data
    assert data["fields"] == list(ev.RESULT_FIELDS)
    assert all(set(r) == set(ev.RESULT_FIELDS) for r in data["results"])
    with (tmp_path / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(ev.RESULT_FIELDS)
    assert len(rows) == len(data["results"])
    s = next(s for s in data["summary"] if s["capture"] == "oil")
    assert s["best_classic"] in ("ptm", "hsh3")
    assert s["margin_db"] == pytest.approx(s["best_psnr"] - s["best_classic_psnr"])


def test_stress_fewer_lights_than_parameters_is_a_recorded_failure(tmp_path):
    specs = ev.parse_methods(["ptm", "paper"], [0])
    res = st.run_stress(specs, width=32, height=24, sweeps=["lights"], quick=True)
    six = [r for r in res["conditions"] if r["sweep"] == "lights" and r["value"] == 6]
    ptm6 = next(r for r in six if r["method"] == "ptm")
    # 6 lights, one held out: 5 equations for PTM's 6 coefficients per channel
    assert ptm6["failed"] and ptm6["error"]
    full = next(r for r in res["conditions"] if r["value"] == 48 and r["method"] == "paper")
    assert full["heldout_psnr"] is not None and not full["failed"]
    files = st.write_stress(res, tmp_path)
    assert (tmp_path / "stress_lights.png").is_file() and "stress_csv" in files
    assert res["failure_rates"]["lights"]["ptm"] >= 1 / 3


def test_command_quick_on_a_written_collection(tmp_path):
    # the path `make demo` takes: files on disk -> workflow.capture -> evaluation -> charts
    from click.testing import CliRunner

    from workflow.cli import main
    from workflow.cmd_synth import write_capture

    coll = tmp_path / "coll"
    write_capture(synth.make_oil(48, 36, seed=2), coll / "oil")
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main, ["evaluate", str(coll), "--quick", "--quiet", "--methods", "ptm,paper", "-o", str(out)]
    )
    assert res.exit_code == 0, res.output
    for name in (
        "results.json",
        "results.csv",
        "psnr_vs_bytes.png",
        "psnr_vs_time.png",
        "fig12_components.png",
    ):
        assert (out / name).is_file(), name
    data = json.loads((out / "results.json").read_text())
    methods = {r["method"] for r in data["results"]}
    assert {"ptm", "paper"} <= methods
    # read back from 8-bit PNG files, the oil still ranks the lobe model above PTM
    by = {r["method"]: r for r in data["results"]}
    assert by["paper"]["heldout_psnr"] > by["ptm"]["heldout_psnr"]
    assert "oil: best" in res.output


def test_command_rejects_bad_input(tmp_path):
    from click.testing import CliRunner

    from workflow.cli import main

    res = CliRunner().invoke(main, ["evaluate", str(tmp_path / "missing"), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "collection folder not found" in res.output
    (tmp_path / "c").mkdir()
    res = CliRunner().invoke(
        main, ["evaluate", str(tmp_path / "c"), "--methods", "nope", "-o", str(tmp_path / "o")]
    )
    assert res.exit_code == 2 and "unknown method 'nope'" in res.output


@pytest.mark.parametrize("kind", ["tiff", "png"])
def test_large_capture_is_read_as_its_stated_sample(tmp_path, monkeypatch, kind):
    """Reading only the sample (TIFF band by band) gives what subsampling the whole capture gives."""
    from workflow import cmd_synth
    from workflow.cmd_synth import write_capture, write_large_capture

    folder = tmp_path / "c"
    if kind == "tiff":
        monkeypatch.setattr(cmd_synth, "LARGE_ROWS_PER_STRIP", 8)  # many strips: a real band read
        write_large_capture(folder, 97, 61, 8, 1, tmp_path / "truth.json")
    else:
        write_capture(synth.make_dome(97, 61, seed=1), folder)
    whole = ev.load_folder(folder)
    for max_px in (900, 1500, 97 * 61 - 1):
        expect = whole.subsample(max_px)
        got = ev.load_folder(folder, max_pixels=max_px)
        np.testing.assert_array_equal(got.images, expect.images)
        np.testing.assert_array_equal(got.saturated, expect.saturated)
        assert got.note == expect.note and "stride" in got.note
        assert got.images.shape[1] * got.images.shape[2] <= max_px
    assert ev.load_folder(folder, max_pixels=97 * 61).note == ""
