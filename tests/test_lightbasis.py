"""The light-basis family: basis functions, fits from moments, validation, choice (known truth)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from paintlight import lightbasis as lb
from paintlight.models.linear import hsh_basis, ptm_basis
from paintlight.residual import PCAState
from paintlight.synth import dome_directions


def _moments(Y):
    P = Y.shape[0]
    return lb.moments(PCAState.empty(Y[0].size).update(Y.reshape(P, -1)))


def _hemisphere_grid(n=500):
    # midpoint rule in (t = cos theta, phi): d omega = dt dphi
    t = (np.arange(n) + 0.5) / n
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    T, PH = np.meshgrid(t, phi, indexing="ij")
    s = np.sqrt(1 - T * T)
    L = np.stack([s * np.cos(PH), s * np.sin(PH), T], axis=-1).reshape(-1, 3)
    return L, (1.0 / n) * (2 * np.pi / (2 * n))


@pytest.mark.parametrize("order", [2, 3])
def test_low_hsh_orders_are_the_rti_tools_basis(order):
    L = dome_directions(30)
    np.testing.assert_array_equal(lb.hsh_values(L, order), hsh_basis(L, order))
    np.testing.assert_array_equal(lb.LightBasis("ptm").values(L), ptm_basis(L))


@pytest.mark.parametrize("order", [4, 6, 8])
def test_general_hsh_is_orthonormal_over_the_hemisphere(order):
    L, w = _hemisphere_grid()
    B = lb.hsh_values(L, order)
    gram = B.T @ B * w
    assert B.shape[1] == order * order
    np.testing.assert_allclose(gram, np.eye(order * order), atol=2e-3)


def test_classic_fits_equal_per_pixel_least_squares():
    rng = np.random.default_rng(0)
    L = dome_directions(24)
    Y = rng.uniform(0, 1, size=(500, 24, 3)).astype(np.float32)
    mean, cov = _moments(Y)
    Lnew = dome_directions(7, 50.0, 2)
    bases = {"ptm": ptm_basis, "hsh2": lambda v: hsh_basis(v, 2), "hsh3": lambda v: hsh_basis(v, 3)}
    for family, fn in bases.items():
        B = fn(L)
        rep, enc = lb.build(family, mean, cov, L, 3)
        q = enc.encode(Y)
        assert rep.n_planes == B.shape[1] * 3
        ref = np.stack([np.linalg.lstsq(B, Y[:, :, c].T, rcond=None)[0].T for c in range(3)], axis=-1)
        np.testing.assert_allclose(q.reshape(500, -1, 3), ref, atol=2e-4)
        pred = lb.predict(rep, q, Lnew)
        np.testing.assert_allclose(pred, np.einsum("nb,pbc->pnc", fn(Lnew), ref), atol=2e-4)


def test_lightpca_with_every_plane_is_the_ridge_fit():
    rng = np.random.default_rng(1)
    L = dome_directions(30)
    Y = rng.uniform(0, 1, size=(400, 30, 3)).astype(np.float32)
    mean, cov = _moments(Y)
    basis = lb.LightBasis("hsh", order=4)
    lam = 1e-3
    rep, enc = lb.build("lightpca", mean, cov, L, 3, basis=basis, ridge=lam, n_planes=16 * 3)
    A = lb.fit_operator(basis, L, lam)
    Lnew = dome_directions(9, 60.0, 3)
    ref = np.einsum("nb,bk,pkc->pnc", basis.values(Lnew), A, Y.astype(np.float64))
    np.testing.assert_allclose(lb.predict(rep, enc.encode(Y), Lnew), ref, atol=2e-4)


@pytest.mark.parametrize("m", [1, 16, 108])
def test_eigenvectors_from_the_lights_side_are_those_of_the_whole_product(m):
    """With more basis functions than lights (HSH order 8 on 36), the top eigenvectors of
    (M (x) I) cov (M (x) I)^T come from a 108 x 108 problem: the same vectors, signs included."""
    rng = np.random.default_rng(5)
    M = rng.normal(size=(64, 36))
    X = rng.normal(size=(400, 108)) * np.linspace(2.0, 0.1, 108)  # distinct variances
    cov = X.T @ X / 400
    P = np.kron(M, np.eye(3))
    np.testing.assert_array_equal(lb._kron_channels(M, 3), P)
    ref = lb._top_eigvecs(P @ cov @ P.T, m)
    got = lb._top_eigvecs_of_product(M, cov, 3, m)
    assert got.shape == (192, m)
    np.testing.assert_allclose(got, ref, atol=1e-7)


def test_fewer_planes_keep_the_most_variance_in_the_fit_norm():
    # data that is exactly rank 2 over the lights: two planes reproduce the ridge fit exactly
    rng = np.random.default_rng(2)
    L = dome_directions(30)
    basis = lb.LightBasis("hsh", order=4)
    shapes = rng.uniform(0, 1, size=(2, 30, 3))
    w = rng.uniform(0, 1, size=(600, 2))
    Y = (0.1 + w @ shapes.reshape(2, -1)).reshape(600, 30, 3).astype(np.float32)
    mean, cov = _moments(Y)
    full, efull = lb.build("lightpca", mean, cov, L, 3, basis=basis, ridge=1e-3, n_planes=48)
    two, etwo = lb.build("lightpca", mean, cov, L, 3, basis=basis, ridge=1e-3, n_planes=2)
    one, eone = lb.build("lightpca", mean, cov, L, 3, basis=basis, ridge=1e-3, n_planes=1)
    p_full = lb.predict(full, efull.encode(Y), L)
    np.testing.assert_allclose(lb.predict(two, etwo.encode(Y), L), p_full, atol=1e-4)
    assert np.abs(lb.predict(one, eone.encode(Y), L) - p_full).max() > 1e-2


def test_relight_rbf_weights_are_normalised_gaussians():
    L = dome_directions(20)
    b = lb.LightBasis("nrbf", sigma=lb.RBF_SIGMA, centres=tuple(map(tuple, L)))
    q = dome_directions(5, 40.0, 1)
    W = b.values(q)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    d2 = np.sum((q[:, None] - L[None]) ** 2, axis=-1)
    ref = np.exp(-d2 / lb.RBF_SIGMA**2)
    np.testing.assert_allclose(W, ref / ref.sum(axis=1, keepdims=True), rtol=1e-9)
    # far from every light the weights still sum to 1 (no 0/0)
    far = b.values(np.array([[0.0, -1.0, 0.0]]))
    assert np.isfinite(far).all() and abs(far.sum() - 1) < 1e-12


def test_rbf_keeps_nine_image_components():
    rng = np.random.default_rng(3)
    L = dome_directions(24)
    Y = rng.uniform(0, 1, size=(300, 24, 3)).astype(np.float32)
    mean, cov = _moments(Y)
    rep, enc = lb.build("rbf", mean, cov, L, 3)
    assert rep.n_planes == 9 and rep.basis.kind == "nrbf" and rep.basis.size == 24
    # the components are orthonormal image-space PCA directions
    U = rep.components.reshape(9, -1)
    np.testing.assert_allclose(U @ U.T, np.eye(9), atol=1e-5)


def test_cumulative_errors_equal_direct_predictions():
    rng = np.random.default_rng(4)
    L = dome_directions(30)
    Y = rng.uniform(0, 1, size=(700, 30, 3)).astype(np.float32)
    mean, cov = _moments(Y)
    tr, te = np.arange(0, 30, 1)[np.arange(30) % 5 != 1], np.arange(1, 30, 5)
    idx = (tr[:, None] * 3 + np.arange(3)).ravel()
    rep, enc = lb.build("lightpca", mean[idx], cov[np.ix_(idx, idx)], L[tr], 3,
                        basis=lb.LightBasis("hsh", order=4), ridge=1e-3, n_planes=10)
    q = enc.encode(Y[:, tr])
    E = lb._cumulative_errors(rep, q, Y[:, te], L[te])
    for k in (1, 4, 10):
        pred = lb.predict(rep.truncate(k), q[:, :k], L[te])
        direct = np.mean((255.0 * (pred - Y[:, te])) ** 2, axis=(0, 2))
        np.testing.assert_allclose(E[k - 1], direct, rtol=1e-6)


def test_interior_lights_of_a_dome_and_an_arc():
    L = dome_directions(48, 75.0, 4)
    inside = lb.interior_lights(L)
    lowest = L[:, 2] <= L[:, 2].min() + 1e-9
    assert not inside[lowest].any()
    assert inside[L[:, 2] > 0.9].all()
    ang = np.radians(np.linspace(-50, 50, 21))
    arc = np.stack([np.sin(ang), np.zeros_like(ang), np.cos(ang)], axis=1)
    ins = lb.interior_lights(arc)
    assert not ins[0] and not ins[-1] and ins[1:-1].all()


def _gnomonic(L):
    return L[:, :2] / np.maximum(L[:, 2:3], 1e-6)


def _qhull_vertices(g):
    from scipy.spatial import ConvexHull

    return np.sort(ConvexHull(g).vertices)


def test_hull_vertices_are_qhulls_on_domes_and_on_random_lights_with_repeats_and_collinear_points():
    sets = [dome_directions(n, spread, rings) for n in (12, 24, 43, 48, 81, 150)
            for spread in (45.0, 75.0, 85.0) for rings in (1, 3, 4, 6)]
    rng = np.random.default_rng(7)
    for i in range(600):
        v = rng.normal(size=(int(rng.integers(5, 150)), 3))
        v[:, 2] = np.abs(v[:, 2]) + 0.2
        if i % 2:
            v = np.round(v, 1)  # lights on one another's edges (and repeats, dropped below)
        sets.append(v / np.linalg.norm(v, axis=1, keepdims=True))
    # a light at the horizon: its projection lies a million times farther out than the others'
    sets.append(np.vstack([dome_directions(43, 75.0, 4), [[0.96, 0.27, 1e-7]]]))
    for L in sets:
        g = _gnomonic(L)
        # of repeated points (to rounding: parallel vectors) Qhull keeps one as a vertex, which one
        # depending on its order of work
        g = g[np.sort(np.unique(np.round(g, 9), axis=0, return_index=True)[1])]
        np.testing.assert_array_equal(lb.hull_vertices(g), _qhull_vertices(g))
    # a repeated hull vertex: its first occurrence is the vertex
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5], [1.0, 0.0], [0.5, 0.0]])
    assert lb.hull_vertices(square).tolist() == [0, 1, 2, 3]


def test_hull_vertices_are_qhulls_on_the_real_captures_lights():
    from workflow.capture import parse_lp_text

    root = Path(os.environ.get("PAINTLIGHT_REALRTI")
                or Path(__file__).resolve().parents[2] / "shared" / "data" / "realrti")
    files = sorted(root.glob("*/*.lp"))
    if not files:
        pytest.skip(f"no real captures' light files under {root} (shared data absent)")
    for lp in files:
        L = np.array([e.xyz for e in parse_lp_text(lp.read_text(), str(lp))], dtype=np.float64)
        g = _gnomonic(L)
        np.testing.assert_array_equal(lb.hull_vertices(g), _qhull_vertices(g), err_msg=str(lp))


def test_choose_takes_the_fewest_bytes_that_reach_the_target():
    c1 = lb.Candidate("lightpca", lb.LightBasis("hsh", order=4), 1e-3)
    c2 = lb.Candidate("lightpca", lb.LightBasis("hsh", order=6), 1e-3)
    table = [
        {"candidate": c1, "planes": [1, 2, 3, 4], "typical": [9.0, 5.0, 3.9, 3.0], "rms": [0, 0, 0, 0]},
        {"candidate": c2, "planes": [1, 2, 3, 4], "typical": [9.5, 4.5, 3.5, 2.0], "rms": [0, 0, 0, 0]},
    ]
    pick = lb.choose(table, 4, target_rms=4.0)
    assert (pick["candidate"], pick["planes"], pick["reached"]) == (c2, 3, True)
    pick = lb.choose(table, 4, target_rms=1.0)
    assert (pick["candidate"], pick["planes"], pick["reached"]) == (c2, 4, False)
    # no target: the lowest error, then the fewest planes within 1 % of it
    table[1]["typical"][2] = 2.015
    pick = lb.choose(table, 4)
    assert (pick["candidate"], pick["planes"]) == (c2, 3)
    # the budget bounds the planes
    pick = lb.choose(table, 2)
    assert (pick["candidate"], pick["planes"]) == (c2, 2)


def test_validation_prefers_the_smooth_basis_on_smooth_data():
    # a smooth Lambertian-like field sampled at dome lights with noise: a ridge HSH fit predicts held-out
    # lights far better than the interpolating normalised RBF
    rng = np.random.default_rng(5)
    L = dome_directions(40)
    N = rng.normal(size=(800, 3)) * [0.3, 0.3, 0] + [0, 0, 1]
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    alb = rng.uniform(0.2, 0.8, size=(800, 1, 3))
    Y = (alb * np.clip(N @ L.T, 0, None)[..., None]) ** (1 / 2.2)
    Y = np.clip(Y + rng.normal(0, 0.004, Y.shape), 0, 1).astype(np.float32)
    mean, cov = _moments(Y)
    cands = lb.candidates(L) + [lb.Candidate("rbf")]
    table = lb.validation_table(cands, mean, cov, Y, L, 3, 16)
    pick = lb.choose(table, 16)
    assert pick["candidate"].family == "lightpca"
    rbf = next(r for r in table if r["candidate"].family == "rbf")
    assert pick["heldout_rms"] < 0.5 * rbf["typical"][0]


def test_describe_round_trips():
    b = lb.kernel_basis(dome_directions(12), 3.0)
    assert lb.LightBasis.from_dict(b.to_dict()) == b
    rep = lb.Representation("lightpca", lb.LightBasis("hsh", order=5), np.zeros((25, 3), np.float32),
                            np.zeros((4, 25, 3), np.float32), 1e-3)
    again = lb.representation_from_meta(rep.describe(), rep.mean, rep.components)
    assert again.basis == rep.basis and again.ridge == rep.ridge and again.family == "lightpca"
