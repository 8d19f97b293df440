"""The numba and numpy engines agree: every mode, lobe and light / view geometry, and the linear
models; and the kernel tests pass on the numpy engine alone (``PAINTLIGHT_NUMBA=0``)."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

from paintlight import _kernel, basis
from paintlight.errors import InputError
from paintlight.fit import censored_cost
from paintlight.geometry import arc_axis
from paintlight.models import get_model
from tests.scenes import arc_lights, dome_lights, random_truth, render_capture

needs_numba = pytest.mark.skipif(_kernel.NUMBA is None, reason="numba is not installed")


def _geometry(kind, L, P, seed):
    """Lights and view of a scene: shared lights, per-pixel lights, or a per-pixel view."""
    rng = np.random.default_rng(seed)
    if kind == "per_pixel_lights":
        Lp = L[None] + rng.normal(0, 0.03, (P,) + L.shape)
        return (Lp / np.linalg.norm(Lp, axis=2, keepdims=True)).astype(np.float32), None
    if kind == "per_pixel_view":
        V = np.array([0.0, 0.1, 1.0]) + rng.normal(0, 0.05, (P, 3))
        return L, (V / np.linalg.norm(V, axis=1, keepdims=True)).astype(np.float32)
    return L, None


@needs_numba
@pytest.mark.parametrize("geometry", ["shared", "per_pixel_lights", "per_pixel_view"])
@pytest.mark.parametrize("lobe", ["half", "nl"])
@pytest.mark.parametrize("mode", ["paper", "diffuse", "auto"])
def test_numba_and_numpy_engines_agree(mode, lobe, geometry):
    P = 160
    rig = "dome" if geometry == "per_pixel_view" else "arc"
    L0 = arc_lights(31) if rig == "arc" else dome_lights()
    truth = random_truth(P, rig=rig, seed=11, ks_range=(0.0, 0.9))
    L, V = _geometry(geometry, L0, P, seed=12)
    stack, sat, _ = render_capture(truth, L, noise=0.004, seed=13, V=V)
    assert sat.any(axis=(1, 2)).mean() > 0.05  # the censored stage runs
    fits = {
        e: get_model(mode, lobe=lobe, engine=e).fit(stack, L, V=V, saturated=sat) for e in ("numpy", "numba")
    }
    model = get_model(mode, lobe=lobe)
    cost = {e: censored_cost(model, f.params, stack, L, V, sat) for e, f in fits.items()}
    rel = np.abs(cost["numba"] - cost["numpy"]) / np.maximum(cost["numpy"], 1e-9)
    assert np.mean(rel < 1e-3) >= 0.98, np.sort(rel)[-5:]
    dot = (fits["numpy"].params["normal"] * fits["numba"].params["normal"]).sum(axis=1)
    ang = np.degrees(np.arccos(np.clip(dot, -1, 1)))
    assert np.mean(ang < 0.1) >= 0.98, np.sort(ang)[-5:]
    lobes = {e: f.params["lobe"] for e, f in fits.items()}
    assert np.mean(lobes["numpy"] == lobes["numba"]) >= 0.98
    if mode == "diffuse":
        assert not lobes["numba"].any()
    else:
        assert set(np.unique(lobes["numba"])) <= {0, {"half": 1, "nl": 2}[lobe]}
    for key in ("n_saturated", "n_shadowed"):
        assert np.mean(fits["numpy"].diagnostics[key] == fits["numba"].diagnostics[key]) >= 0.98


@needs_numba
def test_the_fused_pass_takes_the_peaks_that_cap_the_lobe():
    P = 200
    L = arc_lights(31)
    truth = random_truth(P, rig="arc", seed=21, ks_range=(0.0, 0.9))
    stack, sat, _ = render_capture(truth, L, noise=0.004, seed=22)
    model = get_model("paper")
    geo = _kernel.Geometry("arc", arc_axis(L), model.max_tilt)
    opts = _kernel.FitOptions(
        lobe="half", censor=True, n_min=model.n_min, n_max=model.n_max,
        shadow_fraction=model.shadow_fraction, shadow_floor=model.shadow_floor,
        iters_naive=5, iters_censored=5,
    )
    *_, peak = _kernel.fit_pixels_numba(
        stack, sat, L, np.array([0.0, 0.0, 1.0]), geo, opts, do_lobe=True, do_diffuse=False, n_params=(10, 4)
    )
    np.testing.assert_array_equal(peak, stack.max(axis=1))
    assert peak.dtype == np.float32 and peak.shape == (P, 3)
    # the cap it feeds: C_s <= margin x the brightest sample, and binding where the lobe is strong
    ks = get_model("paper", engine="numba", peak_margin=0.5).fit(stack, L, saturated=sat).params["ks"]
    cap = 0.5 * stack.max(axis=1)
    assert np.all(ks <= cap * (1 + 1e-6))
    assert np.mean(np.isclose(ks, cap, rtol=1e-6)) > 0.05


@needs_numba
def test_the_second_start_is_a_race_that_keeps_the_full_second_starts_answers(monkeypatch):
    # a dome capture where the thorough search's second start matters: without it the lobe
    # cost is 0.8 % higher
    import dataclasses

    from paintlight import synth

    cap = synth.make_dome(width=64, height=48, seed=1, metallic=0.0)
    K, H, W, C = cap.images.shape
    stack = np.ascontiguousarray(cap.images.transpose(1, 2, 0, 3).reshape(H * W, K, C))
    seen = {}
    fit_pixels = _kernel.fit_pixels_numba

    def counted(*args, **kwargs):
        out = fit_pixels(*args, **kwargs)
        seen["cost"], seen["iterations"] = out[0]["cost"], int(out[3].sum())
        return out

    monkeypatch.setattr(_kernel, "fit_pixels_numba", counted)
    thorough = _kernel.SEARCHES["thorough"]
    assert thorough.second_start > 0
    runs = {}
    for name, trial, search in (
        ("race", 1, thorough),
        ("full", 25, thorough),
        ("none", 1, dataclasses.replace(thorough, second_start=0.0)),
    ):
        monkeypatch.setattr(_kernel, "SECOND_TRIAL", trial)
        get_model("paper", rig="dome", engine="numba", search=search).fit(stack, cap.lights)
        runs[name] = (seen["cost"].mean(), seen["iterations"])
    full_cost, full_iterations = runs["full"]
    assert runs["none"][0] > 1.003 * full_cost  # the second start finds better fits here
    assert abs(runs["race"][0] / full_cost - 1) < 1e-3  # the race keeps them (measured 1e-7)
    assert runs["race"][1] < 0.9 * full_iterations  # in fewer LM iterations (measured 0.79x)


@needs_numba
@pytest.mark.parametrize("search", ["fast", "thorough"])
def test_the_searches_fit_truth_and_the_fast_one_in_fewer_iterations(search, monkeypatch):
    # both presets recover a known truth (the fitted model rendered: this shows convergence,
    # not which search predicts unseen lights better; bench.search measures that)
    truth = random_truth(400, rig="dome", seed=31, ks_range=(0.2, 0.8))
    L = dome_lights()
    stack, sat, _ = render_capture(truth, L, noise=0.002, seed=32)
    seen = {}
    fit_pixels = _kernel.fit_pixels_numba

    def counted(*args, **kwargs):
        out = fit_pixels(*args, **kwargs)
        seen.setdefault("iterations", []).append(int(out[3].sum()))
        return out

    monkeypatch.setattr(_kernel, "fit_pixels_numba", counted)
    iterations = {}
    for s in ("fast", "thorough"):
        seen.clear()
        fit = get_model("paper", rig="dome", engine="numba", search=s).fit(stack, L, saturated=sat)
        iterations[s] = seen["iterations"][0]
        if s == search:
            cosang = np.clip(np.sum(fit.params["normal"] * truth["normal"], axis=1), -1, 1)
            assert np.median(np.degrees(np.arccos(cosang))) < 1.0
            assert np.median(np.abs(fit.params["kd"] - truth["kd"])) < 0.01
    # fewer LM iterations too (measured 0.93x here), on top of 27 coarse nodes instead of 65
    assert iterations["fast"] < 0.97 * iterations["thorough"]


@pytest.mark.parametrize("engine", ["numpy", "numba"])
def test_the_lobe_goal_drops_only_lobes_the_bic_would_drop_and_saves_iterations(engine, monkeypatch):
    if engine == "numba" and _kernel.NUMBA is None:
        pytest.skip("numba is not installed")
    # a matte half and a glossy half: where no lobe pays, the lobe's LM stops early
    truth = random_truth(400, rig="dome", seed=41, ks_range=(0.2, 0.8), n_range=(15.0, 150.0))
    truth["ks"][:200] = 0.0
    L = dome_lights()
    stack, sat, _ = render_capture(truth, L, noise=0.004, seed=42)
    fast = _kernel.SEARCHES["fast"]
    assert fast.lobe_goal and not _kernel.SEARCHES["thorough"].lobe_goal
    seen = []
    fit_pixels = _kernel.fit_pixels_numba

    def counted(*args, **kwargs):
        out = fit_pixels(*args, **kwargs)
        seen.append(out[3].copy())
        return out

    monkeypatch.setattr(_kernel, "fit_pixels_numba", counted)
    fits = {}
    for goal in (True, False):
        search = dataclasses.replace(fast, lobe_goal=goal)
        model = get_model("auto", rig="dome", engine=engine, search=search)
        fits[goal] = model.fit(stack, L, saturated=sat).params
    kept = {g: p["lobe"] > 0 for g, p in fits.items()}
    assert kept[False][200:].mean() > 0.9 and kept[False][:200].mean() < 0.1
    # it never keeps a lobe the full LM drops, and drops at most a marginal few it keeps
    assert not (kept[True] & ~kept[False]).any()
    assert (kept[False] & ~kept[True]).mean() <= 0.01
    # elsewhere the answer is the full LM's, exactly: a kept lobe was never stopped, and the
    # diffuse fit does not aim at anything
    same = kept[True] == kept[False]
    for name in ("kd", "ks", "normal", "shininess"):
        np.testing.assert_array_equal(fits[True][name][same], fits[False][name][same])
    if engine == "numba":
        # LM iterations a pixel (both fits) on the matte half: measured 2.9 against 4.6; on the
        # glossy half the same (6.0)
        goal_iterations, plain_iterations = (n[:200].mean() for n in seen)
        assert goal_iterations < 0.75 * plain_iterations
        np.testing.assert_array_equal(seen[0][200:][kept[True][200:]], seen[1][200:][kept[True][200:]])


def test_keep_threshold_is_where_the_bic_changes_its_choice():
    from paintlight.select import choose_lobe, keep_threshold

    rng = np.random.default_rng(5)
    rss_d = rng.uniform(0.0, 0.05, 200)
    n = rng.integers(20, 200, 200)
    t = keep_threshold(rss_d, n, 5, 9)
    assert (t < rss_d).all() and (t < 0).any()  # a lobe must buy its parameters; some never can
    ok = t > 0
    eps = 1e-9 * np.maximum(np.abs(t), 1e-6)
    assert choose_lobe(rss_d[ok], t[ok] - eps[ok], n[ok], 5, 9).all()
    assert not choose_lobe(rss_d, np.maximum(t, 0) + eps, n, 5, 9).any()


def test_an_unknown_search_is_refused_and_the_cli_names_the_kernels_searches():
    from workflow.choices import SEARCHES

    with pytest.raises(InputError, match="unknown search 'quick'"):
        get_model("paper", search="quick")
    # workflow.choices may not import the kernel (numpy, numba): its names are checked here
    assert SEARCHES == tuple(_kernel.SEARCHES) and SEARCHES[0] == _kernel.DEFAULT_SEARCH
    assert get_model("diffuse").search is _kernel.SEARCHES["fast"]


@needs_numba
@pytest.mark.parametrize("name", ["ptm", "hsh2", "hsh3"])
def test_linear_engines_agree_with_per_pixel_lights(name):
    P = 200
    L, _ = _geometry("per_pixel_lights", dome_lights(), P, seed=21)
    rng = np.random.default_rng(22)
    stack = rng.uniform(0.05, 0.9, (P, L.shape[1], 3)).astype(np.float32)
    fits = {e: get_model(name, engine=e).fit(stack, L) for e in ("numpy", "numba")}
    a, b = fits["numpy"].params["coef"], fits["numba"].params["coef"]
    assert np.abs(a - b).max() <= 1e-4 * np.abs(a).max()
    rms = {e: f.diagnostics["fit_rms"] for e, f in fits.items()}
    np.testing.assert_allclose(rms["numba"], rms["numpy"], rtol=1e-4)


def test_the_engine_option_is_checked():
    with pytest.raises(Exception, match="engine"):
        get_model("ptm", engine="gpu")
    assert get_model("hsh3", engine="numpy").engine == "numpy"


def test_the_bases_are_one_definition_for_arrays_and_scalars():
    """``paintlight.basis`` on scalars (what numba compiles) equals it on arrays, and its HSH
    angles are those of ``atan2`` (the classic definition)."""
    rng = np.random.default_rng(3)
    L = rng.normal(size=(50, 3))
    L[:, 2] = np.abs(L[:, 2])
    L[0] = (0.0, 0.0, 1.0)  # atan2(0, 0): the flat case
    L /= np.linalg.norm(L, axis=1, keepdims=True)
    for terms, full in ((basis.ptm_terms, basis.ptm_basis(L)), (basis.hsh_terms, basis.hsh_basis(L, 3))):
        scalar = np.array([terms(*map(float, row))[: full.shape[1]] for row in L])
        np.testing.assert_allclose(scalar, full, rtol=1e-13, atol=1e-15)
    t, phi = np.clip(L[:, 2], 0, 1), np.arctan2(L[:, 1], L[:, 0])
    w = np.sqrt(t - t * t)
    H = basis.hsh_basis(L, 3)
    np.testing.assert_allclose(H[:, 1], np.sqrt(6 / np.pi) * np.cos(phi) * w, atol=1e-12)
    np.testing.assert_allclose(H[:, 8], np.sqrt(30 / np.pi) * np.sin(2 * phi) * (t * t - t), atol=1e-12)
    np.testing.assert_array_equal(basis.hsh_basis(L, 2), H[:, :4])


@pytest.mark.slow
def test_the_kernel_tests_pass_on_the_numpy_engine_alone():
    """``PAINTLIGHT_NUMBA=0``: the numba engine is not even imported, every model fits with
    numpy, and the kernel and paper-model tests pass on it."""
    env = dict(os.environ, PAINTLIGHT_NUMBA="0")
    probe = (
        "import sys\n"
        "from paintlight import _kernel\n"
        "from paintlight.models import get_model\n"
        "assert _kernel.NUMBA is None and 'paintlight._kernel_numba' not in sys.modules\n"
        "assert {get_model(n).engine for n in ('paper', 'diffuse', 'auto', 'ptm', 'hsh3')} == {'numpy'}\n"
    )
    subprocess.run([sys.executable, "-c", probe], check=True, env=env)
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-m", "not slow",
         "tests/test_fit_kernel.py", "tests/test_models_paper.py"],
        capture_output=True, text=True, env=env,
    )
    assert run.returncode == 0, run.stdout[-3000:]
    assert " passed" in run.stdout and " failed" not in run.stdout


@pytest.mark.parametrize("engine", ["numpy"] + ([] if _kernel.NUMBA is None else ["numba"]))
@pytest.mark.parametrize("geometry", ["shared", "per_pixel_lights", "per_pixel_view"])
def test_fit_residual_is_the_censored_residual_at_the_stored_parameters(engine, geometry):
    P = 120
    L, V = _geometry(geometry, dome_lights(), P, seed=31)
    truth = random_truth(P, rig="dome", seed=32, ks_range=(0.3, 1.2), n_range=(10, 60))
    truth["ks"][: P // 3] = 0.0  # matte pixels: ``auto`` drops their lobe
    stack, sat, _ = render_capture(truth, L, noise=0.003, seed=33, V=V)
    assert sat.sum() > 50

    def stored(params):  # storage rounding: float16 colours and normals
        return {k: v.astype(np.float16).astype(v.dtype) if k in ("kd", "ks", "normal") else v
                for k, v in params.items()}

    model = get_model("auto", engine=engine)
    fit = model.fit_residual(stack, L, V=V, saturated=sat, stored=stored)
    assert fit.params["kd"].dtype == np.float32
    np.testing.assert_array_equal(fit.params["kd"], fit.params["kd"].astype(np.float16))
    assert set(np.unique(fit.params["lobe"])) == {0, 1}  # both branches of the lobe code
    # the numpy definition: stack - render(params), 0 where saturated and over-predicted
    pred = get_model("auto").evaluate(fit.params, L, V)
    ref = stack - pred
    ref[sat & (ref <= 0)] = 0
    assert fit.residual.dtype == np.float32 and fit.residual.shape == stack.shape
    # float32 rendering against the fused float64 pass: h^n amplifies rounding by n (<= 60 here)
    np.testing.assert_allclose(fit.residual, ref, atol=1e-5)
    assert np.all(fit.residual[sat] >= 0) and np.abs(fit.residual).max() > 1e-3
