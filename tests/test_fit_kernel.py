"""The fitting kernel: optimality against scipy, censoring, shadows, stability, engines agree."""

import functools

import numpy as np
import pytest

from paintlight import _kernel, _kernel_reference
from paintlight.fit import censored_cost, residuals
from paintlight.models import get_model
from paintlight.models.paper import lobe_vectors
from tests.scenes import arc_lights, dome_lights, random_truth, render_capture

ENGINES = ["numpy"] + ([] if _kernel.NUMBA is None else ["numba"])


def _scene(P, rig="arc", seed=0, noise=0.005, **kw):
    L = arc_lights() if rig == "arc" else dome_lights()
    truth = random_truth(P, rig=rig, seed=seed, **kw)
    stack, sat, clean = render_capture(truth, L, noise=noise, seed=seed + 1)
    return L, truth, stack, sat, clean


@functools.cache
def _reference_scene(rig):
    """The saturated scene of the reference test and the scipy multi-start costs of its pixels
    (``_kernel_reference``; computed once for both searches)."""
    P = 200 if rig == "arc" else 100
    L, truth, stack, sat, _ = _scene(P, rig=rig, seed=30, ks_range=(0.0, 0.9))
    geo = _kernel.Geometry(rig, np.array([1.0, 0.0]), get_model("paper").max_tilt)
    X = lobe_vectors(L, np.float32([0, 0, 1]), "half").astype(np.float64)
    keep = np.ones(len(L), bool)
    slopes = (-0.35, 0.0, 0.35) if rig == "arc" else (-0.2, 0.2)
    ref = np.array([
        _kernel_reference.fit_pixel(stack[p], sat[p], keep, L.astype(np.float64), X, geo,
                                    starts=_kernel_reference.default_starts(stack[p], geo, slopes=slopes))[1]
        for p in range(P)
    ])
    return L, stack, sat, ref


@pytest.mark.slow
@pytest.mark.parametrize(
    ("search", "within"),
    # the thorough search matches the reference on 99.5 % (arc) and 99 % (dome) of the pixels; the
    # fast one (the default) on 98.5 % and 99 %: it trades a few pixels' basin (worst 1.20x the
    # reference's cost here) for 1.2-1.8x the rate, within 0.04 dB held out (bench.search)
    [("thorough", 0.99), ("fast", 0.98)],
)
@pytest.mark.parametrize("rig", ["arc", "dome"])
def test_cost_no_worse_than_scipy_multistart_reference(rig, search, within):
    L, stack, sat, ref = _reference_scene(rig)
    assert sat.any(axis=(1, 2)).mean() > 0.1  # censoring is exercised
    model = get_model("paper", search=search)
    fit = model.fit(stack, L, saturated=sat)
    assert np.all(fit.diagnostics["n_shadowed"] == 0)
    ours = censored_cost(model, fit.params, stack, L, saturated=sat)
    ratio = ours / np.maximum(ref, 1e-12)
    assert np.mean(ratio <= 1.01) >= within, np.sort(ratio)[-5:]
    assert ratio.max() < 1.5


def test_censoring_fits_the_unsaturated_samples_better():
    L, truth, stack, sat, clean = _scene(400, seed=40, noise=0.003, ks_range=(0.5, 1.2), n_range=(10, 60))
    hit = sat.any(axis=(1, 2))
    assert hit.mean() > 0.5
    errs = {}
    for censor in (True, False):
        model = get_model("paper", censor=censor)
        fit = model.fit(stack[hit], L, saturated=sat[hit])
        r = stack[hit] - model.evaluate(fit.params, L)
        ok = ~sat[hit]
        errs[censor] = np.sqrt((r**2 * ok).sum(axis=(1, 2)) / ok.sum(axis=(1, 2)))
    assert np.median(errs[True]) < 0.7 * np.median(errs[False]), (
        np.median(errs[True]),
        np.median(errs[False]),
    )
    assert np.mean(errs[True] < errs[False]) > 0.8
    # and it sees through the clip: the peak it predicts is above the clip level
    fit = get_model("paper").fit(stack[hit], L, saturated=sat[hit])
    peak = get_model("paper").evaluate(fit.params, L).max(axis=(1, 2))
    assert np.median(peak) > 1.0
    np.testing.assert_array_equal(fit.diagnostics["n_saturated"], sat[hit].any(axis=2).sum(axis=1))


def test_cast_shadows_are_flagged_and_do_not_drag_the_fit():
    L, truth, stack, sat, clean = _scene(300, seed=50, noise=0.002, ks_range=(0.0, 0.4), n_range=(10, 80))
    rng = np.random.default_rng(51)
    shadow = np.zeros(stack.shape[:2], bool)
    # a cast shadow on the 3-6 lowest lights from one side (grazing light), 10% light left
    for p in range(300):
        k = rng.integers(3, 7)
        shadow[p, :k] = True
    shadowed = stack * np.where(shadow, 0.1, 1.0)[:, :, None].astype(np.float32)
    fit = get_model("paper").fit(shadowed, L, saturated=sat)
    n_sh = fit.diagnostics["n_shadowed"]
    assert np.mean(np.abs(n_sh - shadow.sum(axis=1)) <= 1) > 0.9
    kd_err = np.abs(fit.params["kd"] / truth["kd"] - 1).max(axis=1)
    assert np.median(kd_err) < 0.02
    naive = get_model("paper", shadow_fraction=0.0).fit(shadowed, L, saturated=sat)
    kd_naive = np.abs(naive.params["kd"] / truth["kd"] - 1).max(axis=1)
    assert np.median(kd_naive) > 3 * np.median(kd_err)


