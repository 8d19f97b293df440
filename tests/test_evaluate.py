"""The held-out evaluation on the pipeline's own path (workflow.evaluate and its CLI)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from paintlight import metrics, synth
from paintlight.errors import InputError
from workflow import evaluate as ev
from workflow import evaluate_report as rep
from workflow import evaluate_stress as st

REALRTI = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "realrti"
W, H = 40, 30


@pytest.fixture(scope="module")
def oil(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval-oil")
    return ev.write_synthetic(synth.make_oil(W, H, seed=1), root)


@pytest.fixture(scope="module")
def oil_result(oil):
    methods = ev.parse_methods("default,ptm,paper,paper+k4")
    return ev.run_evaluation([oil], methods, fig12_components=(0, 2, 4))


def _by(result):
    return {r["method"]: r for r in result["results"]}


def test_default_equals_workflow_run_asset_rendered_by_catalog_render(tmp_path, oil, oil_result):
    # the user's path by hand: the training split as a collection, `workflow ingest`, `workflow run`,
    # then `catalog render` at each held-out light, scored against the decoded photographs
    from click.testing import CliRunner

    from catalog.cli import main as catalog_main
    from catalog.exr import read_exr
    from workflow.cli import main as workflow_main
    from workflow.imageio import read_image
    from workflow.stages import decode_raw

    split = ev.split_capture(oil)
    coll = tmp_path / "coll"
    ev.write_training_capture(split, coll)
    home = tmp_path / "home"
    run = CliRunner()
    res = run.invoke(workflow_main, ["ingest", str(coll), "--home", str(home)])
    assert res.exit_code == 0, res.output
    res = run.invoke(workflow_main, ["run", "--serial", "--home", str(home)])
    assert res.exit_code == 0, res.output
    spec = split.spec
    preds, obs = [], []
    for i in split.test:
        out = tmp_path / f"l{i}.exr"
        light = ",".join(repr(float(v)) for v in spec.lights[i])
        res = run.invoke(
            catalog_main, ["render", spec.id, "--light", light, "-o", str(out), "--home", str(home)]
        )
        assert res.exit_code == 0, res.output
        ch, _ = read_exr(out)
        preds.append(np.stack([ch["R"], ch["G"], ch["B"]], axis=-1))
        obs.append(decode_raw(read_image(spec.image_paths[i])[0], spec.saturation, spec.colorspace)[0])
    rms = metrics.rms_grey(np.stack(preds), np.stack(obs), spec.colorspace)
    row = _by(oil_result)["default"]
    assert row["heldout_rms"] == pytest.approx(rms, abs=1e-6)
    assert row["heldout_psnr"] == pytest.approx(metrics.psnr(np.stack(preds), np.stack(obs)), abs=1e-6)
    res = run.invoke(catalog_main, ["show", spec.id, "--json", "--home", str(home)])
    shown = json.loads(res.output)
    assert row["bytes_per_pixel"] == shown["metrics"]["bytes_per_pixel"]
    assert row["components"] == shown["components"]
    assert row["train_rms"] == pytest.approx(shown["metrics"]["fit_rms"], abs=1e-9)


def test_methods_are_run_settings():
    from workflow.choices import MODELS
    from workflow.plan import Settings

    ms = ev.parse_methods(None)
    assert [m.name for m in ms] == ["default", *MODELS]
    assert ms[0].settings == Settings()
    assert ev.parse_method("paper").settings == Settings(model="paper")
    assert ev.parse_method("paper+k8").settings == Settings(model="paper", components=8)
    assert [m.name for m in ev.parse_methods(["ptm,hsh2", "ptm"])] == ["ptm", "hsh2"]
    with pytest.raises(InputError, match="unknown method 'nope'"):
        ev.parse_methods("nope")
    with pytest.raises(InputError, match="bad method 'paper\\+x'"):
        ev.parse_methods("paper+x")
    assert ev.parse_method("paper+thorough").settings == Settings(model="paper", search="thorough")
    assert ev.parse_method("diffuse+k3+thorough").settings == Settings(
        model="diffuse", components=3, search="thorough")
    with pytest.raises(InputError, match="bad method 'paper\\+k3\\+k4'"):
        ev.parse_methods("paper+k3+k4")
    with pytest.raises(InputError, match="--search applies to the paper family"):
        ev.parse_methods("hsh3+thorough")


def test_protocol_rows_and_record_numbers(oil_result):
    by = _by(oil_result)
    cap = oil_result["captures"][0]
    assert cap["heldout_lights"] == list(range(2, 43, 6))
    assert cap["scored_pixels"] == W * H
    for r in oil_result["results"]:
        assert r["error"] is None
        assert (r["n_train"], r["n_test"], r["pixels"]) == (43 - 7, 7, W * H)
        assert r["heldout_psnr"] == pytest.approx(20 * np.log10(255 / r["heldout_rms"]))
        assert r["fit_seconds_per_mp"] == pytest.approx(r["fit_seconds"] / (W * H / 1e6))
    assert by["paper+k4"]["components"] == 4
    # four 8-bit coefficient planes on top of the paper model's maps (one bytes definition)
    assert by["paper+k4"]["bytes_per_pixel"] == pytest.approx(
        by["paper"]["bytes_per_pixel"] - by["paper"]["components"] + 4
    )
    # the oil is glossy: the lobe model relights it better than PTM; PTM is stored as the RTI tools
    # store it (six 8-bit planes per channel)
    assert by["paper"]["heldout_psnr"] > by["ptm"]["heldout_psnr"] + 3
    assert by["ptm"]["bytes_per_pixel"] == 18.0


def test_fig12_counts_equal_the_published_component_runs(oil_result):
    (f,) = oil_result["fig12"]
    assert f["components"] == sorted({0, 2, 4, _by(oil_result)["paper"]["components"]})
    j = f["components"].index(4)
    # the first 4 components of a --components 4 run are the --components 4 asset
    assert f["heldout_rms"][j] == pytest.approx(_by(oil_result)["paper+k4"]["heldout_rms"], rel=1e-5)
    # the record's curve is before the 8-bit quantisation of the planes, fit_rms after it
    assert f["train_rms"][j] == pytest.approx(_by(oil_result)["paper+k4"]["train_rms"], rel=1e-3)


def test_margins_against_the_best_classic_within_each_budget():
    rows = [
        {
            "capture": "c",
            "source": "s",
            "method": m,
            "heldout_psnr": p,
            "heldout_rms": 1.0,
            "bytes_per_pixel": b,
        }
        for m, p, b in [
            ("default", 30.0, 12.0),
            ("ptm", 31.0, 18.0),
            ("hsh2", 28.0, 12.0),
            ("rbf", 29.5, 9.0),
            ("paper", 33.0, 23.0),
        ]
    ]
    (s,) = rep.summarise(rows)
    m9, m16 = s["margins"]
    assert (m9["budget"], m9["best_classic"], m9["default_within"]) == (9.0, "rbf", False)
    assert m9["margin_db"] == pytest.approx(0.5)
    assert (m16["best_classic"], m16["default_within"]) == ("rbf", True)
    assert s["best_method"] == "paper" and s["pareto"] == ["rbf", "default", "ptm", "paper"]
    assert rep.pareto_front([(1, 10), (2, 9), (2, 12), (3, 11), (5, 13)]) == [0, 2, 4]


def test_scoring_on_a_pixel_grid_is_the_full_images_subsampled(oil):
    split = ev.split_capture(oil)
    grid = ev.PixelGrid.for_capture(H, W, 300)
    assert grid.stride == 2 and grid.n_pixels <= 300 * 1.2
    assert (
        ev.PixelGrid.for_capture(10_000, 10_000, ev.DEFAULT_SAMPLE_PIXELS).n_pixels
        <= ev.DEFAULT_SAMPLE_PIXELS
    )
    full, _ = ev.read_heldout(split, ev.PixelGrid.for_capture(H, W, None))
    sub, _ = ev.read_heldout(split, grid, band_rows=7)  # bands that do not divide the stride
    np.testing.assert_array_equal(sub, full[:, 1::2, 1::2])


def test_renders_on_a_pixel_grid_are_the_full_renders_subsampled(oil):
    split = ev.split_capture(oil)
    grid, full_grid = ev.PixelGrid.for_capture(H, W, 300), ev.PixelGrid.for_capture(H, W, None)
    with ev.CaptureRun(oil, split, grid) as run:
        version, rec = run.publish(ev.parse_method("ptm").settings)
        asset = run.load(version)
        sub = ev.render_heldout(asset, split.test_lights, grid)
        full = ev.render_heldout(asset, split.test_lights, full_grid)
        row = run.row(ev.parse_method("ptm"))
    np.testing.assert_array_equal(sub, full[:, 1::2, 1::2])
    assert row["scored_pixels"] == sub.shape[1] * sub.shape[2] == 15 * 20
    assert row["version"] == version and row["bytes_per_pixel"] == rec.metrics.bytes_per_pixel


def test_outputs_have_the_documented_fields(oil_result, tmp_path):
    files = rep.write_outputs(oil_result, tmp_path)
    assert {p.name for p in files.values()} == {
        "results.json",
        "results.csv",
        "psnr_vs_bytes.png",
        "psnr_vs_time.png",
        "fig12_components.png",
    }
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["fields"] == list(ev.RESULT_FIELDS)
    assert all(set(r) == set(ev.RESULT_FIELDS) for r in data["results"])
    with (tmp_path / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(ev.RESULT_FIELDS)
    assert float(rows[0]["heldout_rms"]) == pytest.approx(oil_result["results"][0]["heldout_rms"], rel=1e-5)


def test_stress_fewer_lights_than_ingest_accepts_is_a_recorded_failure(tmp_path):
    res = st.run_stress(ev.parse_methods("ptm"), width=24, height=18, sweeps=["lights"], quick=True)
    rows = {r["value"]: r for r in res["conditions"]}
    assert set(rows) == {6, 12, 48}
    assert rows[6]["failed"] and "lights" in rows[6]["error"]  # 5 training lights: ingest refuses
    assert rows[48]["error"] is None and rows[48]["heldout_psnr"] > 25
    assert res["failure_rates"]["lights"]["ptm"] == pytest.approx(1 / 3)
    files = st.write_stress(res, tmp_path)
    assert (tmp_path / "stress_lights.png").is_file() and "stress_csv" in files


def test_command_quick_on_a_written_collection(tmp_path):
    from click.testing import CliRunner

    from workflow.cli import main
    from workflow.cmd_synth import write_capture

    coll = tmp_path / "coll"
    write_capture(synth.make_oil(32, 24, seed=2), coll / "oil")
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main,
        ["evaluate", str(coll), "--quick", "--quiet", "--methods", "ptm,paper", "--no-fig12", "-o", str(out)],
    )
    assert res.exit_code == 0, res.output
    data = json.loads((out / "results.json").read_text())
    by = _by(data)
    assert set(by) == {"ptm", "paper"}
    assert by["paper"]["heldout_psnr"] > by["ptm"]["heldout_psnr"]
    assert (out / "psnr_vs_bytes.png").is_file() and not (out / "fig12_components.png").exists()
    assert "oil: scored on every pixel (32 x 24)" in res.output


def test_command_rejects_bad_input_and_writes_nothing(tmp_path):
    from click.testing import CliRunner

    from workflow.cli import main

    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["evaluate", str(tmp_path / "missing"), "-o", str(out)])
    assert res.exit_code == 2 and "collection folder not found" in res.output
    (tmp_path / "c").mkdir()
    res = CliRunner().invoke(main, ["evaluate", str(tmp_path / "c"), "--methods", "nope", "-o", str(out)])
    assert res.exit_code == 2 and "unknown method 'nope'" in res.output
    bad = tmp_path / "bad" / "cap"
    bad.mkdir(parents=True)
    (bad / "a.png").write_bytes(b"")
    res = CliRunner().invoke(main, ["evaluate", str(tmp_path / "bad"), "-o", str(out)])
    assert res.exit_code == 2, res.output
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.skipif(not REALRTI.is_dir(), reason="real captures ../shared/data/realrti not present")
def test_real_capture_on_the_pipeline_path():
    src = ev.CaptureSource(REALRTI / "item6", "real", drop_below_horizon=True)
    info, rows, _ = ev.evaluate_capture(src, ev.parse_methods("ptm"), fig12_components=None)
    (r,) = rows
    assert info["scored_pixels"] == info["width"] * info["height"]  # small captures: every pixel
    assert r["n_test"] == len(range(2, info["n_lights"], 6))
    assert r["heldout_rms"] > r["train_rms"] > 0  # unseen lights are harder than the fitted ones
    assert 20 < r["heldout_psnr"] < 60
