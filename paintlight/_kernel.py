"""The vectorised fitting kernel of the paper's model (private; use ``paintlight.models``).

Model, per pixel and channel c, at light k (paper eq. 2, generalised to a two-angle normal):

.. math:: I_{kc} = C_{d,c} \\max(N \\cdot L_k, 0) + C_{s,c} \\max(N \\cdot X_k, 0)^n

with ``X_k = H_k = normalize(L_k + V)`` (half-vector lobe, ``lobe="half"``) or ``X_k = L_k`` (the
paper's simplified lobe ``(N.L)^n``, ``lobe="nl"``). The normal is parametrised by its slopes,
``N = (a, b, 1) / sqrt(1 + a^2 + b^2)``; on an arc rig the normal stays in the arc plane
(``(a, b) = t (u_x, u_y)``, ``t = tan(xi)``, the paper's one angle ``xi``). The nonlinear
parameters are ``theta = (slopes, log n)``; for fixed ``theta`` the colours are a per-channel
non-negative least-squares problem in two unknowns, solved in closed form (variable projection).

Fitting, all vectorised over pixels (no Python loop over pixels):

1. **Initial normal** by robust photometric stereo on the grey intensity: unclamped Lambert
   ``g_k ~ b . L_k`` by least squares on the middle-ranked, unsaturated samples (the brightest,
   possibly specular, and the darkest, possibly shadowed, are left out); ``N0 = b / |b|``.
2. **Shadows**: a sample is a cast shadow when its grey value is below ``shadow_fraction`` of the
   diffuse prediction of step 1 (and darker than it by more than ``shadow_floor``), and it is not
   saturated. Shadowed samples get weight 0 in every later stage and are counted in
   ``n_shadowed``; if more than half the lights of a pixel would be flagged the flags are dropped
   (the pixel is simply dark, not shadowed).
3. **Stage 1 (naive, as the paper)**: saturated samples are treated as ordinary data. A coarse
   search over candidate normals (points on the segment from ``N0`` to the normal that puts the
   lobe's peak on the brightest sample: broad lobes pull photometric stereo past the true normal,
   and the brightest sample sits short of the peak) times a grid of ``n`` (doubling chains, so
   that ``s(2n) = s(n)^2`` costs no exp), with closed-form colours at each node; then vectorised
   Levenberg-Marquardt on ``theta``. How hard is the :class:`Search`: the default ``"fast"`` one
   takes 3 candidates x 9 nodes (1.5 to 384) and LM to 1e-3; ``"thorough"`` takes 5 x 13 (an
   interleaved chain 2.25 to 18 where broad lobes and the diffuse term trade off), LM to 1e-4
   and a second start: the best node of the other shininess region (``n <= 9`` versus
   ``n > 9``), where its cost is within 2x of the first result (a broad lobe traded against the
   diffuse term is a separate basin that a local method does not leave). The second start is a
   race: one LM step, then on to convergence only where it is already below the first result
   (``SECOND_TRIAL``); that step is not even tried where the Gauss-Newton model of it predicts
   a cost at or above the first result.
4. **Stage 2 (censored)**: where a sample is saturated the residual is ``max(0, I - pred)``: a
   prediction at or above the recorded clip value costs nothing. The pixels with saturated
   samples re-scan the ``n`` grid under this loss, then LM continues, and the better of the naive
   and the censored answers (under the censored loss) is kept. The colour solve under censoring
   is an active-set iteration (drop saturated samples whose prediction exceeds the clip, re-solve;
   three passes), exact for this piecewise-quadratic convex problem once the set is stable.

Guards: ``Cs <= KS_MAX`` (16 x the clip level; an unconstrained lobe whose peak no light reaches
would otherwise grow without bound), non-finite steps are dropped, every division is guarded.
``converged`` means the last accepted LM step changed the cost by less than the search's
``lm_tol`` relative (or the step vanished, or the damping saturated at a minimum) within the
iteration budget.

The LM step is the Gauss-Newton step of the joint problem with the colours eliminated by a Schur
complement (per channel 2x2 blocks), i.e. Kaufman's variable-projection step; colours at a bound
are held there. Steps are projected onto the bounds ``|slope| <= tan(max_tilt)`` and
``n in [n_min, n_max]``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from paintlight._kernel_params import (
    KS_MAX,
    MAX_LOGN_STEP,
    MAX_SLOPE_STEP,
    N_SPLIT,
    PRED_TOL,
    SECOND_TRIAL,
)
from paintlight.errors import InputError
from paintlight.select import keep_threshold

TINY = np.float32(1e-30)


def _numba_engine():
    """``paintlight._kernel_numba`` where numba is installed and ``PAINTLIGHT_NUMBA`` is not 0."""
    if os.environ.get("PAINTLIGHT_NUMBA", "1") == "0":
        return None
    try:
        from paintlight import _kernel_numba
    except ImportError:  # numba is the optional extra "fast"
        return None
    return _kernel_numba


#: the numba engine (module) or None; the one place that imports it
NUMBA = _numba_engine()


#: shininess nodes as doubling chains so that s(2n) = s(n)^2 (the numba grid needs no exp or log:
#: its chain starts are products of square roots, h^1.5 = h sqrt(h), h^2.25 = h^2 sqrt(sqrt(h)))
DOUBLING_GRID = tuple(1.5 * 2.0**i for i in range(9))  # 1.5 ... 384
#: the interleaved chain 2.25 ... 18 where broad lobes and the diffuse term trade off
INTERLEAVED_GRID = tuple(2.25 * 2.0**i for i in range(4))


@dataclass(frozen=True)
class Search:
    """How hard the paper fit searches each pixel before and during LM (both engines).

    Attributes
    ----------
    name : str
    segment : tuple of float
        Candidate normals of the coarse search: fractions of the way from the photometric-stereo
        normal ``N0`` (0) to the lobe-peak normal (1).
    n_grid : tuple of float
        Shininess nodes of the coarse search (doubling chains, see :data:`DOUBLING_GRID`).
    lm_tol : float
        LM stops when an accepted step changes the cost by less than this fraction (or, naive
        stage, before trying a step whose predicted change is below ``PRED_TOL`` x it).
    second_start : float
        The best node of the other shininess region is a second LM start where its cost is
        below this multiple of the first result (0: no second start).
    lobe_goal : bool
        Where the fit chooses per pixel (``auto``: both fits, the diffuse one first) and the
        naive stage is final (no censored stage), the lobe's LM stops, not converged, before a
        step whose Gauss-Newton predicted cost is not below the BIC's keep threshold
        (:func:`paintlight.select.keep_threshold` of the diffuse cost): the lobe would be
        dropped anyway, and LM's further steps only refine it.
    """

    name: str
    segment: tuple
    n_grid: tuple
    lm_tol: float
    second_start: float
    lobe_goal: bool = False


#: ``"fast"`` is the default. ``"thorough"`` is the search before it: 5 x 13 coarse nodes instead
#: of 3 x 9, a 10x tighter LM tolerance, a second start and no lobe goal. On the held-out lights
#: of ``bench.search`` (the real captures, synthetic ones no paintlight model renders) the fast
#: search scored 0.00-0.04 dB below it, at 1.2-2.8x its single-thread rate (the most on a matte
#: scene, from the lobe goal: ``docs/benchmarks/search.json``); on the small model-rendered dome
#: captures of ``make evaluate``'s stress sweeps it lost up to 0.21 dB (a looser LM tolerance on
#: noiseless data)
SEARCHES = {
    "fast": Search("fast", (0.0, 0.5, 1.0), DOUBLING_GRID, 1e-3, 0.0, lobe_goal=True),
    "thorough": Search("thorough", (0.0, 0.25, 0.5, 0.75, 1.0), DOUBLING_GRID + INTERLEAVED_GRID, 1e-4, 2.0),
}
DEFAULT_SEARCH = "fast"


def search_preset(search) -> Search:
    """A :class:`Search`, or the one :data:`SEARCHES` names."""
    if isinstance(search, Search):
        return search
    if search not in SEARCHES:
        raise InputError(f"unknown search {search!r}; choose one of {', '.join(SEARCHES)}")
    return SEARCHES[search]


@dataclass(frozen=True)
class FitOptions:
    """Settings of one paper-family fit (both engines); see ``models.paper.PaperModel``."""

    lobe: str
    censor: bool
    n_min: float
    n_max: float
    shadow_fraction: float
    shadow_floor: float
    iters_naive: int
    iters_censored: int
    search: Search = SEARCHES[DEFAULT_SEARCH]

    def n_grid(self):
        """The search's nodes within ``[n_min, n_max]`` (or one clipped node)."""
        g = tuple(n for n in self.search.n_grid if self.n_min <= n <= self.n_max)
        return g or (float(np.clip(6.0, self.n_min, self.n_max)),)


