"""The paper's model: recovery from its own renders, lobe choice, auto selection, round trips."""

import numpy as np
import pytest

from paintlight import _kernel, metrics
from paintlight.errors import FitError, InputError
from paintlight.models import MODEL_NAMES, get_model
from paintlight.models.paper import LOBE_HALF, LOBE_NL
from tests.scenes import arc_lights, dome_lights, random_truth, render_capture


def _angles_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


@pytest.mark.parametrize("rig", ["arc", "dome"])
def test_recovers_orientation_shininess_and_colours(rig):
    L = arc_lights() if rig == "arc" else dome_lights()
    truth = random_truth(
        600, rig=rig, seed=5, ks_range=(0.3, 0.6), n_range=(10.0, 120.0), kd_range=(0.15, 0.5)
    )
    stack, sat, _ = render_capture(truth, L, noise=0.002, seed=6)
    fit = get_model("paper").fit(stack, L, saturated=sat)
    p = fit.params
    ang = _angles_deg(p["normal"], truth["normal"])
    n_err = np.abs(p["shininess"] / truth["shininess"] - 1)
    kd_err = np.abs(p["kd"] / truth["kd"] - 1).max(axis=1)
    # every pixel here has a strong lobe (Cs >= 0.3)
    assert np.mean(ang < 1.0) >= 0.98, np.percentile(ang, [50, 95, 99])
    assert np.mean(n_err < 0.10) >= 0.95, np.percentile(n_err, [50, 95, 99])
    assert np.mean(kd_err < 0.02) >= 0.95, np.percentile(kd_err, [50, 95, 99])
    assert fit.diagnostics["converged"].mean() > 0.95
    assert np.all(p["lobe"] == LOBE_HALF)
    # the fit RMS is the noise level (linear units)
    assert 0.0015 < np.median(fit.diagnostics["fit_rms"]) < 0.0025


def test_output_dtypes_and_shapes():
    L = arc_lights()
    truth = random_truth(30, C=3, seed=1)
    stack, sat, _ = render_capture(truth, L)
    engines = ("numpy", "numba") if _kernel.NUMBA is not None else ("numpy",)
    for name, engine in [(n, e) for n in ("paper", "diffuse", "auto") for e in engines]:
        model = get_model(name, engine=engine)
        fit = model.fit(stack, L, saturated=sat)
        shapes, dtypes = model.param_shapes(3), model.param_dtypes()
        assert set(fit.params) == set(shapes) == set(dtypes)
        for k, tail in shapes.items():
            assert fit.params[k].shape == (30,) + tail, k
            assert fit.params[k].dtype == dtypes[k], k
        for k in ("kd", "ks", "normal", "shininess"):
            assert fit.params[k].dtype == np.float32
        assert fit.params["lobe"].dtype == np.uint8
        d = fit.diagnostics
        assert d["fit_rms"].dtype == np.float32 and d["converged"].dtype == bool
        assert d["n_saturated"].dtype == np.int16 and d["n_shadowed"].dtype == np.int16
        np.testing.assert_allclose(np.linalg.norm(fit.params["normal"], axis=1), 1, atol=1e-5)
        pred = model.evaluate(fit.params, L)
        assert pred.dtype == np.float32 and pred.shape == stack.shape
    assert get_model("diffuse").fit(stack, L).params["ks"].max() == 0


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_evaluate_fit_round_trip_every_model(name):
    """Render with a model's own evaluate, refit, re-render: the same images (noise-free)."""
    L = dome_lights()
    model = get_model(name)
    rng = np.random.default_rng(3)
    if name in ("ptm", "hsh2", "hsh3"):
        M = model.param_shapes(3)["coef"][0]
        params = {"coef": rng.normal(0, 0.1, (40, M, 3)).astype(np.float32)}
        params["coef"][:, 0] = 0.4
    else:
        # auto keeps a lobe only when it is a highlight (shininess >= 10): render only such lobes
        params = random_truth(40, rig="dome", seed=4, ks_range=(0.0, 0.4) if name != "diffuse" else (0, 0),
                              n_range=(12.0, 150.0) if name == "auto" else (5.0, 150.0))
    stack = model.evaluate(params, L)
    assert stack.max() < 1.0
    fit = model.fit(stack, L, saturated=np.zeros(stack.shape, bool))
    again = model.evaluate(fit.params, L)
    assert np.sqrt(np.mean((again - stack) ** 2)) < 2e-3


