"""Residual PCA as mergeable state: agreement with one full SVD, merge order, component choice."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from paintlight import metrics
from paintlight.errors import InputError
from paintlight.residual import (
    PCAState,
    PixelSample,
    choose_components,
    project,
    reconstruct,
    reconstruction_curve,
    replace_shift,
    to_features,
)


def _data(rng, N, F, offset):
    # Well-separated variances (ratio 2 per component) so components are defined up to sign.
    Q, _ = np.linalg.qr(rng.normal(size=(F, F)))
    scales = 2.0 ** -np.arange(F)
    Z = rng.normal(size=(N, F))
    Z -= Z.mean(axis=0)
    Z /= np.sqrt((Z**2).mean(axis=0))  # whiten the sample so the separation holds in it too
    return offset + (Z * scales) @ Q.T


def _svd_truth(X):
    mu = X.mean(axis=0)
    _, S, Vt = np.linalg.svd(X - mu, full_matrices=False)
    return mu, S**2 / X.shape[0], Vt


def _assert_matches_svd(basis, X, var_atol=1e-13):
    mu, var, Vt = _svd_truth(X)
    F = X.shape[1]
    np.testing.assert_allclose(basis.mean, mu, rtol=0, atol=1e-9 * max(1.0, np.abs(mu).max()))
    np.testing.assert_allclose(basis.variances, var[:F], rtol=1e-7, atol=var_atol)
    np.testing.assert_allclose(basis.total_variance, var.sum(), rtol=1e-7, atol=F * var_atol)
    # Eigenvector perturbation is bounded by the covariance error over the eigen-gap.
    gap = np.min(-np.diff(var[:F])) if F > 1 else 1.0
    comp_atol = 1e-7 + 10 * var_atol / gap
    for m in range(basis.n_components):
        s = np.sign(basis.components[m] @ Vt[m])
        np.testing.assert_allclose(basis.components[m], s * Vt[m], atol=comp_atol)
    np.testing.assert_allclose(basis.components @ basis.components.T, np.eye(basis.n_components), atol=1e-10)


@st.composite
def tiled_problem(draw):
    F = draw(st.integers(1, 7))
    N = draw(st.integers(F + 3, 80))
    n_cuts = draw(st.integers(0, min(6, N - 1)))
    cuts = sorted(draw(st.lists(st.integers(1, N - 1), min_size=n_cuts, max_size=n_cuts, unique=True)))
    seed = draw(st.integers(0, 2**31 - 1))
    offset = draw(st.sampled_from([0.0, 3.0, 1e3]))
    order = draw(st.permutations(list(range(n_cuts + 1))))
    fixed_shift = draw(st.booleans())
    return F, N, cuts, seed, offset, order, fixed_shift


@settings(max_examples=60, deadline=None)
@given(tiled_problem())
def test_tiles_merged_in_any_order_equal_one_svd(problem):
    F, N, cuts, seed, offset, order, fixed_shift = problem
    rng = np.random.default_rng(seed)
    X = _data(rng, N, F, offset)
    tiles = np.split(X, cuts)
    states = []
    for i, t in enumerate(tiles):
        # Each tile has its own shift (its first batch's mean, or a per-tile random reference):
        # merging must re-centre exactly.
        shift = rng.normal(size=F) * (1 + offset) if fixed_shift else None
        s = PCAState.empty(F, shift=shift)
        for part in np.array_split(t, 1 + i % 3):  # several updates per tile
            s = s.update(part)
        states.append(s)
    # A random merge order, folded left; and a balanced tree over the same order.
    left = PCAState.empty(F)
    for i in order:
        left = left.merge(states[i])
    level = [states[i] for i in order]
    while len(level) > 1:
        level = [
            level[j].merge(level[j + 1]) if j + 1 < len(level) else level[j] for j in range(0, len(level), 2)
        ]
    tree = level[0]
    assert left.n == tree.n == N
    # Float64 data, float64 products: agreement to machine precision times the squared distance
    # between the data and the shifts (the cancellation the shift exists to avoid).
    var_atol = 1e-14 * (1.0 + 2.0 * offset) ** 2
    _assert_matches_svd(left.finalize(), X, var_atol)
    _assert_matches_svd(tree.finalize(), X, var_atol)
    # The coefficient bounds (from the per-feature extremes alone) hold for every row.
    b = tree.finalize()
    c = (X - b.mean) @ b.components.T
    slack = 1e-9 * (1 + offset)
    assert np.all(c >= b.coeff_lo - slack) and np.all(c <= b.coeff_hi + slack)
    np.testing.assert_array_equal(left.xmin, X.min(axis=0))
    np.testing.assert_array_equal(tree.xmax, X.max(axis=0))


def test_float32_products_stay_accurate_with_an_offset():
    rng = np.random.default_rng(1)
    X = _data(rng, 50_000, 12, 0.25).astype(np.float32)
    state = PCAState.empty(12)
    for t in np.array_split(X, 7):
        state = state.merge(PCAState.empty(12).update(t))
    basis = state.finalize()
    _, var, Vt = _svd_truth(X.astype(np.float64))
    # float32 products: errors relative to the leading variance near float32 epsilon.
    np.testing.assert_allclose(basis.variances, var, rtol=1e-4, atol=2e-7 * var[0])
    assert np.min(np.abs(np.sum(basis.components[:6] * Vt[:6], axis=1))) > 1 - 1e-4


@pytest.mark.parametrize("dtype, top", [(np.uint8, 255), (np.uint16, 65535)])
def test_integer_samples_with_a_scale_give_the_state_of_their_scaled_values(dtype, top):
    """``update(X, scale)`` on stored integers is the state of ``scale * X`` (no float copy made)."""
    rng = np.random.default_rng(4)
    X = rng.integers(0, top + 1, size=(70_000, 9)).astype(dtype)  # more rows than one block
    scale = 1.0 / (0.97 * top)
    got = PCAState.empty(9).update(X[:40_000], scale=scale)
    got = got.merge(PCAState.empty(9).update(X[40_000:], scale=scale))
    want = PCAState.empty(9).update(X.astype(np.float64) * scale)
    assert got.n == want.n == 70_000
    mean_got, mean_want = got.shift + got.s1 / got.n, want.shift + want.s1 / want.n
    # float32 products (as for float32 data): agreement near float32's epsilon
    np.testing.assert_allclose(mean_got, mean_want, rtol=1e-6)
    cov = lambda st: (st.s2 - np.outer(st.s1, st.s1) / st.n) / st.n  # noqa: E731
    np.testing.assert_allclose(cov(got), cov(want), rtol=1e-5, atol=1e-7 * cov(want).max())
    np.testing.assert_allclose(got.xmin, X.min(axis=0) * scale, rtol=1e-12)
    np.testing.assert_allclose(got.xmax, X.max(axis=0) * scale, rtol=1e-12)
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(InputError, match="scale"):
            PCAState.empty(9).update(X[:10], scale=bad)


def test_pixel_sample_merges_keep_each_rows_data_and_dtype():
    """A merge gathers every kept row from its own side (8-bit data stays 8-bit)."""
    idx = np.arange(0, 5000, 7)
    data = (idx[:, None] * np.array([1, 3, 5])[None]) % 251
    a = PixelSample.empty(300, seed=3).update(idx[::2], stored=data[::2].astype(np.uint8))
    b = PixelSample.empty(300, seed=3).update(idx[1::2], stored=data[1::2].astype(np.uint8))
    merged = a.merge(b)
    whole = PixelSample.empty(300, seed=3).update(idx, stored=data.astype(np.uint8))
    assert merged.arrays["stored"].dtype == np.uint8
    np.testing.assert_array_equal(merged.index, whole.index)
    np.testing.assert_array_equal(merged.arrays["stored"], whole.arrays["stored"])
    rows_of_index = (merged.index[:, None] * np.array([1, 3, 5])) % 251
    np.testing.assert_array_equal(merged.arrays["stored"], rows_of_index)
    with pytest.raises(InputError, match="rows"):
        a.merge(PixelSample.empty(300, seed=3).update(idx[1::2], stored=data[1::2, :2].astype(np.uint8)))


def test_replace_shift_is_exact_and_finalize_ignores_the_shift():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(40, 5)) + 7.0
    a = PCAState.empty(5).update(X)
    b = replace_shift(a, np.full(5, -3.0))
    assert b.n == a.n and np.allclose(b.shift, -3.0)
    np.testing.assert_allclose(b.s1, (X + 3.0).sum(axis=0), rtol=1e-12)
    np.testing.assert_allclose(b.s2, (X + 3.0).T @ (X + 3.0), rtol=1e-12)
    np.testing.assert_allclose(a.finalize().variances, b.finalize().variances, rtol=1e-10)


def test_finalize_truncates_and_project_reconstruct_round_trip():
    rng = np.random.default_rng(3)
    P, K, C = 500, 6, 3
    r = rng.normal(size=(P, K, C)).astype(np.float32) * 0.01
    X = to_features(r)
    assert X.shape == (P, K * C) and np.shares_memory(X, r)
    full = PCAState.empty(K * C).update(X).finalize()
    assert full.n_components == K * C
    # All components: exact reconstruction (float32 rounding only).
    c = project(X, full)
    np.testing.assert_allclose(reconstruct(c, full), X, atol=1e-6)
    # k components: mean squared error equals the discarded variance.
    for k in (0, 3, 10):
        part = full.truncate(k)
        err = np.mean(np.sum((reconstruct(project(X, full, k), part) - X) ** 2, axis=1))
        np.testing.assert_allclose(err, full.total_variance - full.variances[:k].sum(), rtol=1e-3)
    small = PCAState.empty(K * C).update(X).finalize(max_components=4)
    np.testing.assert_allclose(small.variances, full.variances[:4], rtol=1e-12)
    mean, basis = small.for_asset(K, C)
    assert mean.shape == (K, C) and basis.shape == (4, K, C) and basis.dtype == np.float32
    np.testing.assert_allclose(basis[1].reshape(-1), small.components[1], rtol=1e-6)


def test_project_reads_float16_rows_as_their_float32_values_across_blocks():
    # float16 rows projected as they are (widened block by block) must give exactly the
    # coefficients of their float32 copy, past a block boundary
    from paintlight.residual import _BLOCK_ROWS

    rng = np.random.default_rng(4)
    X = (rng.normal(size=(_BLOCK_ROWS + 777, 12)) * 0.05).astype(np.float16)
    basis = PCAState.empty(12).update(X.astype(np.float32)).finalize()
    c16 = project(X, basis, 5)
    assert c16.dtype == np.float32 and c16.shape == (len(X), 5)
    np.testing.assert_array_equal(c16, project(X.astype(np.float32), basis, 5))
    # and the float32 path is the plain product (x - mu) U^T
    want = (X.astype(np.float64) - basis.mean) @ basis.components[:5].T
    np.testing.assert_allclose(c16, want, atol=1e-5)


def test_bad_input_raises_input_error():
    s = PCAState.empty(3)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        s.update(np.zeros((4, 5)))
    with pytest.raises(InputError, match="NaN"):
        s.update(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(InputError, match="zero pixels"):
        s.finalize()
    with pytest.raises(InputError, match="3 and 4"):
        s.merge(PCAState.empty(4))
    with pytest.raises(InputError, match="0..3"):
        s.update(np.eye(3)).finalize().truncate(4)


def test_pixel_sample_is_independent_of_tiling_and_order():
    H, W = 37, 53
    idx = np.arange(H * W).reshape(H, W)
    val = idx.astype(np.float32) * 2.0

    def sample_tiled(tile, reverse):
        parts = []
        for r in range(0, H, tile):
            for c in range(0, W, tile):
                i = idx[r : r + tile, c : c + tile].ravel()
                parts.append(PixelSample.empty(300, seed=5).update(i, v=val.ravel()[i]))
        if reverse:
            parts = parts[::-1]
        out = PixelSample.empty(300, seed=5)
        for p in parts:
            out = out.merge(p)
        return out

    a, b = sample_tiled(8, False), sample_tiled(13, True)
    whole = PixelSample.empty(300, seed=5).update(idx.ravel(), v=val.ravel())  # one batch > capacity
    assert len(a) == 300
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.index, whole.index)
    np.testing.assert_array_equal(whole.arrays["v"], 2.0 * whole.index)
    np.testing.assert_array_equal(a.arrays["v"], 2.0 * a.index)
    assert len(np.unique(a.index)) == 300
    # Uniform over the painting: the mean index of 300 uniform draws is within 4 standard errors.
    mean_expected, sd = (H * W - 1) / 2, (H * W) / np.sqrt(12 * 300)
    assert abs(a.index.mean() - mean_expected) < 4 * sd
    other_seed = PixelSample.empty(300, seed=6).update(idx.ravel(), v=val.ravel())
    assert len(np.intersect1d(other_seed.index, a.index)) < 100  # a different seed, a different sample


def _sample_scene(rng, P=3000, K=12, C=3, structure=0.03, noise=0.0):
    """Observations = a model term + a residual of rank 2 (+ noise); returns observed, residual."""
    model = rng.uniform(0.2, 0.7, size=(P, K, C)).astype(np.float32)
    a = rng.normal(size=(P, 2))
    U = rng.normal(size=(2, K * C))
    resid = (structure * a @ U).reshape(P, K, C) + noise * rng.normal(size=(P, K, C))
    obs = np.clip(model + resid, 0.0, 1.0).astype(np.float32)
    return obs, (obs - model).astype(np.float32)


def test_reconstruction_curve_matches_the_metric_and_falls_to_zero():
    rng = np.random.default_rng(4)
    obs, resid = _sample_scene(rng)
    basis = PCAState.empty(36).update(to_features(resid)).finalize()
    curve = reconstruction_curve(basis, obs, resid, "srgb", max_components=5)
    assert curve.shape == (6,)
    # k = 0: model + mean residual, scored exactly as paintlight.metrics scores it.
    model = obs - resid
    pred0 = model + basis.mean.reshape(12, 3).astype(np.float32)
    np.testing.assert_allclose(curve[0], metrics.rms_grey(pred0, obs, "srgb"), rtol=1e-5)
    assert curve[0] > 5.0  # the structured residual is several grey levels
    assert curve[2] < 0.05  # rank 2: two components explain it (up to float rounding)
    assert np.all(np.diff(curve[:3]) < 0)


def test_reconstruction_curve_is_the_metric_at_every_count_across_blocks():
    """The curve sums its errors block by block: each point is still the whole sample's metric."""
    from paintlight import residual

    rng = np.random.default_rng(11)
    obs, resid = _sample_scene(rng, P=5003, noise=0.004)  # 180,108 values: two whole blocks and a ragged one
    assert 2 < obs.size / residual._CURVE_BLOCK_VALUES < 3
    basis = PCAState.empty(36).update(to_features(resid)).finalize()
    curve = reconstruction_curve(basis, obs, resid, "srgb", max_components=6)
    R = to_features(resid)
    for k in range(7):
        pred = (obs - resid).reshape(len(obs), -1) + reconstruct(project(R, basis, k), basis.truncate(k))
        expect = metrics.rms_grey(pred.reshape(obs.shape), obs, "srgb")
        np.testing.assert_allclose(curve[k], expect, rtol=1e-5)