def lobe(h, n, deriv: bool = False):
    """The lobe ``s = max(h, 0)^n`` of ``h = N.X`` (any float dtype, broadcasting).

    With ``deriv``, also its derivatives ``ds/dh = n s / h`` and ``ds/dlog n = n log(h) s``
    (0 where ``h <= 0``): returns ``(s, ds_dh, ds_dlogn)``, else ``s``.
    """
    pos = h > 0
    lh = np.log(np.maximum(h, TINY))
    s = np.where(pos, np.exp(n * lh), np.zeros((), h.dtype))
    if not deriv:
        return s
    zero = np.zeros((), s.dtype)
    return s, np.where(pos, n * s / np.maximum(h, TINY), zero), np.where(pos, n * lh * s, zero)


# --------------------------------------------------------------------------------------------
# data container: one block of pixels, lights along the last axis (K contiguous)
# --------------------------------------------------------------------------------------------


class Block:
    """Pixels of one block in the kernel's layout.

    Attributes
    ----------
    Y : (P, C, K) float32 observed.  SAT : (P, C, K) bool or None.  WSH : (P, 1, K) float32 (0 on
    shadowed samples).  Lc, Xc : tuples of 3 arrays (P or 1, K) float32: light and lobe vectors.
    """

    def __init__(self, Y, SAT, WSH, Lc, Xc):
        self.Y, self.SAT, self.WSH, self.Lc, self.Xc = Y, SAT, WSH, Lc, Xc

    def take(self, idx):
        def t(a):
            return a if a.shape[0] == 1 else a[idx]

        return Block(
            self.Y[idx],
            None if self.SAT is None else self.SAT[idx],
            self.WSH[idx],
            tuple(t(a) for a in self.Lc),
            tuple(t(a) for a in self.Xc),
        )


def normals_from_slopes(a, b):
    """Unit normals ``(a, b, 1) / sqrt(1 + a^2 + b^2)`` as (P, 3) and ``1 / |m|`` (P,)."""
    inv = 1.0 / np.sqrt(1.0 + a * a + b * b)
    return np.stack([a * inv, b * inv, inv], axis=-1), inv


def slopes_from_normals(N, max_slope):
    """Slopes ``(a, b) = (Nx / Nz, Ny / Nz)`` clipped to ``max_slope`` (Nz <= 0 -> facing camera)."""
    nz = N[..., 2]
    ok = nz > 1e-6
    a = np.where(ok, N[..., 0] / np.where(ok, nz, 1.0), 0.0)
    b = np.where(ok, N[..., 1] / np.where(ok, nz, 1.0), 0.0)
    return np.clip(a, -max_slope, max_slope), np.clip(b, -max_slope, max_slope)


class Geometry:
    """How ``theta`` maps to a normal: ``arc`` (one slope along ``axis``) or ``dome`` (two)."""

    def __init__(self, rig: str, axis, max_tilt_deg: float):
        self.rig = rig
        self.axis = np.asarray(axis, dtype=np.float64)
        self.m = 1 if rig == "arc" else 2
        self.max_slope = float(np.tan(np.radians(max_tilt_deg)))

    def slopes(self, theta):
        if self.m == 1:
            return theta[:, 0] * self.axis[0], theta[:, 0] * self.axis[1]
        return theta[:, 0], theta[:, 1]

    def theta_geo_from_normals(self, N):
        a, b = slopes_from_normals(N, self.max_slope)
        if self.m == 1:
            t = a * self.axis[0] + b * self.axis[1]
            return np.clip(t, -self.max_slope, self.max_slope)[:, None]
        return np.stack([a, b], axis=-1)

    def directions(self):
        """In-plane unit vectors e_j along which each slope moves the normal."""
        if self.m == 1:
            return [self.axis]
        return [np.array([1.0, 0.0]), np.array([0.0, 1.0])]


