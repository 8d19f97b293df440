"""On the synthetic oil (paintlight.synth) with the paper's model: the accuracy it must reach.

The oil is made with ``relief=3`` so that cast shadows (which the model does not explain) give the
residual something to carry; at the default relief the paper model already fits to the noise.
Held-out protocol of docs/evaluation.md: every 6th light from the 3rd held out (``metrics.holdout_split``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from paintlight import geometry, metrics, synth
from paintlight.asset import Asset
from paintlight.fit import residuals
from paintlight.models import get_model
from paintlight.quantize import quantize, scale_bias_from_bounds
from paintlight.render import component_curve, relight
from paintlight.residual import choose_components, compress, reconstruction_curve


def capture_stack(cap):
    """``(P, K, C)`` stack, per-pixel light directions ``(P, K, 3)`` of a SynthCapture."""
    K, H, W, C = cap.images.shape
    stack = cap.images.transpose(1, 2, 0, 3).reshape(H * W, K, C)
    if cap.light_kind == "positions":
        xy = geometry.pixel_positions_mm(slice(0, H), slice(0, W), H, W, cap.width_mm, cap.height_mm)
        L = geometry.light_directions(cap.lights, "positions", xy)
    else:
        L = geometry.light_directions(cap.lights, "directions")
    return stack, L


def fit_asset(cap, model_name="paper", train=None, k=16):
    """In-memory asset: fit on ``train`` lights, residual PCA with ``k`` components (float coefficients)."""
    K, H, W, C = cap.images.shape
    stack, L = capture_stack(cap)
    train = np.arange(K) if train is None else np.asarray(train)
    Lt = L[:, train] if L.ndim == 3 else L[train]
    model = get_model(model_name)
    params = model.fit(stack[:, train], Lt).params
    r = residuals(model, params, stack[:, train], Lt)
    basis, coeffs = compress(r, k)
    mean, comps = basis.for_asset(len(train), C)
    dirs = cap.light_dirs_nominal()
    asset = Asset(
        model=model_name,
        params={n: v.reshape((H, W) + v.shape[1:]) for n, v in params.items()},
        light_dirs=dirs[train],
        light_kind=cap.light_kind,
        light_positions_mm=cap.lights[train] if cap.light_kind == "positions" else None,
        rig=geometry.rig_kind(dirs),
        width_mm=cap.width_mm,
        height_mm=cap.height_mm,
        colorspace="srgb",
        residual_mean=mean,
        residual_basis=comps,
        coeffs=coeffs.reshape(H, W, -1),
    )
    return asset, model, basis, stack, r


@pytest.fixture(scope="module")
def oil():
    return synth.make_oil(96, 72, seed=0, relief=3.0)


@pytest.fixture(scope="module")
def oil_heldout(oil):
    train, test = metrics.holdout_split(oil.n_lights)
    asset, model, basis, stack, r = fit_asset(oil, train=train, k=16)
    return asset, model, basis, stack, r, train, test


def test_residual_beats_the_model_alone_on_held_out_lights(oil, oil_heldout):
    asset, model, _, stack, _, _, test = oil_heldout
    res = component_curve(asset, oil.lights[test], stack[:, test], model=model)
    rms = np.array(res["rms"])
    # The cast shadows are held-out error that interpolating the residual basis recovers.
    assert rms[8] < res["model_only"] - 0.5
    assert rms[16] < rms[4] < res["model_only"]


def test_rendering_a_captured_light_reproduces_the_photograph(oil):
    # All K * C components and float coefficients: the residual is reconstructed exactly, so the
    # render is the photograph (per-pixel directions from the light positions, eq. 1).
    asset, model, _, stack, _ = fit_asset(oil, k=None)
    for j in (0, 20, 42):
        img = relight(asset, oil.lights[j], model=model)
        np.testing.assert_allclose(img.reshape(-1, 3), stack[:, j], atol=5e-5)
    # Any light at all: finite, clipped.
    for light in ([300.0, 0.0, 800.0], [0.0, 900.0, 200.0], [5.0, -3.0, 0.5]):
        img = relight(asset, light, model=model)
        assert np.all(np.isfinite(img)) and 0.0 <= img.min() and img.max() <= 1.0


def test_choice_of_components_on_the_training_lights(oil_heldout):
    asset, _, basis, stack, r, train, _ = oil_heldout
    obs = stack[:, train]
    idx = np.random.default_rng(0).permutation(obs.shape[0])[:3000]
    k, curve = choose_components(basis, 2.0, obs[idx], r[idx], max_components=16, return_curve=True)
    full = reconstruction_curve(basis, obs, r)
    # The sampled curve follows the whole painting's within sampling error.
    np.testing.assert_allclose(curve, full, rtol=0.06)
    assert curve[k] <= 2.0 and (k == 0 or curve[k - 1] > 2.0)
    assert 1 <= k <= 16


def test_a_watercolour_needs_no_components():
    cap = synth.make_watercolour(64, 48, seed=1)
    asset, _, basis, stack, r = fit_asset(cap, model_name="diffuse", k=16)
    k, curve = choose_components(basis, 2.0, stack, r, return_curve=True)
    assert k == 0 and curve[0] < 2.0


@pytest.mark.parametrize("bits,limit", [(8, 0.5), (16, 0.01)])
def test_quantised_asset_renders_like_the_float_asset(oil_heldout, oil, bits, limit):
    asset, model, basis, *_ = oil_heldout
    scale, bias = scale_bias_from_bounds(basis.coeff_lo, basis.coeff_hi, bits)
    q = quantize(asset.coeffs, bits, scale, bias)
    # Bounds from the PCA state alone: no coefficient is clamped.
    top = bias + scale * (2**bits - 1)
    assert np.all(asset.coeffs >= bias - 1e-6) and np.all(asset.coeffs <= top + 1e-6)
    qasset = dataclasses.replace(asset, coeffs=q)
    lights = [oil.lights[j] for j in range(0, oil.n_lights, 7)]
    f = np.stack([relight(asset, li, model=model) for li in lights])
    g = np.stack([relight(qasset, li, model=model) for li in lights])
    rms = metrics.rms_grey(g, f)
    assert 0.0 < rms < limit


@pytest.mark.parametrize("name", ["paper", "diffuse", "auto", "ptm", "hsh2", "hsh3"])
def test_every_model_renders_its_captured_lights_back(name):
    cap = synth.make_oil(24, 18, seed=2)
    asset, model, *_ = fit_asset(cap, model_name=name, k=None)
    stack, _ = capture_stack(cap)
    for j in (3, 30):
        img = relight(asset, cap.lights[j])  # the model from get_model(asset.model)
        np.testing.assert_allclose(img.reshape(-1, 3), stack[:, j], atol=5e-5)
    # Between two captured lights: finite, in range, and between the two photographs' mean levels.
    mid = 0.5 * (cap.lights[20] + cap.lights[21])
    img = relight(asset, mid)
    assert np.all(np.isfinite(img)) and 0.0 <= img.min() and img.max() <= 1.0
    lo, hi = sorted((stack[:, 20].mean(), stack[:, 21].mean()))
    assert lo - 0.01 <= img.mean() <= hi + 0.01
