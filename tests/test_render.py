"""Relighting: interpolation weights, reproduction of captured lights, held-out accuracy.

The scene is built here from known truth (Lambert + Blinn-Phong + cast shadows on an arc, as the
synthetic oil), and the model is a small linear Lambertian stand-in implementing
``paintlight.models.base.Model``, so these tests pin the renderer independently of the kernel.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from paintlight import metrics
from paintlight.asset import Asset
from paintlight.color import encode, to_uint8
from paintlight.errors import InputError
from paintlight.models.base import FitResult, Model
from paintlight.quantize import quantize, scale_bias_from_bounds
from paintlight.render import basis_weights, component_curve, relight, render_display
from paintlight.residual import compress

# ----------------------------------------------------------------------------- test fixtures


class LinearLambert(Model):
    """``I = max(L . b_c, 0)`` per channel: a 3-vector ``b`` (albedo times normal) per pixel."""

    name = "linear-lambert"

    def _L(self, L, P):
        L = np.asarray(L, dtype=np.float64)
        return np.broadcast_to(L, (P,) + L.shape) if L.ndim == 2 else L

    def fit(self, stack, L, *, V=None, saturated=None):
        P = stack.shape[0]
        Lp = self._L(L, P)  # (P, K, 3)
        A = np.einsum("pki,pkj->pij", Lp, Lp) + 1e-9 * np.eye(3)
        rhs = np.einsum("pki,pkc->pic", Lp, stack.astype(np.float64))
        b = np.linalg.solve(A, rhs)  # (P, 3, C)
        return FitResult({"b": b.astype(np.float32)})

    def evaluate(self, params, L, V=None):
        b = params["b"].astype(np.float32)
        Lp = self._L(L, b.shape[0]).astype(np.float32)
        return np.maximum(np.einsum("pki,pic->pkc", Lp, b), 0.0).astype(np.float32)

    def param_shapes(self, channels):
        return {"b": (3, channels)}


MODEL = LinearLambert()
ARC_DEG = np.arange(-52.5, 52.6, 2.5)  # 43 lights, 2.5 degrees apart, as the paper's oil set


def arc_dirs(deg):
    t = np.deg2rad(np.asarray(deg, dtype=np.float64))
    return np.stack([np.sin(t), np.zeros_like(t), np.cos(t)], axis=-1)


def make_scene(H=18, W=22, seed=0, kind="directions", noise=0.002, rig="arc"):
    """Known-truth stack ``(H*W, K, 3)`` with speculars and cast shadows the stand-in cannot fit."""
    rng = np.random.default_rng(seed)
    if rig == "arc":
        dirs = arc_dirs(ARC_DEG)
    else:
        rings = [(e, a) for e in (75, 55, 35, 20) for a in np.arange(0, 360, 360 / (6 + 3 * (75 - e) // 20))]
        e, a = np.deg2rad(np.array(rings)).T
        dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    K = dirs.shape[0]
    yy, xx = np.mgrid[0:H, 0:W]
    h = 0.6 * np.sin(xx / 2.3 + rng.uniform(0, 6)) * np.cos(yy / 3.1) + 0.2 * rng.normal(size=(H, W))
    gy, gx = np.gradient(h)
    N = np.stack([-gx, gy, np.ones_like(h)], axis=-1)
    N = (N / np.linalg.norm(N, axis=-1, keepdims=True)).reshape(-1, 3)
    kd = rng.uniform(0.15, 0.6, size=(H * W, 3))
    ks = rng.uniform(0.05, 0.35, size=(H * W, 1)) * np.ones(3)
    width_mm, height_mm = 220.0, 180.0
    if kind == "positions":
        lights = dirs * 900.0  # lamps 0.9 m from the centre
        from paintlight.geometry import light_directions, pixel_positions_mm

        xy = pixel_positions_mm(slice(0, H), slice(0, W), H, W, width_mm, height_mm)
        Lp = light_directions(lights, "positions", xy).astype(np.float64)
    else:
        lights = dirs
        Lp = np.broadcast_to(dirs, (H * W, K, 3))
    ndl = np.einsum("pki,pi->pk", Lp, N)
    Hv = Lp + np.array([0.0, 0.0, 1.0])
    Hv /= np.linalg.norm(Hv, axis=-1, keepdims=True)
    spec = np.maximum(np.einsum("pki,pi->pk", Hv, N), 0) ** 40
    # Cast shadows: a third of the pixels lie behind a ridge for low lights from one side.
    angle = np.rad2deg(np.arctan2(Lp[..., 0], Lp[..., 2]))
    limit = np.where(rng.random(H * W) < 0.33, rng.uniform(-55, -20, H * W), -90.0)
    lit = angle > limit[:, None]
    img = lit[..., None] * (kd[:, None] * np.maximum(ndl, 0)[..., None] + ks[:, None] * spec[..., None])
    img = img + noise * rng.normal(size=img.shape)
    return {
        "stack": np.clip(img, 0, 1).astype(np.float32),
        "lights": lights,
        "dirs": dirs.astype(np.float32),
        "kind": kind,
        "rig": rig,
        "H": H,
        "W": W,
        "width_mm": width_mm,
        "height_mm": height_mm,
    }


def build_asset(scene, idx=None, k=None, bits=None, model=MODEL):
    """Fit ``model`` on lights ``idx``, compress the residual with k components, as the pipeline does.

    Returns ``(asset, params, basis)``; ``bits`` quantises the coefficients with the bounds rule.
    """
    K = scene["stack"].shape[1]
    idx = np.arange(K) if idx is None else np.asarray(idx)
    stack = scene["stack"][:, idx]
    lights = scene["lights"][idx]
    H, W = scene["H"], scene["W"]
    if scene["kind"] == "positions":
        from paintlight.geometry import light_directions, pixel_positions_mm

        xy = pixel_positions_mm(slice(0, H), slice(0, W), H, W, scene["width_mm"], scene["height_mm"])
        L = light_directions(lights, "positions", xy)
    else:
        L = scene["dirs"][idx]
    params = model.fit(stack, L).params
    residual = stack - model.evaluate(params, L)
    basis, coeffs = compress(residual, k)
    mean, comps = basis.for_asset(len(idx), stack.shape[2])
    coeffs = coeffs.reshape(H, W, -1)
    if bits is not None:
        coeffs = quantize(coeffs, bits, *scale_bias_from_bounds(basis.coeff_lo, basis.coeff_hi, bits))
    asset = Asset(
        model=model.name,
        params={n: v.reshape((H, W) + v.shape[1:]) for n, v in params.items()},
        light_dirs=scene["dirs"][idx],
        light_kind=scene["kind"],
        light_positions_mm=lights if scene["kind"] == "positions" else None,
        rig=scene["rig"],
        width_mm=scene["width_mm"],
        height_mm=scene["height_mm"],
        colorspace="srgb",
        residual_mean=mean,
        residual_basis=comps,
        coeffs=coeffs,
    )
    return asset, params, basis


# ----------------------------------------------------------------------------- weights


def test_arc_weights_one_hot_at_captured_lights_and_linear_between():
    dirs = arc_dirs(ARC_DEG)
    for method in ("linear", "cubic"):
        W = basis_weights(dirs, dirs, "arc", method=method)
        np.testing.assert_array_equal(W, np.eye(len(dirs)))
    # Between lights 10 and 11 (angles -27.5 and -25), 40% of the way: 0.6 / 0.4.
    w = basis_weights(arc_dirs(-27.5 + 0.4 * 2.5), dirs, "arc")
    assert np.count_nonzero(w) == 2
    np.testing.assert_allclose(w[[10, 11]], [0.6, 0.4], atol=1e-12)
    # Inside the range the weights are a partition of unity, for both methods.
    inside = arc_dirs(np.random.default_rng(0).uniform(-52.5, 52.5, 50))
    for method in ("linear", "cubic"):
        np.testing.assert_allclose(
            basis_weights(inside, dirs, "arc", method=method).sum(axis=1), 1.0, atol=1e-12
        )
    assert basis_weights(inside, dirs, "arc").min() >= 0.0


def test_arc_weights_fade_beyond_the_ends_and_off_the_plane():
    dirs = arc_dirs(ARC_DEG)
    end = basis_weights(arc_dirs([52.5 + 5.0, 52.5 + 10.0, 80.0]), dirs, "arc", fade_deg=10.0)
    # Half the fade angle beyond the last light: smoothstep(0.5) = 0.5, all on the last light.
    np.testing.assert_allclose(end[0, -1], 0.5, atol=1e-12)
    assert end[0, :-1].sum() == 0 and end[1:].sum() == 0
    # A light 3 degrees off the arc's plane above light 21 (the zenith): fade s(0.3).
    b = np.deg2rad(3.0)
    w = basis_weights(np.array([0.0, np.sin(b), np.cos(b)]), dirs, "arc", fade_deg=10.0)
    t = 0.3
    np.testing.assert_allclose(w.sum(), 1 - 3 * t**2 + 2 * t**3, atol=1e-9)
    assert np.argmax(w) == 21
    # Continuity: a tiny move of the light changes the weights by a tiny amount.
    d = np.deg2rad(np.linspace(40, 70, 3001))
    ws = basis_weights(np.stack([np.sin(d), 0 * d, np.cos(d)], 1), dirs, "arc")
    assert np.abs(np.diff(ws, axis=0)).max() < 0.02


def test_dome_weights_barycentric_inside_faded_outside():
    scene = make_scene(H=2, W=2, rig="dome")
    dirs = scene["dirs"].astype(np.float64)
    np.testing.assert_array_equal(basis_weights(dirs, dirs, "dome"), np.eye(len(dirs)))
    rng = np.random.default_rng(1)
    az = rng.uniform(0, 2 * np.pi, 200)
    el = np.deg2rad(rng.uniform(25, 89, 200))  # inside the cap spanned by the rings (20..75 deg)
    inside = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    W = basis_weights(inside, dirs, "dome")
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-9)
    assert W.min() >= -1e-12 and np.count_nonzero(W > 1e-12, axis=1).max() <= 3
    # Barycentric weights reproduce the light's (projected) position: a linear function is exact.
    from paintlight.render import _equidistant

    np.testing.assert_allclose(W @ _equidistant(dirs), _equidistant(inside), atol=1e-9)
    # Below the lowest ring: faded by the angle to the hull; below the horizon by more: nothing.
    low = basis_weights(
        np.array([[np.cos(np.deg2rad(15)), 0, np.sin(np.deg2rad(15))], [1.0, 0, -0.5]]),
        dirs,
        "dome",
        fade_deg=10.0,
    )
    assert 0.0 < low[0].sum() < 1.0 and low[1].sum() == 0.0
    # Continuous across the hull boundary.
    a = basis_weights(np.array([np.cos(np.deg2rad(20.001)), 0, np.sin(np.deg2rad(20.001))]), dirs, "dome")
    b = basis_weights(np.array([np.cos(np.deg2rad(19.999)), 0, np.sin(np.deg2rad(19.999))]), dirs, "dome")
    assert np.abs(a - b).max() < 1e-3


def test_weights_reject_bad_input():
    dirs = arc_dirs(ARC_DEG)
    with pytest.raises(InputError, match="rig"):
        basis_weights(dirs[0], dirs, "ring")
    with pytest.raises(InputError, match="non-zero"):
        basis_weights(np.zeros(3), dirs, "arc")
    with pytest.raises(InputError, match="method"):
        basis_weights(dirs[0], dirs, "arc", method="nearest")


# ----------------------------------------------------------------------------- rendering


@pytest.mark.parametrize("kind,rig", [("directions", "arc"), ("positions", "arc"), ("directions", "dome")])
def test_render_at_a_captured_light_reproduces_the_photograph(kind, rig):
    scene = make_scene(kind=kind, rig=rig)
    asset, params, _ = build_asset(scene)  # all K*C components, float coefficients
    H, W = scene["H"], scene["W"]
    for k in (0, 17, len(scene["lights"]) - 1):
        img = relight(asset, scene["lights"][k], model=MODEL, chunk_pixels=100)
        assert img.shape == (H, W, 3) and img.dtype == np.float32
        np.testing.assert_allclose(img.reshape(-1, 3), scene["stack"][:, k], atol=2e-5)
    # With fewer components: exactly the fit plus the truncated reconstruction at that light.
    img = relight(asset, scene["lights"][17], model=MODEL, components=3)
    L = asset.light_dirs[17:18] if kind == "directions" else None
    if L is not None:
        fit = MODEL.evaluate(params, L)[:, 0]
        c = asset.coefficient_array().reshape(H * W, -1)[:, :3]
        expect = fit + asset.residual_mean[17] + c @ asset.residual_basis[:3, 17]
        np.testing.assert_allclose(img.reshape(-1, 3), np.clip(expect, 0, 1), atol=1e-6)


def test_any_light_is_finite_clipped_and_windows_match():
    scene = make_scene(seed=3)
    asset, *_ = build_asset(scene, k=8)
    rng = np.random.default_rng(2)
    for light in [*rng.normal(size=(5, 3)), [0.5, 0.3, 0.81], [0, 0, 1e-3], [1e6, -1e6, 1.0]]:
        img = relight(asset, light, model=MODEL)
        assert np.all(np.isfinite(img)) and img.min() >= 0.0 and img.max() <= 1.0
    full = relight(asset, [0.3, 0.0, 0.95], model=MODEL)
    win = relight(asset, [0.3, 0.0, 0.95], model=MODEL, rows=slice(3, 11), cols=range(5, 20), chunk_pixels=7)
    np.testing.assert_array_equal(win, full[3:11, 5:20])
    assert relight(asset, [0.3, 0.0, 0.95], model=MODEL, rows=slice(5, 5)).shape == (0, 22, 3)
    idx = relight(asset, [0.3, 0.0, 0.95], model=MODEL, rows=[0, 4], cols=[1, 2, 21])
    np.testing.assert_array_equal(idx, full[np.ix_([0, 4], [1, 2, 21])])
    u8 = render_display(asset, [0.3, 0.0, 0.95], model=MODEL)
    assert u8.dtype == np.uint8
    np.testing.assert_array_equal(u8, to_uint8(encode(full, "srgb")))
    # Far from every captured light the residual has faded out: the model alone.
    off = np.array([0.0, 0.8, 0.6])
    model_only = np.clip(MODEL.evaluate({"b": asset.params["b"].reshape(-1, 3, 3)}, off[None] / 1.0), 0, 1)
    np.testing.assert_allclose(relight(asset, off, model=MODEL).reshape(-1, 3), model_only[:, 0], atol=1e-7)
    with pytest.raises(InputError, match="three numbers"):
        relight(asset, [1.0, 2.0], model=MODEL)
    with pytest.raises(InputError, match="components"):
        relight(asset, [0, 0, 1.0], model=MODEL, components=9)
    with pytest.raises(InputError, match="coefficient planes"):
        relight(dataclasses.replace(asset, coeffs=asset.coeffs[..., :5]), [0, 0, 1.0], model=MODEL)
    with pytest.raises(InputError, match="residual_mean"):
        relight(dataclasses.replace(asset, residual_mean=asset.residual_mean[:5]), [0, 0, 1.0], model=MODEL)
    # No residual at all (M = 0, empty mean): the model alone.
    bare = dataclasses.replace(
        asset, residual_mean=np.zeros((0, 3), np.float32), residual_basis=None, coeffs=None
    )
    np.testing.assert_allclose(relight(bare, off, model=MODEL).reshape(-1, 3), model_only[:, 0], atol=1e-7)


@pytest.mark.parametrize("kind", ["directions", "positions"])
def test_residual_beats_the_model_alone_on_held_out_lights(kind):
    scene = make_scene(H=24, W=28, seed=4, kind=kind)
    K = scene["stack"].shape[1]
    train, test = metrics.holdout_split(K)
    asset, *_ = build_asset(scene, idx=train, k=12)
    obs = scene["stack"][:, test]
    res = component_curve(asset, scene["lights"][test], obs, model=MODEL)
    rms = np.array(res["rms"])
    assert rms.shape == (13,)
    # Numbers against the metric: the curve's k = 12 is what relight + metrics.rms_grey give.
    renders = np.stack([relight(asset, scene["lights"][j], model=MODEL).reshape(-1, 3) for j in test], axis=1)
    np.testing.assert_allclose(rms[12], metrics.rms_grey(renders, obs), rtol=1e-4)
    # The residual carries the speculars and shadows the Lambertian stand-in misses.
    assert res["model_only"] > 8.0
    assert rms[12] < 0.7 * res["model_only"]
    assert rms[4] < rms[0] < res["model_only"]


def test_component_curve_rejects_mismatched_observations():
    scene = make_scene(H=6, W=5)
    asset, *_ = build_asset(scene, k=2)
    with pytest.raises(InputError, match="observed"):
        component_curve(asset, scene["lights"][:2], scene["stack"][:, :3], model=MODEL)