def test_choose_components_smallest_count_meeting_target():
    rng = np.random.default_rng(5)
    obs, resid = _sample_scene(rng, noise=0.002)
    basis = PCAState.empty(36).update(to_features(resid)).finalize()
    k, curve = choose_components(basis, 2.0, obs, resid, max_components=8, return_curve=True)
    assert k == 2 and curve[1] > 2.0 >= curve[2]
    # A loose target: the model alone (plus mean) already meets it, as for a watercolour.
    assert choose_components(basis, curve[0] + 0.1, curve=curve) == 0
    # An impossible target: the cap.
    assert choose_components(basis, 0.0, curve=curve, max_components=5) == 5
    # A model that explains everything needs nothing.
    clean_obs, clean_res = _sample_scene(rng, structure=0.0, noise=0.0)
    clean = PCAState.empty(36).update(to_features(clean_res)).finalize()
    assert choose_components(clean, 0.5, clean_obs, clean_res) == 0
    with pytest.raises(InputError, match="sample"):
        choose_components(basis, 2.0)


def test_state_and_sample_round_trip_through_arrays_bit_exactly(tmp_path):
    rng = np.random.default_rng(9)
    X = rng.normal(size=(50, 6)) * 1e-3 + 0.2
    state = PCAState.empty(6).update(X[:20]).merge(PCAState.empty(6).update(X[20:]))
    obs = X.astype(np.float32)
    sample = PixelSample.empty(10, seed=3).update(np.arange(50), observed=obs, k=X[:, 0] > 0.2)
    # through np.savez and back, as the pipeline stores tile partials
    np.savez(tmp_path / "p.npz", **{f"pca.{k}": v for k, v in state.to_arrays().items()},
             **{f"s.{k}": v for k, v in sample.to_arrays().items()})
    with np.load(tmp_path / "p.npz") as z:
        s2 = PCAState.from_arrays({k[4:]: z[k] for k in z.files if k.startswith("pca.")})
        p2 = PixelSample.from_arrays({k[2:]: z[k] for k in z.files if k.startswith("s.")})
    assert s2.n == 50 and isinstance(s2.n, int)
    for f in ("shift", "s1", "s2", "xmin", "xmax"):
        np.testing.assert_array_equal(getattr(s2, f), getattr(state, f))
        assert getattr(s2, f).dtype == np.float64
    np.testing.assert_array_equal(s2.finalize().components, state.finalize().components)
    assert (p2.capacity, p2.seed, len(p2)) == (10, 3, 10)
    np.testing.assert_array_equal(p2.index, sample.index)
    np.testing.assert_array_equal(p2.keys, sample.keys)
    assert sorted(p2.arrays) == ["k", "observed"]
    np.testing.assert_array_equal(p2.arrays["observed"], X[p2.index].astype(np.float32))
    np.testing.assert_array_equal(p2.arrays["k"], X[p2.index, 0] > 0.2)
    # an empty state has no shift: it survives as None, and merging the copy still works
    empty = PCAState.from_arrays(PCAState.empty(6).to_arrays())
    assert empty.shift is None and empty.merge(state).n == 50
    # the old per-field layout (or any stray key) is refused, so a stale partial is refitted
    with pytest.raises(InputError, match="keys"):
        PCAState.from_arrays({**state.to_arrays(), "shift.none": np.zeros(0)})
    with pytest.raises(InputError, match="keys"):
        PixelSample.from_arrays({**sample.to_arrays(), "arrays.dict": np.zeros(0)})
    with pytest.raises(InputError, match="rows"):
        PixelSample.from_arrays({**sample.to_arrays(), "array.observed": np.zeros((3, 6))})
