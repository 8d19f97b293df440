"""Maps that mean what they say: albedo and normals of light-basis and paper assets against truth."""

from __future__ import annotations

import numpy as np
import pytest

from paintlight import lightbasis as lb
from paintlight import synth
from paintlight.color import encode
from paintlight.geometry import light_directions, pixel_positions_mm, rig_kind
from paintlight.maps import angular_error_deg, photometric_stereo
from paintlight.models import get_model
from paintlight.quantize import quantize, scale_bias_from_sample
from paintlight.residual import PCAState


def _stack(sc):
    K, H, W, C = sc.images.shape
    return sc.images.transpose(1, 2, 0, 3).reshape(H * W, K, C)


def _light_basis_asset_model(sc, planes=12):
    """A lightpca fit of a whole synthetic capture, as the pipeline's stages make it."""
    lin = _stack(sc)
    disp = encode(lin, "srgb")
    P, K, C = disp.shape
    L = sc.light_dirs_nominal()
    mean, cov = lb.moments(PCAState.empty(K * C).update(disp.reshape(P, -1)))
    rep, enc = lb.build("lightpca", mean, cov, L, C, basis=lb.LightBasis("hsh", order=4), ridge=1e-3,
                        n_planes=planes)
    codes = enc.encode(disp)
    scale, bias = scale_bias_from_sample(codes, 8)
    q = quantize(codes, 8, scale, bias).q
    return lb.LightBasisModel(rep, scale, bias, "srgb"), q, L


@pytest.fixture(scope="module")
def matte():
    return synth.make_watercolour(96, 72, seed=3)


def test_photometric_stereo_recovers_a_lambertian_surface():
    rng = np.random.default_rng(0)
    L = synth.dome_directions(30)
    N = rng.normal(size=(500, 3)) * [0.4, 0.4, 0] + [0, 0, 1]
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    rho = rng.uniform(0.1, 0.9, size=(500, 3))
    stack = rho[:, None, :] * np.clip(N @ L.T, 0, None)[..., None]
    n_est, rho_est = photometric_stereo(stack, L)
    assert angular_error_deg(n_est, N).max() < 0.05
    np.testing.assert_allclose(rho_est, rho, rtol=1e-3)


def test_light_basis_albedo_carries_the_colour_of_a_matte_painting(matte):
    model, q, L = _light_basis_asset_model(matte)
    K = matte.images.shape[0]
    xy = pixel_positions_mm(range(72), range(96), 72, 96, matte.width_mm, matte.height_mm)
    Lpix = light_directions(matte.lights, "positions", xy.reshape(-1, 2))
    N, rho = lb.surface_maps(model, q, L, Lpix)
    truth = matte.truth["kd"].reshape(-1, 3)
    ratio = np.median(rho / np.maximum(truth, 1e-6))
    assert ratio == pytest.approx(1.0, abs=0.15)
    # as accurate as photometric stereo on the photographs themselves (the classic map)
    n_ps, _ = photometric_stereo(_stack(matte), Lpix)
    err_asset = np.median(angular_error_deg(N, matte.truth["normal"].reshape(-1, 3)))
    err_ps = np.median(angular_error_deg(n_ps, matte.truth["normal"].reshape(-1, 3)))
    assert K == 36 and err_asset <= err_ps + 1.0


def test_paper_model_uses_no_lobe_on_a_matte_painting_and_keeps_its_albedo(matte):
    stack = _stack(matte)
    xy = pixel_positions_mm(range(72), range(96), 72, 96, matte.width_mm, matte.height_mm)
    Lpix = light_directions(matte.lights, "positions", xy.reshape(-1, 2))
    fit = get_model("auto", rig=rig_kind(matte.light_dirs_nominal()), peak_margin=1.25).fit(stack, Lpix)
    assert np.mean(fit.params["lobe"] > 0) <= 0.10
    ratio = np.median(fit.params["kd"] / np.maximum(matte.truth["kd"].reshape(-1, 3), 1e-6))
    assert ratio == pytest.approx(1.0, abs=0.15)


@pytest.mark.parametrize("make", [synth.make_oil, synth.make_dome])
def test_paper_normals_are_at_least_as_accurate_as_photometric_stereo(make):
    sc = make(96, 72, seed=1)
    stack = _stack(sc)
    if sc.light_kind == "positions":
        xy = pixel_positions_mm(range(72), range(96), 72, 96, sc.width_mm, sc.height_mm)
        L = light_directions(sc.lights, "positions", xy.reshape(-1, 2))
    else:
        L = sc.lights
    fit = get_model("auto", rig=rig_kind(sc.light_dirs_nominal()), peak_margin=1.25).fit(stack, L)
    truth = sc.truth["normal"].reshape(-1, 3)
    n_ps, _ = photometric_stereo(stack, L)
    ours = np.median(angular_error_deg(fit.params["normal"], truth))
    classic = np.median(angular_error_deg(n_ps, truth))
    assert ours <= classic


def test_the_peak_cap_keeps_lobes_below_the_brightest_photograph():
    sc = synth.make_dome(64, 48, seed=2)
    stack = _stack(sc)
    fit = get_model("auto", rig="dome", peak_margin=1.25).fit(stack, sc.lights)
    assert np.all(fit.params["ks"] <= 1.25 * stack.max(axis=1) + 1e-6)


def test_exr_export_of_a_light_basis_asset_is_float_maps_and_ptm_is_refused(tmp_path):
    from click.testing import CliRunner

    from catalog.cli import main as catalog_main
    from catalog.exr import read_exr
    from workflow.cmd_synth import write_capture
    from workflow.executors import SerialExecutor
    from workflow.ingest import ingest_collection
    from workflow.pipeline import run_home
    from workflow.plan import Settings

    sc = synth.make_watercolour(64, 48, seed=6)
    write_capture(sc, tmp_path / "coll" / sc.id)
    home = tmp_path / "home"
    ingest_collection(tmp_path / "coll", home)
    run_home(home, Settings(), SerialExecutor(), lambda *a: None)
    out = tmp_path / "w.exr"
    res = CliRunner().invoke(catalog_main,
                             ["export", sc.id, "--format", "exr", "-o", str(out), "--home", str(home)])
    assert res.exit_code == 0, res.output
    ch, _ = read_exr(out)
    assert {"normal.X", "normal.Y", "normal.Z", "albedo.R", "albedo.G", "albedo.B"} <= set(ch)
    assert "coefficients.0" in ch
    assert ch["albedo.R"].dtype == np.float32
    n = np.stack([ch["normal.X"], ch["normal.Y"], ch["normal.Z"]], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    albedo = np.stack([ch["albedo.R"], ch["albedo.G"], ch["albedo.B"]], axis=-1)
    assert np.median(albedo / np.maximum(sc.truth["kd"], 1e-6)) == pytest.approx(1.0, abs=0.15)
    res = CliRunner().invoke(catalog_main, ["export", sc.id, "--format", "ptm", "-o", str(tmp_path / "w.ptm"),
                                            "--home", str(home)])
    assert res.exit_code == 2 and "not PTM-expressible" in res.output
    assert not (tmp_path / "w.ptm").exists()
