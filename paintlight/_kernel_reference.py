"""Reference fit with ``scipy.optimize.least_squares``, one pixel at a time (tests and benchmark).

The same objective as the kernel (``paintlight._kernel``): the paper-family model, non-negative
colours, ``n`` and the slopes bounded, shadowed samples left out, and saturated samples censored
(residual 0 where the prediction is at or above the recorded value). Several starts per pixel (a
grid of orientations and shininess); the best end point is the reference. It is slow by design:
it is what the vectorised kernel is measured against.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from paintlight._kernel import Geometry, lobe, normals_from_slopes


def _predict(x, L, X, geo: Geometry, C: int, jac: bool):
    m = geo.m
    if m == 1:
        a, b = x[0] * geo.axis[0], x[0] * geo.axis[1]
    else:
        a, b = x[0], x[1]
    N, inv = normals_from_slopes(np.float64(a), np.float64(b))
    n = np.exp(x[m])
    kd = x[m + 1 : m + 1 + C]
    ks = x[m + 1 + C : m + 1 + 2 * C]
    c = L @ N
    d = np.maximum(c, 0.0)
    s, ds_dh, ds_dlogn = lobe(X @ N, n, deriv=True)
    pred = kd[:, None] * d[None, :] + ks[:, None] * s[None, :]  # (C, K)
    if not jac:
        return pred, None
    K = L.shape[0]
    J = np.zeros((C, K, x.size))
    for j, e in enumerate(geo.directions()):
        dN = (np.array([e[0], e[1], 0.0]) - N * (N[0] * e[0] + N[1] * e[1])) * inv
        dd = np.where(c > 0, L @ dN, 0.0)
        J[:, :, j] = kd[:, None] * dd + ks[:, None] * (ds_dh * (X @ dN))
    J[:, :, m] = ks[:, None] * ds_dlogn[None, :]
    for ch in range(C):
        J[ch, :, m + 1 + ch] = d
        J[ch, :, m + 1 + C + ch] = s
    return pred, J


def fit_pixel(y, sat, keep, L, X, geo: Geometry, n_min=1.0, n_max=500.0, starts=None):
    """Best censored least-squares fit of one pixel over several starts.

    Parameters
    ----------
    y, sat : (K, C) observed values and saturation flags; keep : (K,) bool (not shadowed).
    L, X : (K, 3) light and lobe vectors for this pixel.

    Returns
    -------
    x : the best parameter vector ``(slopes..., log n, kd (C), ks (C))``; cost : float
    (sum of squared censored residuals, the kernel's cost).
    """
    K, C = y.shape
    m = geo.m
    yt, st = y.T.astype(np.float64), sat.T
    w = keep[None, :].astype(np.float64)

    def resid(x):
        pred, _ = _predict(x, L, X, geo, C, False)
        r = pred - yt
        r = np.where(st & (r >= 0), 0.0, r) * w
        return r.ravel()

    def jac(x):
        pred, J = _predict(x, L, X, geo, C, True)
        r = pred - yt
        on = ~(st & (r >= 0)) & (w > 0)
        return (J * on[:, :, None]).reshape(C * K, x.size)

    ms = geo.max_slope
    lo = np.r_[np.full(m, -ms), np.log(n_min), np.zeros(2 * C)]
    hi = np.r_[np.full(m, ms), np.log(n_max), np.full(2 * C, np.inf)]
    if starts is None:
        starts = default_starts(y, geo)
    best, best_cost = None, np.inf
    for x0 in starts:
        x0 = np.clip(np.asarray(x0, np.float64), lo + 1e-9, np.where(np.isfinite(hi), hi - 1e-9, 1e9))
        res = least_squares(
            resid,
            x0,
            jac=jac,
            bounds=(lo, hi),
            method="trf",
            xtol=1e-10,
            ftol=1e-10,
            gtol=1e-10,
            max_nfev=200,
        )
        cost = float(np.sum(res.fun**2))
        if cost < best_cost:
            best, best_cost = res.x, cost
    return best, best_cost


def default_starts(y, geo: Geometry, slopes=(-0.35, 0.0, 0.35), shininess=(4.0, 30.0, 200.0)):
    """Start grid: orientations x shininess, colours from the mean intensity."""
    K, C = y.shape
    mean = np.maximum(y.mean(axis=0), 1e-3)
    out = []
    geo_pts = [(t,) for t in slopes] if geo.m == 1 else [(a, b) for a in slopes for b in slopes]
    for g in geo_pts:
        for n in shininess:
            out.append(np.r_[g, np.log(n), mean, 0.5 * mean])
    return out