# --------------------------------------------------------------------------------------------
# features: the two basis curves and their derivatives in theta
# --------------------------------------------------------------------------------------------


def features(theta, geo: Geometry, blk: Block, use_lobe: bool, deriv: bool):
    """Basis curves and (optionally) their derivatives, stacked as (P, F, K) float32.

    Rows: 0 ``d = max(N.L, 0)``; then (lobe) 1 ``s = max(N.X, 0)^n``; then (deriv) ``dd_j``
    (m rows), and with the lobe ``ds_j`` (m rows) and ``ds/dlog n``. With ``N = m / |m|``,
    ``m = (a, b, 1)``: ``dN/da = (e_x - N N_x) / |m|``, so ``d(N.L)/da = (L_x - (N.L) N_x) / |m|``,
    ``ds/da = n s / h * d(N.X)/da`` and ``ds/dlog n = n log(h) s``.
    """
    a, b = geo.slopes(theta)
    N, inv = normals_from_slopes(a, b)
    N = N.astype(np.float32)
    inv = inv.astype(np.float32)[:, None]
    Lx, Ly, Lz = blk.Lc
    c = N[:, 0:1] * Lx + N[:, 1:2] * Ly + N[:, 2:3] * Lz
    rows = [np.maximum(c, 0.0)]
    if use_lobe:
        Xx, Xy, Xz = blk.Xc
        n = np.exp(theta[:, -1]).astype(np.float32)[:, None]
        h = N[:, 0:1] * Xx + N[:, 1:2] * Xy + N[:, 2:3] * Xz
        s, ds_dh, ds_dlogn = lobe(h, n, deriv=True)
        rows.append(s)
    if deriv:
        lit = c > 0
        dirs = geo.directions()
        for e in dirs:
            Le = Lx * np.float32(e[0]) + Ly * np.float32(e[1])
            Ne = N[:, 0:1] * np.float32(e[0]) + N[:, 1:2] * np.float32(e[1])
            rows.append(np.where(lit, (Le - c * Ne) * inv, np.float32(0.0)))
        if use_lobe:
            for e in dirs:
                Xe = Xx * np.float32(e[0]) + Xy * np.float32(e[1])
                Ne = N[:, 0:1] * np.float32(e[0]) + N[:, 1:2] * np.float32(e[1])
                rows.append(ds_dh * (Xe - h * Ne) * inv)
            rows.append(ds_dlogn)
    P = theta.shape[0]
    K = blk.Y.shape[2]
    return np.stack([np.broadcast_to(r, (P, K)) for r in rows], axis=1)


# --------------------------------------------------------------------------------------------
# closed-form colours
# --------------------------------------------------------------------------------------------


def nnls2(Sdd, Sds, Sss, Rd, Rs):
    """Minimise ``q = a^2 Sdd + 2ab Sds + b^2 Sss - 2(a Rd + b Rs)`` over ``a, b >= 0``.

    Enumerates the active sets of the 2-variable NNLS: both free (if the unconstrained minimiser is
    feasible it is the answer, q being convex), else the better of ``b = 0`` and ``a = 0``.
    All inputs broadcast; float64 out.
    """
    det = Sdd * Sss - Sds * Sds
    okdet = det > 1e-9 * np.maximum(Sdd * Sss, 1e-300)
    sdet = np.where(okdet, det, 1.0)
    a2 = (Sss * Rd - Sds * Rs) / sdet
    b2 = (Sdd * Rs - Sds * Rd) / sdet
    both = okdet & (a2 >= 0) & (b2 >= 0)
    ad = np.where(Sdd > 0, np.maximum(Rd, 0) / np.where(Sdd > 0, Sdd, 1.0), 0.0)
    bs = np.where(Sss > 0, np.maximum(Rs, 0) / np.where(Sss > 0, Sss, 1.0), 0.0)
    qd = -ad * np.maximum(Rd, 0)
    qs = -bs * np.maximum(Rs, 0)
    use_d = qd <= qs
    a = np.where(both, a2, np.where(use_d, ad, 0.0))
    b = np.where(both, b2, np.where(use_d, 0.0, bs))
    # guard: a lobe whose peak no light reaches can grow without bound; hold Cs at KS_MAX and
    # re-solve Cd on that face (the exact optimum on the face b = KS_MAX)
    over = b > KS_MAX
    if np.any(over):
        b = np.where(over, KS_MAX, b)
        a_f = np.where(Sdd > 0, np.maximum(Rd - KS_MAX * Sds, 0) / np.where(Sdd > 0, Sdd, 1.0), 0.0)
        a = np.where(over, a_f, a)
    return a, b


def nnls1(Sdd, Rd):
    """``a = max(Rd, 0) / Sdd`` (0 where Sdd = 0)."""
    return np.where(Sdd > 0, np.maximum(Rd, 0) / np.where(Sdd > 0, Sdd, 1.0), 0.0)


class Eval:
    """One evaluation at ``theta``: features, colours, active weights and the censored cost."""

    __slots__ = ("F", "alpha", "beta", "W", "cost", "r")