def test_per_pixel_light_directions_from_positions():
    from paintlight import geometry

    pos = arc_lights() * 900.0  # an arc of lamps 900 mm from the centre
    xy = geometry.pixel_positions_mm(slice(0, 12), slice(0, 20), 12, 20, 400.0, 240.0)
    Lp = geometry.light_directions(pos, "positions", xy)
    V = geometry.view_directions([0.0, 0.0, 1500.0], xy)
    truth = random_truth(len(xy), seed=9, ks_range=(0.3, 0.5), n_range=(10, 80))
    stack, sat, _ = render_capture(truth, Lp, noise=0.002, V=V)
    fit = get_model("paper").fit(stack, Lp, V=V, saturated=sat)
    ang = _angles_deg(fit.params["normal"], truth["normal"])
    assert np.mean(ang < 1.0) >= 0.97
    # ignoring the per-pixel geometry (nominal directions, V on the axis) is measurably worse
    Ln = geometry.light_directions(pos, "positions")
    rough = get_model("paper").fit(stack, Ln, saturated=sat)
    assert np.mean(rough.diagnostics["fit_rms"]) > 1.5 * np.mean(fit.diagnostics["fit_rms"])
    assert np.percentile(_angles_deg(rough.params["normal"], truth["normal"]), 90) > 2 * np.percentile(
        ang, 90
    )


def test_auto_keeps_the_lobe_only_where_the_scene_has_one():
    L = arc_lights()
    water = random_truth(400, seed=11, ks_range=(0.0, 0.0))
    stack, sat, _ = render_capture(water, L, noise=0.004, seed=12)
    fit = get_model("auto").fit(stack, L, saturated=sat)
    assert np.mean(fit.params["lobe"] == 0) >= 0.95
    assert np.all(fit.params["ks"][fit.params["lobe"] == 0] == 0)
    oil = random_truth(400, seed=13, ks_range=(0.0, 0.6), n_range=(12.0, 150.0))
    stack, sat, _ = render_capture(oil, L, noise=0.004, seed=14)
    fit = get_model("auto").fit(stack, L, saturated=sat)
    strong = oil["ks"].mean(axis=1) > 0.2
    assert np.mean(fit.params["lobe"][strong] == LOBE_HALF) >= 0.98
    # the choice costs nothing where it matters: RMS of auto within 10% of the full model
    full = get_model("paper").fit(stack, L, saturated=sat)
    assert np.median(fit.diagnostics["fit_rms"]) < 1.1 * np.median(full.diagnostics["fit_rms"])
    # a lobe as broad as Lambert's cosine (n = 3) is not a highlight: auto fits it as diffuse shading
    broad = random_truth(400, seed=15, ks_range=(0.2, 0.4), n_range=(2.0, 4.0))
    stack, sat, _ = render_capture(broad, L, noise=0.004, seed=16)
    fit = get_model("auto").fit(stack, L, saturated=sat)
    assert np.mean(fit.params["lobe"] == 0) >= 0.95


def test_half_vector_lobe_predicts_held_out_lights_better_on_blinn_phong_truth():
    """The measurement behind the default: fit on 5/6 of a dome, score the held-out lights."""
    L = dome_lights()
    truth = random_truth(500, rig="dome", seed=21, max_tilt_deg=25, ks_range=(0.2, 0.6), n_range=(10, 100))
    stack, sat, clean = render_capture(truth, L, noise=0.003, seed=22)
    train, test = metrics.holdout_split(len(L))
    rms = {}
    for lobe in ("half", "nl"):
        model = get_model("paper", lobe=lobe)
        fit = model.fit(stack[:, train], L[train], saturated=sat[:, train])
        assert np.all(fit.params["lobe"] == (LOBE_HALF if lobe == "half" else LOBE_NL))
        rms[lobe] = metrics.rms_grey(model.evaluate(fit.params, L[test]), clean[:, test], "srgb")
    assert rms["half"] < 0.7 * rms["nl"], rms


def test_fewer_lights_than_parameters_is_a_fit_error():
    L = arc_lights(7)
    stack = np.full((4, 7, 3), 0.3, np.float32)
    with pytest.raises(FitError, match="8 parameters"):
        get_model("paper").fit(stack, L)
    get_model("diffuse").fit(stack, L)  # 3 colours + 1 angle: enough


