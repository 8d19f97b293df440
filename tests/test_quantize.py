"""Quantised coefficient planes: round-trip error bounds, clamping, and the cost in a render."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from paintlight import metrics
from paintlight.errors import InputError
from paintlight.quantize import (
    dequantize,
    quantize,
    scale_bias_from_bounds,
    scale_bias_from_sample,
    scale_bias_from_variances,
)
from paintlight.render import relight
from tests.test_render import MODEL, build_asset, make_scene


@pytest.mark.parametrize("bits", [8, 16])
def test_round_trip_error_is_half_a_step_and_outliers_clamp(bits):
    rng = np.random.default_rng(0)
    sd = np.array([1.0, 0.1, 0.01, 0.0], dtype=np.float32)
    c = (rng.standard_t(4, size=(40, 30, 4)) * sd).astype(np.float32)
    scale, bias = scale_bias_from_variances((c.reshape(-1, 4) ** 2).mean(axis=0), bits, z=5.0)
    np.testing.assert_allclose(
        bias[:3], -5.0 * np.sqrt((c[..., :3].reshape(-1, 3) ** 2).mean(axis=0)), rtol=1e-6
    )
    qp = quantize(c, bits, scale, bias)
    assert qp.q.dtype == (np.uint8 if bits == 8 else np.uint16) and qp.q.shape == c.shape
    back = dequantize(qp)
    lo, hi = bias, bias + scale * (2**bits - 1)
    inside = (c >= lo) & (c <= hi)
    err = np.abs(back - c)
    # Inside the range: at most half a step (plus float32 rounding of the mapping).
    eps = np.finfo(np.float32).eps
    bound = 0.5 * scale + 4 * eps * (np.abs(bias) + np.abs(c))
    assert np.all(err[inside] <= bound[inside])
    # Outside: clamped to the nearest end.
    assert np.all(back[c > hi] == pytest.approx(np.broadcast_to(hi, c.shape)[c > hi], rel=1e-6))
    assert inside.mean() > 0.99  # heavy tails, but only a few samples beyond 5 sigma
    # The constant (zero-variance) plane comes back exactly.
    np.testing.assert_array_equal(back[..., 3], c[..., 3])
    # Uniform rounding error: RMS = step / sqrt(12) on a well-covered plane.
    np.testing.assert_allclose(
        np.sqrt(np.mean((back - c)[..., 0][inside[..., 0]] ** 2)), scale[0] / np.sqrt(12), rtol=0.1
    )


def test_scale_bias_from_sample_uses_quantiles():
    x = np.linspace(-1.0, 3.0, 10001, dtype=np.float32)[:, None] * np.array([1.0, 2.0], np.float32)
    scale, bias = scale_bias_from_sample(x, 8, clip_quantile=0.0)
    np.testing.assert_allclose(bias, [-1.0, -2.0], rtol=1e-6)
    np.testing.assert_allclose(scale, [4.0 / 255, 8.0 / 255], rtol=1e-6)
    s2, b2 = scale_bias_from_sample(x, 16, clip_quantile=0.1)
    np.testing.assert_allclose(b2, [-0.6, -1.2], rtol=1e-4)
    np.testing.assert_allclose(s2, [3.2 / 65535, 6.4 / 65535], rtol=1e-4)
    # Without scale and bias, quantize derives them from the data itself (uniform data: nothing
    # is worth clamping, so the full range and half a step of error).
    qp = quantize(x, 16)
    np.testing.assert_allclose(qp.bias, [-1.0, -2.0], rtol=1e-6)
    assert np.all(np.abs(qp.dequantize() - x) <= 0.5 * qp.scale * 1.01)


def test_error_minimising_range_clamps_rare_outliers_only_when_it_pays():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(200_000, 1)).astype(np.float32)
    x[:3] = 1e4  # three wild values: clamping them costs 3/2e5 * 1e8 = 1.5e3 in mean square ...
    s8, b8 = scale_bias_from_sample(x, 8)
    # ... far more than a coarse step would (1e4 / 255)^2 / 12 = 128: the range keeps them.
    assert b8[0] + 255 * s8[0] >= 1e4 * (1 - 1e-6)
    y = rng.normal(size=(200_000, 1)).astype(np.float32)
    y[:3] = 30.0  # moderate outliers: the trade-off could go either way

    def cost(lo, hi):  # the objective, evaluated directly
        return float(np.mean((y - np.clip(y, lo, hi)) ** 2) + ((hi - lo) / 255) ** 2 / 12)

    s, b = scale_bias_from_sample(y, 8)
    chosen = cost(b[0], b[0] + 255 * s[0])
    # No worse than either simple choice: the full range, or clamping at the 1e-3 quantiles.
    assert chosen <= min(cost(float(y.min()), float(y.max())), cost(*np.quantile(y, [1e-3, 1 - 1e-3]))) + 1e-9


def test_bad_arguments_raise_input_error():
    c = np.zeros((3, 2), np.float32)
    with pytest.raises(InputError, match="8 or 16"):
        quantize(c, 12)
    with pytest.raises(InputError, match="both"):
        quantize(c, 8, scale=np.ones(2))
    with pytest.raises(InputError, match="2 values"):
        quantize(c, 8, np.ones(3), np.zeros(3))
    with pytest.raises(InputError, match="positive"):
        quantize(c, 8, np.zeros(2), np.zeros(2))
    with pytest.raises(InputError, match="quantile"):
        scale_bias_from_sample(c, 8, clip_quantile=0.7)


@pytest.fixture(scope="module")
def oil():
    scene = make_scene(H=24, W=28, seed=7)
    asset, _, basis = build_asset(scene, k=12)
    return scene, asset, basis


# The stand-in Lambertian model leaves every specular highlight in the residual, a harder case
# than the paper's model (tests/test_render_oil.py holds the 0.5 grey-level bound for it):
# the guaranteed range is wide here, so 8 bits cost up to a grey level.
@pytest.mark.parametrize(
    "bits,rule,limit", [(8, "bounds", 1.0), (16, "bounds", 0.01), (8, "data", 0.5), (16, "variances", 0.05)]
)
def test_quantised_asset_renders_like_the_float_asset(oil, bits, rule, limit):
    scene, asset, basis = oil
    c = asset.coefficient_array()
    if rule == "bounds":
        scale, bias = scale_bias_from_bounds(basis.coeff_lo, basis.coeff_hi, bits)
        # Guaranteed range: nothing clamped.
        assert np.all(c >= bias - 1e-6) and np.all(c <= bias + scale * (2**bits - 1) + 1e-6)
    elif rule == "variances":
        scale, bias = scale_bias_from_variances(basis.variances, bits)
    else:  # the error-minimising range of all the coefficients (an in-memory asset)
        scale, bias = scale_bias_from_sample(c, bits)
    qasset = dataclasses.replace(asset, coeffs=quantize(c, bits, scale, bias))
    lights = [scene["lights"][j] for j in (0, 9, 21, 33)] + [np.array([0.2, 0.0, 0.98])]
    f = np.stack([relight(asset, li, model=MODEL) for li in lights])
    q = np.stack([relight(qasset, li, model=MODEL) for li in lights])
    rms = metrics.rms_grey(q, f)
    assert rms < limit
    assert rms > 0.0  # quantisation does cost something: the test can see it