def evaluate_theta(theta, geo, blk: Block, use_lobe, censor, W0=None, deriv=True, inner=3):
    """Features, optimal non-negative colours and the (censored) cost at ``theta``.

    ``W0``: starting active weights (P, Cw, K); default the shadow mask. Under censoring, pixels
    with saturated samples run ``inner`` active-set passes.
    """
    F = features(theta, geo, blk, use_lobe, deriv)
    d = F[:, 0, :]
    s = F[:, 1, :] if use_lobe else None
    Y = blk.Y
    W = blk.WSH if W0 is None else W0
    has_sat = censor and blk.SAT is not None
    n_pass = inner if has_sat else 1
    for it in range(n_pass):
        WY = W * Y
        Wd = W * d[:, None, :]
        Sdd = np.einsum("pwk,pk->pw", Wd, d).astype(np.float64)
        Rd = np.einsum("pck,pk->pc", WY, d).astype(np.float64)
        if use_lobe:
            Ws = W * s[:, None, :]
            Sds = np.einsum("pwk,pk->pw", Ws, d).astype(np.float64)
            Sss = np.einsum("pwk,pk->pw", Ws, s).astype(np.float64)
            Rs = np.einsum("pck,pk->pc", WY, s).astype(np.float64)
            alpha, beta = nnls2(Sdd, Sds, Sss, Rd, Rs)
        else:
            alpha = nnls1(Sdd, Rd)
            beta = np.zeros_like(alpha)
        pred = alpha.astype(np.float32)[:, :, None] * d[:, None, :]
        if use_lobe:
            pred = pred + beta.astype(np.float32)[:, :, None] * s[:, None, :]
        r = Y - pred
        if has_sat:
            # censored: a saturated sample predicted at or above its recorded value costs nothing
            Wn = blk.WSH * ~(blk.SAT & (r <= 0))
            if it + 1 < n_pass:
                W = Wn
                continue
            W = Wn
    e = Eval()
    e.F, e.alpha, e.beta, e.W, e.r = F, alpha, beta, W, r
    rw = r * W
    e.cost = np.einsum("pck,pck->p", rw, rw).astype(np.float64)
    return e