@pytest.mark.parametrize("engine", ENGINES)
def test_stability_cases_are_finite_with_sensible_flags(engine):
    L = arc_lights()
    K = len(L)
    rng = np.random.default_rng(60)
    black = np.zeros((1, K, 3))
    const = np.full((1, K, 3), 0.4)
    allsat = np.ones((1, K, 3))
    noise = np.clip(rng.normal(0.3, 0.3, (1, K, 3)), 0, 1)
    negative = rng.normal(0.0, 0.01, (1, K, 3))  # linear EXR noise around black
    stack = np.concatenate([black, const, allsat, noise, negative]).astype(np.float32)
    sat = stack >= 1.0
    for name in ("paper", "diffuse", "auto", "ptm", "hsh2", "hsh3"):
        model = get_model(name, engine=engine) if name in ("paper", "diffuse", "auto") else get_model(name)
        fit = model.fit(stack, L, saturated=sat)
        for v in list(fit.params.values()) + list(fit.diagnostics.values()):
            assert np.all(np.isfinite(v)), name
        assert np.all(np.isfinite(model.evaluate(fit.params, L)))
        assert fit.diagnostics["n_saturated"][2] == K
        if name in ("paper", "diffuse", "auto"):
            p = fit.params
            assert p["kd"][0].max() == 0 and p["ks"][0].max() == 0  # black stays black
            assert fit.diagnostics["fit_rms"][0] == 0 and fit.diagnostics["converged"][0]
            # all saturated: the fit is pushed up to the clip (censored samples cost nothing)
            assert fit.diagnostics["fit_rms"][2] < 0.03
            assert model.evaluate(p, L)[2].min() >= 0.95


def test_duplicated_lights_and_a_noise_sweep():
    L = arc_lights(22)
    Ld = np.concatenate([L, L])
    truth = random_truth(60, seed=70, ks_range=(0.2, 0.5), n_range=(10, 60))
    stack, sat, clean = render_capture(truth, Ld, noise=0.003, seed=71)
    fit = get_model("paper").fit(stack, Ld, saturated=sat)
    assert np.all(np.isfinite(fit.params["normal"]))
    assert np.median(np.abs(fit.params["kd"] / truth["kd"] - 1)) < 0.03
    for noise in (0.0, 0.01, 0.05, 0.2):
        stack, sat, _ = render_capture(truth, L, noise=noise, seed=72)
        f = get_model("auto").fit(stack, L, saturated=sat)
        for v in list(f.params.values()) + list(f.diagnostics.values()):
            assert np.all(np.isfinite(v))
        assert np.median(f.diagnostics["fit_rms"]) < max(1.5 * noise, 1e-3) + 1e-4


@pytest.mark.skipif(_kernel.NUMBA is None, reason="numba is not installed")
@pytest.mark.parametrize("rig", ["arc", "dome"])
def test_numpy_and_numba_engines_give_the_same_answers(rig):
    L, truth, stack, sat, _ = _scene(300, rig=rig, seed=80, ks_range=(0.0, 0.9))
    fits = {e: get_model("paper", engine=e).fit(stack, L, saturated=sat) for e in ("numpy", "numba")}
    model = get_model("paper")
    c = {e: censored_cost(model, f.params, stack, L, saturated=sat) for e, f in fits.items()}
    rel = np.abs(c["numba"] / c["numpy"] - 1)
    assert np.mean(rel < 1e-3) >= 0.99, np.sort(rel)[-5:]
    ang = np.degrees(
        np.arccos(np.clip((fits["numpy"].params["normal"] * fits["numba"].params["normal"]).sum(1), -1, 1))
    )
    assert np.mean(ang < 0.1) >= 0.99


def test_residuals_are_censored_where_the_sensor_clipped():
    L = arc_lights()
    truth = random_truth(50, seed=90, ks_range=(0.8, 1.2), n_range=(20, 60))
    stack, sat, clean = render_capture(truth, L, noise=0.0)
    model = get_model("paper")
    r = residuals(model, truth, stack, L, saturated=sat)
    assert r.dtype == np.float32 and r.shape == stack.shape
    assert sat.sum() > 50
    assert np.all(r[sat] == 0)  # truth predicts >= 1 wherever the sensor clipped
    # the capture was rendered in float32, the residual is evaluated in float64 with numba
    np.testing.assert_allclose(r[~sat], 0, atol=5e-6)
    # a prediction below the clip at a saturated sample is penalised
    low = dict(truth, ks=truth["ks"] * 0.5)
    r2 = residuals(model, low, stack, L, saturated=sat)
    assert np.all(r2[sat] >= 0) and r2[sat].max() > 0.1


def test_numba_is_optional():
    """With numba switched off the models fall back to the numpy engine and still fit."""
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from paintlight import _kernel\n"
        "from paintlight.models import get_model\n"
        "from tests.scenes import arc_lights, random_truth, render_capture\n"
        "L = arc_lights(); t = random_truth(20, seed=1)\n"
        "stack, sat, _ = render_capture(t, L, noise=0.002)\n"
        "m = get_model('paper'); f = m.fit(stack, L, saturated=sat)\n"
        "print(_kernel.NUMBA is not None, m.engine, float(np.median(f.diagnostics['fit_rms'])))\n"
    )
    env = dict(__import__("os").environ, PAINTLIGHT_NUMBA="0")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    avail, engine, rms = out.stdout.split()
    assert avail == "False" and engine == "numpy" and float(rms) < 0.003
