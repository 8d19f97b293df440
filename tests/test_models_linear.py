"""PTM and HSH: exact recovery of data in their own span, one forward model, errors."""

import numpy as np
import pytest

from paintlight.errors import FitError
from paintlight.models import get_model
from paintlight.models.linear import hsh_basis, ptm_basis
from tests.scenes import dome_lights


@pytest.mark.parametrize("name,M", [("ptm", 6), ("hsh2", 4), ("hsh3", 9)])
def test_exact_polynomial_data_is_recovered(name, M):
    L = dome_lights()
    rng = np.random.default_rng(1)
    model = get_model(name)
    assert model.param_shapes(3) == {"coef": (M, 3)}
    coef = rng.normal(0, 0.2, (50, M, 3)).astype(np.float32)
    stack = model.evaluate({"coef": coef}, L)
    assert stack.dtype == np.float32 and stack.shape == (50, len(L), 3)
    fit = model.fit(stack, L, saturated=np.zeros(stack.shape, bool))
    assert fit.params["coef"].dtype == np.float32
    np.testing.assert_allclose(fit.params["coef"], coef, atol=2e-5)
    assert fit.diagnostics["fit_rms"].max() < 1e-5
    assert fit.diagnostics["fit_rms"].dtype == np.float32
    assert fit.diagnostics["n_saturated"].dtype == np.int16
    # per-pixel light directions: same answer through the per-pixel normal equations
    Lp = np.broadcast_to(L, (50,) + L.shape).copy()
    fit_p = model.fit(stack, Lp, saturated=np.zeros(stack.shape, bool))
    np.testing.assert_allclose(fit_p.params["coef"], coef, atol=2e-4)


def test_ptm_basis_is_malzbenders():
    L = np.array([[0.6, 0.0, 0.8], [0.0, -0.6, 0.8]])
    np.testing.assert_allclose(ptm_basis(L), [[0.36, 0, 0, 0.6, 0, 1], [0, 0.36, 0, 0, -0.6, 1]], atol=1e-12)


def test_hsh_basis_is_orthonormal_on_the_hemisphere():
    # Monte-Carlo-free check: a fine quadrature of the upper hemisphere
    th = np.linspace(0, np.pi / 2, 400, endpoint=False) + np.pi / 1600
    ph = np.linspace(0, 2 * np.pi, 800, endpoint=False)
    T, Ph = np.meshgrid(th, ph, indexing="ij")
    L = np.stack([np.sin(T) * np.cos(Ph), np.sin(T) * np.sin(Ph), np.cos(T)], -1).reshape(-1, 3)
    dA = (np.sin(T) * (np.pi / 2 / 400) * (2 * np.pi / 800)).reshape(-1)
    B = hsh_basis(L, 3)
    gram = np.einsum("km,kn,k->mn", B, B, dA)
    np.testing.assert_allclose(gram, np.eye(9), atol=5e-3)


def test_censored_linear_fit_ignores_clipped_highlights():
    L = dome_lights()
    rng = np.random.default_rng(2)
    model = get_model("ptm", censor=True)
    coef = rng.normal(0, 0.3, (40, 6, 1)).astype(np.float32)
    coef[:, 5] += 0.8
    clean = model.evaluate({"coef": coef}, L)
    sat = clean >= 1.0
    assert sat.any(axis=(1, 2)).mean() > 0.2
    stack = np.minimum(clean, 1.0)
    cens = model.fit(stack, L, saturated=sat).params["coef"]
    plain = get_model("ptm").fit(stack, L, saturated=sat).params["coef"]
    err_c = np.abs(cens - coef).max(axis=(1, 2))
    err_p = np.abs(plain - coef).max(axis=(1, 2))
    hit = sat.any(axis=(1, 2))
    assert np.median(err_c[hit]) < 0.5 * np.median(err_p[hit])


def test_fewer_lights_than_coefficients_is_a_fit_error():
    L = dome_lights()[:5]
    with pytest.raises(FitError, match="6 parameters"):
        get_model("ptm").fit(np.zeros((3, 5, 3), np.float32), L)