def lm_step(ev: Eval, lam, M: int, m: int, use_lobe: bool):
    """Damped Gauss-Newton step in theta with the colours eliminated (Schur complement).

    Joint normal equations per pixel: ``[[A_c, B_c], [B_c^T, D]] [dcol_c; dtheta] = [e_c; f]``
    with ``A_c = sum_k w [d s]^T [d s]``, ``g_cj = alpha_c dd_j + beta_c ds_j``,
    ``B_c = sum_k w [d s]^T g_c``, ``D = sum_c sum_k w g_c^T g_c``, ``e_c = sum_k w r [d s]``,
    ``f = sum_c sum_k w r g_c``. Eliminating the colours:
    ``(D - sum_c B_c^T A_c^-1 B_c + lam diag) dtheta = f - sum_c B_c^T A_c^-1 e_c``.
    Colours at a bound (0) are held there (their rows are dropped from ``A_c``).
    """
    F, W, r = ev.F, ev.W, ev.r
    P, Fn, K = F.shape
    C = r.shape[1]
    Cw = W.shape[1]
    FT = F.transpose(0, 2, 1)
    if Cw == 1:
        G = np.matmul(F * W, FT)[:, None].astype(np.float64)  # (P, 1, F, F)
    else:
        G = np.stack([np.matmul(F * W[:, c : c + 1], FT) for c in range(Cw)], axis=1).astype(np.float64)
    Rr = np.matmul(r * W, FT).astype(np.float64)  # (P, C, F)
    nb = 2 if use_lobe else 1
    # T maps F rows to the M columns g_j = alpha dd_j + beta ds_j
    T = np.zeros((P, C, Fn, M))
    for j in range(m):
        T[:, :, nb + j, j] = ev.alpha
        if use_lobe:
            T[:, :, nb + m + j, j] = ev.beta
    if use_lobe:
        T[:, :, nb + 2 * m, m] = ev.beta
    Gc = np.broadcast_to(G, (P, C, Fn, Fn))
    GT = np.matmul(Gc, T)  # (P, C, F, M)
    B = GT[:, :, :nb, :]  # (P, C, nb, M)
    D = np.einsum("pcfj,pcfl->pjl", T, GT)
    e = Rr[:, :, :nb]
    f = np.einsum("pcfj,pcf->pj", T, Rr)
    A = Gc[:, :, :nb, :nb]
    if use_lobe:
        free = np.stack([ev.alpha > 0, ev.beta > 0], axis=-1).astype(np.float64)  # (P, C, 2)
        A = A * free[..., :, None] * free[..., None, :] + np.eye(2) * (1.0 - free[..., :, None])
        A = A + np.eye(2) * (1e-9 * (A[..., 0, 0] + A[..., 1, 1]))[..., None, None]
        B = B * free[..., :, None]
        e = e * free
        det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
        det = np.where(np.abs(det) > 1e-300, det, 1e-300)
        Ainv = np.empty_like(A)
        Ainv[..., 0, 0] = A[..., 1, 1] / det
        Ainv[..., 1, 1] = A[..., 0, 0] / det
        Ainv[..., 0, 1] = -A[..., 0, 1] / det
        Ainv[..., 1, 0] = -A[..., 1, 0] / det
    else:
        free = (ev.alpha > 0).astype(np.float64)[..., None]
        a00 = A[..., 0, 0] * free[..., 0] + (1.0 - free[..., 0])
        Ainv = (1.0 / np.maximum(a00, 1e-300))[..., None, None]
        B = B * free[..., :, None]
        e = e * free
    AiB = np.matmul(Ainv, B)  # (P, C, nb, M)
    S = D - np.einsum("pcij,pcil->pjl", B, AiB)
    rhs = f - np.einsum("pcij,pci->pj", AiB, e)
    diag = np.einsum("pjj->pj", S).copy()
    floor = 1e-6 * np.max(np.abs(diag), axis=1, keepdims=True) + 1e-12
    damp = lam[:, None] * (np.maximum(diag, 0) + floor)
    S0 = S
    S = S + damp[:, :, None] * np.eye(M)
    try:
        step = np.linalg.solve(S, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:
        step = np.matmul(np.linalg.pinv(S), rhs[..., None])[..., 0]
    step = np.where(np.isfinite(step), step, 0.0)
    # trust region: at most MAX_SLOPE_STEP in a slope and MAX_LOGN_STEP in log n per iteration,
    # the whole step scaled together (GN steps from a coarse grid node can overshoot wildly)
    lim = np.full(M, MAX_SLOPE_STEP)
    if use_lobe:
        lim[m] = MAX_LOGN_STEP
    scale = np.max(np.abs(step) / lim, axis=1, keepdims=True)
    step = step / np.maximum(scale, 1.0)
    # the Gauss-Newton model's cost reduction for this step: 2 step.rhs - step^T S step
    pred = 2.0 * np.einsum("pj,pj->p", step, rhs) - np.einsum("pj,pjl,pl->p", step, S0, step)
    return step, pred



# --------------------------------------------------------------------------------------------
# the fit of one block
# --------------------------------------------------------------------------------------------



def _solve_small(Mx, b):
    """Solve the batch of small SPD systems ``Mx x = b`` (regularised; never raises)."""
    k = Mx.shape[-1]
    tr = np.einsum("pjj->p", Mx)
    Mx = Mx + np.eye(k) * (1e-9 * tr + 1e-30)[:, None, None]
    try:
        x = np.linalg.solve(Mx, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        x = np.matmul(np.linalg.pinv(Mx), b[..., None])[..., 0]
    return np.where(np.isfinite(x), x, 0.0)


def initial_normals(blk: Block, geo: Geometry, sat_any):
    """Robust photometric stereo on grey values (middle ranks, unsaturated) -> N0 (P, 3)."""
    g = blk.Y.mean(axis=1)  # (P, K)
    P, K = g.shape
    # middle ranks without a full sort: the 15% and 80% order statistics by partition
    lo, hi = middle_ranks(K)
    part = np.partition(g, (lo, hi), axis=1)
    use = (g >= part[:, lo : lo + 1]) & (g <= part[:, hi : hi + 1])
    if sat_any is not None:
        use &= ~sat_any
    w = use.astype(np.float64)
    Lx, Ly, Lz = (a.astype(np.float64) for a in blk.Lc)
    if geo.m == 1:
        comps = [Lx * geo.axis[0] + Ly * geo.axis[1], Lz]
    else:
        comps = [Lx, Ly, Lz]
    k = len(comps)
    Mx = np.empty((P, k, k))
    rhs = np.empty((P, k))
    shared = comps[0].shape[0] == 1
    wg = w * g
    for i in range(k):
        rhs[:, i] = wg @ comps[i][0] if shared else np.einsum("pk,pk->p", wg, comps[i])
        for j in range(i, k):
            cij = comps[i] * comps[j]
            Mx[:, i, j] = Mx[:, j, i] = w @ cij[0] if shared else np.einsum("pk,pk->p", w, cij)
    bvec = _solve_small(Mx, rhs)
    if geo.m == 1:
        N = np.stack([bvec[:, 0] * geo.axis[0], bvec[:, 0] * geo.axis[1], bvec[:, 1]], axis=-1)
    else:
        N = bvec
    bad = ~(N[:, 2] > 1e-9)
    N[bad] = (0.0, 0.0, 1.0)
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    return N, use


def peak_normals(blk: Block, geo: Geometry, lobe: str):
    """Normal putting the lobe's peak at the brightest sample: ``normalize(L + V)`` or ``L``."""
    g = (blk.Y * blk.WSH).mean(axis=1)
    kmax = np.argmax(g, axis=1)
    P = g.shape[0]
    src = blk.Xc if lobe == "half" else blk.Lc
    comps = [np.broadcast_to(a, (P, a.shape[1]))[np.arange(P), kmax] for a in src]
    N = np.stack(comps, axis=-1).astype(np.float64)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    return N


def detect_shadows(blk: Block, N0, use, sat_any, fraction, floor, max_flag):
    """Cast-shadow flags (P, K): much darker than the diffuse prediction from ``N0``."""
    Lx, Ly, Lz = blk.Lc
    d0 = np.maximum(N0[:, 0:1] * Lx + N0[:, 1:2] * Ly + N0[:, 2:3] * Lz, 0.0)  # (P, K)
    w = use.astype(np.float64)
    Sdd = np.einsum("pk,pk->p", w * d0, d0)
    g = blk.Y.mean(axis=1).astype(np.float64)
    alb = np.where(Sdd > 0, np.einsum("pk,pk->p", w * d0, g) / np.where(Sdd > 0, Sdd, 1.0), 0.0)
    pred = alb[:, None] * d0
    sh = (g < fraction * pred) & (pred - g > floor)
    if sat_any is not None:
        sh &= ~sat_any
    too_many = sh.sum(axis=1) > max_flag
    sh[too_many] = False
    return sh


def _clip_theta(theta, geo: Geometry, use_lobe, logn_lo, logn_hi):
    m = geo.m
    theta[:, :m] = np.clip(theta[:, :m], -geo.max_slope, geo.max_slope)
    if use_lobe:
        theta[:, m] = np.clip(theta[:, m], logn_lo, logn_hi)
    return theta


def _select(mask, new, old):
    """Per-pixel choice between two arrays with leading axis P."""
    return np.where(mask.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)


def grid_search(blk, geo, cand_normals, use_lobe, n_grid):
    """Coarse search over candidate normals x n grid, naive loss, closed-form colours.

    Returns ``(theta, cost)`` of the best node and of the best node in the other shininess
    region (``n <= N_SPLIT`` versus ``n > N_SPLIT``): broad lobes trade off against the diffuse
    term, so the second basin is a second start for LM.
    """
    P = blk.Y.shape[0]
    m = geo.m
    M = m + (1 if use_lobe else 0)
    best = [np.zeros((P, M)), np.zeros((P, M))]
    best_cost = [np.full(P, np.inf), np.full(P, np.inf)]
    W = blk.WSH
    WY = W * blk.Y
    Syy = np.einsum("pck,pck->p", WY, blk.Y).astype(np.float64)
    for N in cand_normals:
        tg = geo.theta_geo_from_normals(N)
        grid = n_grid if use_lobe else (None,)
        prev, d, s = None, None, None
        for n in grid:
            if use_lobe:
                theta = np.concatenate([tg, np.full((P, 1), np.log(n))], axis=1)
            else:
                theta = tg
            if n is not None and prev is not None and abs(n - 2.0 * prev) < 1e-9 * n:
                s = s * s  # the chain doubles n: s(2n) = s(n)^2
            else:
                F = features(theta, geo, blk, use_lobe, deriv=False)
                d = F[:, 0, :]
                s = F[:, 1, :] if use_lobe else None
            prev = n
            Wd = W[:, 0, :] * d
            Sdd = np.einsum("pk,pk->p", Wd, d).astype(np.float64)[:, None]
            Rd = np.einsum("pck,pk->pc", WY, d).astype(np.float64)
            if use_lobe:
                Ws = W[:, 0, :] * s
                Sds = np.einsum("pk,pk->p", Ws, d).astype(np.float64)[:, None]
                Sss = np.einsum("pk,pk->p", Ws, s).astype(np.float64)[:, None]
                Rs = np.einsum("pck,pk->pc", WY, s).astype(np.float64)
                a, b = nnls2(Sdd, Sds, Sss, Rd, Rs)
                q = a * a * Sdd + 2 * a * b * Sds + b * b * Sss - 2 * (a * Rd + b * Rs)
            else:
                a = nnls1(Sdd, Rd)
                q = a * a * Sdd - 2 * a * Rd
            cost = Syy + q.sum(axis=1)
            r = 1 if (n is not None and n > N_SPLIT) else 0
            better = cost < best_cost[r]
            best[r] = _select(better, theta, best[r])
            best_cost[r] = np.where(better, cost, best_cost[r])
    first = best_cost[1] < best_cost[0]
    th1 = _select(first, best[1], best[0])
    c1 = np.where(first, best_cost[1], best_cost[0])
    th2 = _select(first, best[0], best[1])
    c2 = np.where(first, best_cost[0], best_cost[1])
    return th1, c1, th2, c2


def rescan_n(theta, blk, geo, censor, n_grid):
    """Re-scan the n grid at fixed normal under the censored loss (pixels with saturation)."""
    ev_best = None
    for n in n_grid:
        th = theta.copy()
        th[:, -1] = np.log(n)
        ev = evaluate_theta(th, geo, blk, True, censor, deriv=False)
        if ev_best is None:
            best, ev_best = th, ev.cost
        else:
            better = ev.cost < ev_best
            best = _select(better, th, best)
            ev_best = np.where(better, ev.cost, ev_best)
    return best


def _eval_rows(ev, rows, alpha, beta):
    """The rows ``rows`` of an evaluation (features, weights, residuals) with those colours."""
    out = Eval()
    out.F, out.W, out.r = ev.F[rows], ev.W[rows], ev.r[rows]
    out.alpha, out.beta = alpha[rows], beta[rows]
    return out


def levenberg_marquardt(theta, blk, geo, use_lobe, censor, iters, logn_lo, logn_hi, tol, goal=None):
    """Vectorised LM on theta with variable projection. Returns (theta, Eval, converged).

    ``goal`` (P,), optional: a pixel stops, not converged, before trying a step whose
    predicted cost ``cost - pred`` is not below its goal (the second start's race).
    """
    P = theta.shape[0]
    m = geo.m
    M = theta.shape[1]
    ev = evaluate_theta(theta, geo, blk, use_lobe, censor, deriv=True)
    lam = np.full(P, 1e-3)
    conv = np.zeros(P, dtype=bool)
    halted = np.zeros(P, dtype=bool)
    alpha, beta, cost = ev.alpha, ev.beta, ev.cost
    for _ in range(iters):
        act = np.flatnonzero(~conv & ~halted)
        if act.size == 0:
            break
        sub, evs = blk.take(act), _eval_rows(ev, act, alpha, beta)
        step, pred = lm_step(evs, lam[act], M, m, use_lobe)
        if goal is not None:
            # after the convergence test (a pixel it stops is converged, not halted)
            untested = ~((pred <= PRED_TOL * tol * cost[act] + 1e-14) & (not censor))
            stop = untested & (cost[act] - pred >= goal[act])
            if stop.any():
                halted[act[stop]] = True
                keep = ~stop
                act, step, pred = act[keep], step[keep], pred[keep]
                if act.size == 0:
                    break
                sub, evs = blk.take(act), _eval_rows(ev, act, alpha, beta)
        th_old = theta[act]
        th_new = _clip_theta(th_old + step, geo, use_lobe, logn_lo, logn_hi)
        ev_new = evaluate_theta(th_new, geo, sub, use_lobe, censor, W0=evs.W, deriv=True)
        old = cost[act]
        # converged without trying the step when the model predicts a change below the
        # tolerance (the trial would only confirm it: one evaluation saved per start)
        # (naive stage only: under censoring the active set can change, the model cannot see it)
        done = (pred <= PRED_TOL * tol * old + 1e-14) & (not censor)
        acc = (ev_new.cost < old) & ~done
        moved = np.max(np.abs(th_new - th_old), axis=1)
        small = (np.abs(old - ev_new.cost) <= tol * old + 1e-14) | (moved < 1e-7) | done
        lam[act] = np.where(acc, np.maximum(lam[act] / 3.0, 1e-7), np.minimum(lam[act] * 8.0, 1e8))
        conv[act] = small | (lam[act] >= 1e8)
        # accept
        ia = act[acc]
        theta[ia] = th_new[acc]
        cost[ia] = ev_new.cost[acc]
        alpha[ia] = ev_new.alpha[acc]
        beta[ia] = ev_new.beta[acc]
        if ev.W.shape[1] == ev_new.W.shape[1]:
            ev.W[ia] = ev_new.W[acc]
        ev.F[ia] = ev_new.F[acc]
        ev.r[ia] = ev_new.r[acc]
    ev.alpha, ev.beta, ev.cost = alpha, beta, cost
    return theta, ev, conv


def fit_block(Y, SAT, Lc, Xc, geo: Geometry, opts: FitOptions, *, use_lobe: bool, n_params: int,
              keep=None):
    """Fit one block. Y (P, C, K) float32; SAT (P, C, K) bool or None; Lc/Xc 3-tuples (P|1, K).

    ``keep`` (lobe fit of ``auto``): ``(rss_diffuse (P,), k_diffuse, noise_floor)``, the block's
    diffuse fit and the BIC that chooses between them; with ``opts.search.lobe_goal`` the lobe's
    naive LM aims at :func:`paintlight.select.keep_threshold` where no censored stage follows.

    Returns a dict with ``theta`` (P, M) float64, ``alpha``, ``beta`` (P, C) float64, ``cost``,
    ``converged``, ``shadow`` (P, K) bool, ``active`` (P,) number of uncensored samples.
    """
    P, C, K = Y.shape
    sat_any = None if SAT is None else SAT.any(axis=1)
    if sat_any is not None and not sat_any.any():
        SAT, sat_any = None, None
    blk0 = Block(Y, SAT, np.ones((P, 1, K), np.float32), Lc, Xc)
    N0, use = initial_normals(blk0, geo, sat_any)
    max_flag = max_flags(K, n_params)
    sh = detect_shadows(blk0, N0, use, sat_any, opts.shadow_fraction, opts.shadow_floor, max_flag)
    WSH = (~sh).astype(np.float32)[:, None, :]
    blk = Block(Y, SAT, WSH, Lc, Xc)
    logn_lo, logn_hi = np.log(opts.n_min), np.log(opts.n_max)
    n_grid = opts.n_grid()
    search, tol = opts.search, opts.search.lm_tol
    iters_naive, iters_censored = opts.iters_naive, opts.iters_censored

    cands = [N0]
    if use_lobe:
        Np = peak_normals(blk, geo, opts.lobe)
        # the truth lies between: broad lobes pull photometric stereo past the normal, and the
        # brightest sample sits short of the lobe's peak because of the diffuse cosine
        cands = [(1.0 - f) * N0 + f * Np for f in search.segment]
        cands = [c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12) for c in cands]
    goal = None
    if use_lobe and keep is not None and search.lobe_goal:
        rss_diffuse, k_diffuse, noise_floor = keep
        goal = keep_threshold(rss_diffuse, C * (K - sh.sum(axis=1)), k_diffuse, n_params, noise_floor)
        if opts.censor and sat_any is not None:
            goal[sat_any.any(axis=1)] = np.inf  # the censored stage's cost decides there
    # stage 1: naive (saturated samples as data)
    theta, _, theta_alt, cost_alt = grid_search(blk, geo, cands, use_lobe, n_grid)
    theta = _clip_theta(theta, geo, use_lobe, logn_lo, logn_hi)
    theta, ev, conv = levenberg_marquardt(theta, blk, geo, use_lobe, False, iters_naive, logn_lo, logn_hi,
                                          tol, goal=goal)
    if use_lobe and search.second_start > 0:
        # second start: the best node of the other shininess region, where it is competitive
        idx = np.flatnonzero(cost_alt < search.second_start * ev.cost)
        if idx.size:
            sub = blk.take(idx)
            th2 = _clip_theta(theta_alt[idx], geo, use_lobe, logn_lo, logn_hi)
            # a race: SECOND_TRIAL steps, then to convergence only where it is already ahead; a
            # step the Gauss-Newton model does not expect to get ahead is not tried
            trial = min(SECOND_TRIAL, iters_naive)
            goal2 = None if goal is None else goal[idx]
            race = goal2
            if trial < iters_naive:
                race = ev.cost[idx] if goal2 is None else np.minimum(ev.cost[idx], goal2)
            th2, ev2, cv2 = levenberg_marquardt(th2, sub, geo, use_lobe, False, trial, logn_lo, logn_hi, tol,
                                                goal=race)
            go = np.flatnonzero((ev2.cost < ev.cost[idx]) & ~cv2) if trial < iters_naive else []
            if len(go):
                th3, ev3, cv3 = levenberg_marquardt(th2[go], sub.take(go), geo, use_lobe, False,
                                                    iters_naive - trial, logn_lo, logn_hi, tol,
                                                    goal=None if goal2 is None else goal2[go])
                th2[go], cv2[go] = th3, cv3
                ev2.alpha[go], ev2.beta[go], ev2.cost[go] = ev3.alpha, ev3.beta, ev3.cost
                ev2.W[go] = ev3.W
            ok = ev2.cost < ev.cost[idx]
            j = idx[ok]
            theta[j] = th2[ok]
            ev.alpha[j], ev.beta[j], ev.cost[j] = ev2.alpha[ok], ev2.beta[ok], ev2.cost[ok]
            ev.W[j] = ev2.W[ok]
            conv[j] = cv2[ok]
    # stage 2: censored, only where there is something to censor
    if opts.censor and SAT is not None:
        idx = np.flatnonzero(sat_any.any(axis=1))
        if idx.size:
            sub = blk.take(idx)
            th = theta[idx]
            if use_lobe:
                th = rescan_n(th, sub, geo, True, n_grid)
            th, evs, cs = levenberg_marquardt(th, sub, geo, use_lobe, True, iters_censored, logn_lo, logn_hi,
                                              tol)
            # keep whichever is better under the censored loss (the naive one may already be)
            naive_ev = evaluate_theta(theta[idx], geo, sub, use_lobe, True, deriv=False)
            better = evs.cost <= naive_ev.cost
            theta[idx] = _select(better, th, theta[idx])
            ev.alpha[idx] = _select(better, evs.alpha, naive_ev.alpha)
            ev.beta[idx] = _select(better, evs.beta, naive_ev.beta)
            ev.cost[idx] = np.where(better, evs.cost, naive_ev.cost)
            conv[idx] = np.where(better, cs, False)
            Wc = np.broadcast_to(ev.W, (P, C, K)).copy() if ev.W.shape[1] != C else ev.W
            Wc[idx] = _select(
                better,
                np.broadcast_to(evs.W, (idx.size, C, K)),
                np.broadcast_to(naive_ev.W, (idx.size, C, K)),
            )
            ev.W = Wc
    active = np.broadcast_to(ev.W, (P, C, K)).sum(axis=(1, 2))
    return {
        "theta": theta,
        "alpha": ev.alpha,
        "beta": ev.beta,
        "cost": ev.cost,
        "converged": conv,
        "shadow": sh,
        "n_shadow": sh.sum(axis=1),
        "active": active,
    }


def grid_chain(n_grid):
    """How the numba grid gets each node's lobe: 0 square the previous (the chain doubles n),
    1 ``h sqrt(h)`` (n = 1.5), 2 ``h^2 sqrt(sqrt(h))`` (n = 2.25), 3 ``exp(n log h)``."""
    out = []
    for i, n in enumerate(n_grid):
        if i > 0 and abs(n - 2.0 * n_grid[i - 1]) < 1e-9 * n:
            out.append(0)
        elif n == 1.5:
            out.append(1)
        elif n == 2.25:
            out.append(2)
        else:
            out.append(3)
    return np.asarray(out, np.int64)


def max_flags(K: int, n_params: int) -> int:
    """Most cast-shadow flags a pixel keeps: half its lights, and enough left to fit ``n_params``."""
    return min(K // 2, max(K - n_params, 0))


def middle_ranks(K: int) -> tuple[int, int]:
    """Ranks of the grey values photometric stereo uses: the 15% to the 80% order statistic."""
    return int(np.floor(0.15 * K)), max(int(np.ceil(0.8 * K)) - 1, 0)


def _numba_data(stack, sat, L, V):
    """The numba engine's ``Data`` record, in the model's layout (copies only to fix dtypes)."""
    return NUMBA.Data(
        np.ascontiguousarray(stack, dtype=np.float32),
        np.ascontiguousarray(sat, dtype=bool),
        np.ascontiguousarray(L if L.ndim == 3 else L[None], dtype=np.float32),
        np.ascontiguousarray(np.asarray(V, np.float64).reshape(-1, 3)),
    )


def fit_pixels_numba(stack, sat, L, V, geo: Geometry, opts: FitOptions, *, do_lobe, do_diffuse, n_params,
                     noise_floor=None):
    """``fit_block`` for every pixel at once with the fused numba kernel (the same algorithm).

    ``stack`` (P, K, C) float32, ``sat`` (P, K, C) bool, ``L`` (K, 3) or (P, K, 3), ``V`` (3,) or
    (P, 3), all in the model's layout: nothing is transposed or copied per block. ``n_params``
    is the (lobe, diffuse) parameter count. ``noise_floor``: that of the BIC which chooses
    between the two fits (``auto``; ``fit_block``'s ``keep``, for ``opts.search.lobe_goal``).
    Returns ``(lobe_result, diffuse_result, n_saturated, lm_iterations, peak)`` (``peak``:
    ``stack.max(axis=1)``); each result is a dict like ``fit_block``'s (``n_shadow`` counts
    instead of the per-sample ``shadow`` flags), or None.
    """
    nb = NUMBA
    P, K, C = stack.shape
    n_grid = opts.n_grid()
    rank_lo, rank_hi = middle_ranks(K)
    data = _numba_data(stack, sat, L, V)
    # the kernel's configuration record: a tuple in the field order ``CONFIG_FIELDS`` names
    settings = dict(
        half=opts.lobe == "half",
        m=geo.m,
        ux=float(geo.axis[0]),
        uy=float(geo.axis[1]),
        do_lobe=bool(do_lobe),
        do_diffuse=bool(do_diffuse),
        censor=bool(opts.censor),
        n_grid=np.asarray(n_grid, np.float64),
        chain=grid_chain(n_grid),
        segment=np.asarray(opts.search.segment, np.float64),
        max_slope=geo.max_slope,
        lo=float(np.log(opts.n_min)),
        hi=float(np.log(opts.n_max)),
        iters_naive=int(opts.iters_naive),
        iters_censored=int(opts.iters_censored),
        tol=float(opts.search.lm_tol),
        ptol=PRED_TOL,
        mss=MAX_SLOPE_STEP,
        mls=MAX_LOGN_STEP,
        n_split=N_SPLIT,
        second=float(opts.search.second_start),
        second_trial=int(SECOND_TRIAL),
        fraction=float(opts.shadow_fraction),
        floor=float(opts.shadow_floor),
        max_flag_l=max_flags(K, n_params[0]),
        max_flag_d=max_flags(K, n_params[1]),
        rank_lo=rank_lo,
        rank_hi=rank_hi,
        # the lobe's LM aims at the BIC's keep threshold (``Search.lobe_goal``); -1: it does not
        keep_floor2=float(noise_floor) ** 2
        if noise_floor is not None and opts.search.lobe_goal and do_lobe and do_diffuse
        else -1.0,
        keep_dk=float(n_params[0] - n_params[1]),
    )
    cfg = tuple(settings[name] for name in nb.CONFIG_FIELDS)
    out = nb.fit_fused(data.stack, data.sat, data.L, data.V, cfg, nb.chunk_order(P))
    th_l, al, bl, cl, vl, actl, th_d, ad, cd, vd, actd, nsh_l, nsh_d, nsat, n_iter, peak = out
    keys = ("theta", "alpha", "beta", "cost", "converged", "active", "n_shadow")
    res_l = dict(zip(keys, (th_l, al, bl, cl, vl, actl, nsh_l), strict=True)) if do_lobe else None
    res_d = None
    if do_diffuse:
        res_d = dict(zip(keys, (th_d, ad, np.zeros_like(ad), cd, vd, actd, nsh_d), strict=True))
    return res_l, res_d, nsat, n_iter, peak


def residuals_numba(stack, sat, L, V, params) -> np.ndarray:
    """Censored residuals of paper-family ``params`` (``models.paper.render``) with the numba
    engine: float32 (P, K, C), 0 where a saturated sample is predicted at or above its value."""
    nb = NUMBA
    P = stack.shape[0]
    data = _numba_data(stack, sat, L, V)
    kd, ks, N, n = (np.ascontiguousarray(params[k], np.float32) for k in ("kd", "ks", "normal", "shininess"))
    out = np.empty(stack.shape, np.float32)
    lobe_code = np.ascontiguousarray(params["lobe"], np.uint8)
    nb.residuals(data, kd, ks, N, n.reshape(P), lobe_code, out, nb.chunk_order(P))
    return out