def test_bad_options_and_inputs_are_input_errors():
    with pytest.raises(InputError, match="unknown model"):
        get_model("phong")
    with pytest.raises(InputError, match="lobe"):
        get_model("paper", lobe="cone")
    with pytest.raises(InputError, match="bad option"):
        get_model("ptm", shininess=3)
    L = arc_lights()
    with pytest.raises(InputError, match="NaN"):
        get_model("paper").fit(np.full((2, 43, 3), np.nan, np.float32), L)
    with pytest.raises(InputError, match="light"):
        get_model("paper").fit(np.zeros((2, 40, 3), np.float32), L)


def test_stack_check_finds_every_non_finite_sample_and_accepts_large_finite_ones():
    """check_stack's quick test (a sum of squares) and its exact fallback, contiguous or not."""
    from paintlight.models.common import check_stack

    L = arc_lights()
    K = len(L)
    base = np.random.default_rng(3).uniform(0.0, 1.0, size=(50, K, 4)).astype(np.float32)
    for contiguous in (True, False):
        for bad in (np.nan, np.inf, -np.inf):
            full = base.copy()
            full[7, 2, 1] = bad
            stack = np.ascontiguousarray(full[..., :3]) if contiguous else full[..., :3]
            assert stack.flags.c_contiguous is contiguous
            where = r"NaN or inf \(first at pixel, light, channel = \[7, 2, 1\]\)"
            with pytest.raises(InputError, match=where):
                check_stack(stack, L, None)
    # a finite sample whose square overflows float32: the quick test fails, the exact one clears it
    large = np.ascontiguousarray(base[..., :3])
    large[0, 0, 0] = 1e30
    stack, _, sat = check_stack(large, L, None)
    assert stack[0, 0, 0] == np.float32(1e30) and sat[0, 0, 0]


def test_light_directions_are_checked_and_normalised_per_pixel():
    from paintlight.models.common import check_lights

    L = np.repeat(arc_lights()[None], 4, axis=0).astype(np.float32)  # (P, K, 3), unit
    assert check_lights(L, 4) is L  # unit lights: no copy
    scaled = L * np.float32(3.0)
    np.testing.assert_allclose(check_lights(scaled, 4), L, atol=1e-6)
    bad = L.copy()
    bad[2, 5, 1] = np.inf
    with pytest.raises(InputError, match="NaN or inf"):
        check_lights(bad, 4)
    bad[2, 5] = np.nan
    with pytest.raises(InputError, match="NaN or inf"):
        check_lights(bad, 4)
    bad[2, 5] = 0.0
    with pytest.raises(InputError, match="light direction 5 has zero length"):
        check_lights(bad, 4)
    # off unit length by more than 1e-6: normalised
    off = L.copy()
    off[1, 3] *= np.float32(1.0 + 1e-4)
    out = check_lights(off, 4)
    assert out is not off
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-6)


def _synth_stack(cap):
    from paintlight import geometry

    K, H, W, C = cap.images.shape
    stack = cap.images.transpose(1, 2, 0, 3).reshape(H * W, K, C)
    sat = cap.truth["saturated"].transpose(1, 2, 0, 3).reshape(H * W, K, C)
    if cap.light_kind == "positions":
        xy = geometry.pixel_positions_mm(slice(0, H), slice(0, W), H, W, cap.width_mm, cap.height_mm)
        L = geometry.light_directions(cap.lights, "positions", xy)
    else:
        L = geometry.light_directions(cap.lights, "directions")
    return stack, sat, L


def test_auto_on_the_synthetic_watercolour_and_oil():
    synth = pytest.importorskip("paintlight.synth")
    water = synth.make_watercolour(width=64, height=48, seed=2)
    stack, sat, L = _synth_stack(water)
    fit = get_model("auto").fit(stack, L, saturated=sat)
    assert np.mean(fit.params["lobe"] == 0) >= 0.95
    oil = synth.make_oil(width=64, height=48, seed=2)
    stack, sat, L = _synth_stack(oil)
    fit = get_model("auto").fit(stack, L, saturated=sat)
    ks = oil.truth["ks"].reshape(-1, 3).mean(axis=1)
    strong = ks > 0.1
    assert strong.sum() > 100
    assert np.mean(fit.params["lobe"][strong] > 0) >= 0.95
