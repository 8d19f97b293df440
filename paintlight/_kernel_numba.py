"""The numba engine of the paper family and of the linear baselines (private; ``paintlight._kernel``).

Importable only where numba is installed: ``paintlight._kernel.numba_engine()`` is the one place
that imports it (and honours ``PAINTLIGHT_NUMBA=0``).

``fit_fused`` runs, per pixel and in parallel over pixels (``numba.prange``; the thread count
follows numba's own ``NUMBA_NUM_THREADS``), the algorithm of ``_kernel.fit_block``: lobe
vectors, initial normal by photometric stereo, cast shadows, the same candidate normals and ``n``
grid with closed-form non-negative colours, the same damped Gauss-Newton step with the colours
eliminated by a Schur complement, the same trust region, bounds, acceptance and stopping rules,
the same naive then censored stages. It reads the model's ``(P, K, C)`` stack and ``(1|P, K, 3)``
lights in place and ``auto`` shares the preparation between its two fits. It is faster by
arithmetic, not by a different answer:

- every LM evaluation is one feature pass and one shadow-weighted Gram matrix ``F W F^T``; the
  colours, the cost and the step are small algebra on it. Censored samples (only saturated
  samples can be censored) enter as downdates of that matrix;
- the lobe ``h^n`` and ``log h`` come from a vectorisable exp/log (``_powlog``), the grid's
  chains from square roots and squares only (``_chain_lobe``);
- the lights are padded to a multiple of 16 with zero weight (no scalar loop remainders);
- the ``prange`` body is a plain function (``_fit_range``): numba compiles a ``prange`` body as
  a parallel gufunc, which vectorises this code much worse.

Records instead of argument lists (``typing.NamedTuple``, which numba compiles as structs):

- ``Config``: the fit's settings, the same for every pixel;
- ``Data``: the caller's stack, mask, lights and view;
- ``Pixel``: one pixel's samples, weights and light / lobe vectors (padded);
- ``Stage``: what one LM run does (lobe or not, censored or not, its budget);
- ``Scratch``: every buffer, allocated once per range of pixels;
- ``Fits``: one fit's outputs for every pixel.

Every function is compiled with ``cache=True`` (once per machine, not once per process).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numba import njit, prange

from paintlight import _kernel_params as kp
from paintlight import basis
from paintlight._kernel_params import KS_MAX

#: ln 2 split for the argument reduction of exp (Cody and Waite)
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10

# fast-math without the no-NaN / no-inf assumptions (the finiteness guards must stay)
_FM = {"reassoc", "contract", "arcp", "nsz", "afn"}


class Config(NamedTuple):
    """Settings of ``fit_fused`` (see ``_kernel.fit_pixels_numba`` for their values)."""

    half: bool  # lobe vectors are half vectors (else the lights)
    m: int  # slopes of the normal: 1 (arc) or 2 (dome)
    ux: float  # arc axis (m = 1)
    uy: float
    do_lobe: bool
    do_diffuse: bool
    censor: bool
    n_grid: np.ndarray  # (G,) shininess nodes of the coarse search
    chain: np.ndarray  # (G,) int64 how each node's lobe is computed (``_kernel.grid_chain``)
    segment: np.ndarray  # (S,) candidate normals on the segment N0 -> lobe-peak normal
    max_slope: float
    lo: float  # log n bounds
    hi: float
    iters_naive: int
    iters_censored: int
    fraction: float  # shadow test
    floor: float
    max_flag_l: int
    max_flag_d: int
    rank_lo: int  # middle ranks of photometric stereo
    rank_hi: int
    tol: float = kp.LM_TOL
    ptol: float = kp.PRED_TOL
    mss: float = kp.MAX_SLOPE_STEP
    mls: float = kp.MAX_LOGN_STEP
    n_split: float = kp.N_SPLIT
    second: float = kp.SECOND_START


class Data(NamedTuple):
    stack: np.ndarray  # (P, K, C) float32
    sat: np.ndarray  # (P, K, C) bool
    L: np.ndarray  # (1|P, K, 3) float32
    V: np.ndarray  # (1|P, 3) float64


class Pixel(NamedTuple):
    y: np.ndarray  # (C, Kp) observed
    wy: np.ndarray  # (C, Kp) shadow-weighted observed
    wsh: np.ndarray  # (Kp,) shadow weights (0 on padding)
    Lx: np.ndarray  # (Kp,) light vectors
    Ly: np.ndarray
    Lz: np.ndarray
    Xx: np.ndarray  # (Kp,) lobe vectors
    Xy: np.ndarray
    Xz: np.ndarray
    sb: np.ndarray  # (C, K) saturated
    satk: np.ndarray  # (K,) any channel saturated
    sc: np.ndarray  # (C K,) channel and light of each saturated sample
    sk: np.ndarray


class Stage(NamedTuple):
    use_lobe: bool
    censor: bool  # censored loss (only saturated samples can drop out)
    nss: int  # saturated samples considered (0 in the naive stage)
    Syy: float  # sum of w y^2
    M: int  # nonlinear parameters: slopes (+ log n)
    nF: int  # feature rows
    iters: int


class Scratch(NamedTuple):
    Fa: np.ndarray  # (nF, Kp) features at the current point
    Fn: np.ndarray  # ... at the trial point
    G: np.ndarray  # (nF, nF) Gram matrix F W F^T at the current point
    Gn: np.ndarray
    R: np.ndarray  # (C, nF) F W y_c
    Rn: np.ndarray
    an: np.ndarray  # (C,) trial colours
    bn: np.ndarray
    thn: np.ndarray  # (Ml,) trial point
    step: np.ndarray
    S: np.ndarray  # (Ml, Ml) reduced normal matrix
    S0: np.ndarray
    g0: np.ndarray  # (Ml,) reduced gradient
    T: np.ndarray  # (nF, Ml) colours times feature derivatives
    GT: np.ndarray
    rr: np.ndarray  # (nF,)
    Gc: np.ndarray  # (nF, nF) channel's downdated Gram matrix
    wb: np.ndarray  # (5, Kp) lobe buffers
    wi: np.ndarray  # (Kp,) int64
    drop: np.ndarray  # (C K,) censored set
    dn: np.ndarray
    dtr: np.ndarray
    dropb: np.ndarray
    cnt: np.ndarray  # (1,) LM iterations of this pixel
    g: np.ndarray  # (K,) grey values
    gs: np.ndarray
    use: np.ndarray  # (K,) photometric-stereo samples
    sh: np.ndarray  # (K,) shadow flags
    N0: np.ndarray  # (3,)
    cands: np.ndarray  # (S, 3) candidate normals
    d: np.ndarray  # (Kp,) grid buffers
    s: np.ndarray
    h: np.ndarray
    wd: np.ndarray
    Rdc: np.ndarray  # (C,)
    Rsc: np.ndarray
    t0: np.ndarray  # (Ml,) best node per shininess region
    t1: np.ndarray
    th: np.ndarray  # (Ml,) answer, best start
    thb: np.ndarray  # (Ml,) grid's best node, then the naive answer
    th2: np.ndarray  # (Ml,) second start
    a: np.ndarray  # (C,) colours of th
    b: np.ndarray
    a2: np.ndarray  # ... of th2
    b2: np.ndarray
    ab: np.ndarray  # ... of the naive answer
    bb: np.ndarray


class Fits(NamedTuple):
    """One fit (lobe or diffuse) of every pixel: arrays with leading axis P (0 when not run)."""

    theta: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    cost: np.ndarray
    converged: np.ndarray
    active: np.ndarray
    n_shadow: np.ndarray


# --------------------------------------------------------------------------------------------
# small algebra
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always", fastmath=_FM)
def _normal(th, m, ux, uy):
    """Unit normal ``(a, b, 1) / |.|`` of the slopes in ``th`` and ``1 / |(a, b, 1)|``."""
    if m == 1:
        a = th[0] * ux
        b = th[0] * uy
    else:
        a = th[0]
        b = th[1]
    inv = 1.0 / np.sqrt(1.0 + a * a + b * b)
    return a * inv, b * inv, inv, inv


@njit(cache=True, inline="always")
def _n_features(m, use_lobe):
    """Feature rows: d, [s], dd_j (m), [ds_j (m), ds/dlog n]."""
    return (2 if use_lobe else 1) + m + (m + 1 if use_lobe else 0)


@njit(cache=True, inline="always", fastmath=_FM)
def _nnls2_free(Sdd, Sds, Sss, Rd, Rs):
    det = Sdd * Sss - Sds * Sds
    if det > 1e-9 * max(Sdd * Sss, 1e-300):
        a2 = (Sss * Rd - Sds * Rs) / det
        b2 = (Sdd * Rs - Sds * Rd) / det
        if a2 >= 0.0 and b2 >= 0.0:
            return a2, b2
    rd = max(Rd, 0.0)
    rs = max(Rs, 0.0)
    ad = rd / Sdd if Sdd > 0 else 0.0
    bs = rs / Sss if Sss > 0 else 0.0
    if -ad * rd <= -bs * rs:
        return ad, 0.0
    return 0.0, bs


@njit(cache=True, inline="always", fastmath=_FM)
def _nnls2(Sdd, Sds, Sss, Rd, Rs):
    """``_kernel.nnls2`` for one channel (the same active sets and ``KS_MAX`` guard)."""
    a, b = _nnls2_free(Sdd, Sds, Sss, Rd, Rs)
    if b > KS_MAX:
        b = KS_MAX
        a = max(Rd - KS_MAX * Sds, 0.0) / Sdd if Sdd > 0 else 0.0
    return a, b


@njit(cache=True, fastmath=_FM)
def _solve(S, b, M):
    """Gaussian elimination with partial pivoting on an M x M (M <= 3) system, in place."""
    for i in range(M):
        piv = i
        for r in range(i + 1, M):
            if abs(S[r, i]) > abs(S[piv, i]):
                piv = r
        if piv != i:
            for c in range(M):
                S[i, c], S[piv, c] = S[piv, c], S[i, c]
            b[i], b[piv] = b[piv], b[i]
        if abs(S[i, i]) < 1e-300:
            S[i, i] = 1e-300
        for r in range(i + 1, M):
            f = S[r, i] / S[i, i]
            for c in range(i, M):
                S[r, c] -= f * S[i, c]
            b[r] -= f * b[i]
    for i in range(M - 1, -1, -1):
        acc = b[i]
        for c in range(i + 1, M):
            acc -= S[i, c] * b[c]
        b[i] = acc / S[i, i]


@njit(cache=True, fastmath=_FM)
def _clip(th, cfg, use_lobe):
    """Project ``th`` onto the bounds: ``|slope| <= max_slope``, ``log n`` in ``[lo, hi]``."""
    for j in range(cfg.m):
        th[j] = min(max(th[j], -cfg.max_slope), cfg.max_slope)
    if use_lobe:
        th[cfg.m] = min(max(th[cfg.m], cfg.lo), cfg.hi)


@njit(cache=True, inline="always", fastmath=_FM)
def _row_col(A, i, B, j, n):
    """``sum_l A[i, l] B[l, j]`` over the first n terms."""
    acc = 0.0
    for l2 in range(n):
        acc += A[i, l2] * B[l2, j]
    return acc


@njit(cache=True, inline="always")
def _copy(src, dst, n):
    for j in range(n):
        dst[j] = src[j]


# --------------------------------------------------------------------------------------------
# the lobe
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def _powlog(h, n, s, lh, ib, mb, eb):
    """``s = h^n`` and ``lh = log h`` (both 0 where ``h <= 0``) in loops the compiler vectorises.

    ``log`` splits ``h = m 2^e`` with ``m`` in [sqrt(1/2), sqrt(2)) by bit operations and sums
    ``2 atanh((m-1)/(m+1))`` to ``f^21`` (|f| <= 0.172: error below 1e-16); ``exp`` reduces
    ``x = k ln 2 + r``, |r| <= ln2/2, and sums the Taylor series of ``e^r`` to ``r^13`` (error below
    1e-16), times ``2^k`` built from bits. ``h`` below 1e-300 is treated as 1e-300 (``s``
    underflows to 0 long before)."""
    K = h.shape[0]
    for k in range(K):
        hk = h[k]
        eb[k] = hk if hk > 1e-300 else 1e-300
    bits = eb.view(np.int64)
    for k in range(K):
        b = bits[k]
        e = (b >> 52) - 1023
        ib[k] = (b & 0x000FFFFFFFFFFFFF) | 0x3FF0000000000000
        mb[k] = e
    mf = ib.view(np.float64)
    for k in range(K):
        mm = mf[k]
        e = mb[k]
        big = mm > 1.4142135623730951
        mm = mm * 0.5 if big else mm
        e = e + 1.0 if big else e
        f = (mm - 1.0) / (mm + 1.0)
        f2 = f * f
        p = 1.0 / 21.0
        for odd in range(19, 0, -2):
            p = p * f2 + 1.0 / odd
        lh[k] = e * LN2_HI + (2.0 * f * p + e * LN2_LO)
    for k in range(K):
        lh[k] = lh[k] if h[k] > 0.0 else 0.0
    for k in range(K):
        x = n * lh[k]
        x = x if x > -700.0 else -700.0
        kk = np.floor(x * 1.4426950408889634 + 0.5)
        r = (x - kk * LN2_HI) - kk * LN2_LO
        q = 1.0 / 6227020800.0
        q = q * r + 1.0 / 479001600.0
        q = q * r + 1.0 / 39916800.0
        q = q * r + 1.0 / 3628800.0
        q = q * r + 1.0 / 362880.0
        q = q * r + 1.0 / 40320.0
        q = q * r + 1.0 / 5040.0
        q = q * r + 1.0 / 720.0
        q = q * r + 1.0 / 120.0
        q = q * r + 1.0 / 24.0
        q = q * r + 1.0 / 6.0
        q = q * r + 0.5
        q = q * r + 1.0
        q = q * r + 1.0
        s[k] = q
        mb[k] = kk
    for k in range(K):
        ib[k] = (np.int64(mb[k]) + 1023) << 52
    for k in range(K):
        s[k] = s[k] * mf[k] if h[k] > 0.0 else 0.0


@njit(cache=True, fastmath=_FM)
def lobe(h, n, s, ds_dh, ds_dlogn, wb, wi):
    """The lobe ``s = max(h, 0)^n`` and its derivatives, for every light at once.

    ``ds_dh = n s / h`` and ``ds_dlogn = n log(h) s`` (all 0 where ``h <= 0``); ``wb`` (>= 3, K)
    and ``wi`` (K,) are scratch."""
    _powlog(h, n, s, ds_dlogn, wi, wb[0], wb[1])
    for k in range(h.shape[0]):
        hk = h[k]
        sv = s[k]
        ds_dh[k] = n * sv / hk if hk > 0.0 else 0.0
        ds_dlogn[k] = n * ds_dlogn[k] * sv


@njit(cache=True, fastmath=_FM)
def _chain_lobe(code, nn, h, s):
    """The grid's lobe ``s = h^nn`` from the previous node's (``_kernel.grid_chain`` codes):
    0 squares it (the chain doubles n), 1 ``h sqrt(h)``, 2 ``h^2 sqrt(sqrt(h))``, 3 exp/log."""
    K = h.shape[0]
    if code == 0:
        for k in range(K):
            s[k] = s[k] * s[k]
    elif code == 1:
        for k in range(K):
            s[k] = h[k] * np.sqrt(h[k])
    elif code == 2:
        for k in range(K):
            s[k] = h[k] * h[k] * np.sqrt(np.sqrt(h[k]))
    else:
        for k in range(K):
            s[k] = np.exp(nn * np.log(h[k])) if h[k] > 0.0 else 0.0


# --------------------------------------------------------------------------------------------
# features, moments, colours
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def _rows(th, px, cfg, use_lobe, Fb, w):
    """Basis rows and derivatives into ``Fb`` (nF, Kp), the layout of ``_kernel.features``.

    With ``N = (a, b, 1) / |.|``: ``d(N.L)/da = (L.e - (N.L) N.e) / |.|`` along the slope's
    in-plane direction ``e``, ``ds/da = n s / h d(N.X)/da``."""
    m = cfg.m
    K = px.Lx.shape[0]
    Nx, Ny, Nz, inv = _normal(th, m, cfg.ux, cfg.uy)
    nb = 2 if use_lobe else 1
    if m == 1:
        e0x, e0y = cfg.ux, cfg.uy
    else:
        e0x, e0y = 1.0, 0.0
    Ne0 = Nx * e0x + Ny * e0y
    Ne1 = Ny
    Lx, Ly, Lz = px.Lx, px.Ly, px.Lz
    for k in range(K):
        c = Nx * Lx[k] + Ny * Ly[k] + Nz * Lz[k]
        lit = c > 0.0
        Fb[0, k] = c if lit else 0.0
        Fb[nb, k] = (Lx[k] * e0x + Ly[k] * e0y - c * Ne0) * inv if lit else 0.0
        if m == 2:
            Fb[nb + 1, k] = (Ly[k] - c * Ne1) * inv if lit else 0.0
    if not use_lobe:
        return
    Xx, Xy, Xz = px.Xx, px.Xy, px.Xz
    hb = w.wb[2]
    for k in range(K):
        hb[k] = Nx * Xx[k] + Ny * Xy[k] + Nz * Xz[k]
    nsh = w.wb[3]
    lobe(hb, np.exp(th[m]), Fb[1], nsh, Fb[nb + 2 * m], w.wb, w.wi)
    for k in range(K):
        Fb[nb + m, k] = nsh[k] * (Xx[k] * e0x + Xy[k] * e0y - hb[k] * Ne0) * inv
        if m == 2:
            Fb[nb + m + 1, k] = nsh[k] * (Xy[k] - hb[k] * Ne1) * inv


@njit(cache=True, fastmath=_FM)
def _gram(Fb, nF, px, G, R):
    """``G = F diag(w) F^T`` (nF x nF) and ``R_c = F diag(w) y_c`` (C x nF)."""
    wsh, wy = px.wsh, px.wy
    C, K = wy.shape
    for i in range(nF):
        for j in range(i, nF):
            acc = 0.0
            for k in range(K):
                acc += wsh[k] * Fb[i, k] * Fb[j, k]
            G[i, j] = acc
            G[j, i] = acc
        for c in range(C):
            acc = 0.0
            for k in range(K):
                acc += wy[c, k] * Fb[i, k]
            R[c, i] = acc


@njit(cache=True, fastmath=_FM)
def _colour_solve(c, G, R, Fb, px, st, drop):
    """Channel c's colours on the active set ``drop`` (the shared moments minus the dropped
    samples' terms) and the full shadow-weighted quadratic at them."""
    Sdd = G[0, 0]
    Rd = R[c, 0]
    Sds = 0.0
    Sss = 0.0
    Rs = 0.0
    if st.use_lobe:
        Sds = G[0, 1]
        Sss = G[1, 1]
        Rs = R[c, 1]
    for i in range(st.nss):
        if drop[i] and px.sc[i] == c:
            k = px.sk[i]
            dk = Fb[0, k]
            yv = px.y[c, k]
            Sdd -= dk * dk
            Rd -= yv * dk
            if st.use_lobe:
                sv = Fb[1, k]
                Sds -= dk * sv
                Sss -= sv * sv
                Rs -= yv * sv
    if st.use_lobe:
        a, b = _nnls2(Sdd, Sds, Sss, Rd, Rs)
    else:
        a = max(Rd, 0.0) / Sdd if Sdd > 0 else 0.0
        b = 0.0
    q = a * a * G[0, 0] - 2 * a * R[c, 0]
    if st.use_lobe:
        q += 2 * a * b * G[0, 1] + b * b * G[1, 1] - 2 * b * R[c, 1]
    return a, b, q


@njit(cache=True, fastmath=_FM)
def _colours_mom(G, R, Fb, px, st, drop, dnew, alpha, beta):
    """Colours and cost of ``_kernel.evaluate_theta`` from the shared moments ``G``, ``R`` with
    the censored samples taken out by downdating.

    The same three active-set passes as the numpy engine (solve on the current set ``drop``,
    then re-test every saturated sample: censored when predicted at or above its value), stopped
    early once the set is stable. Returns the cost; ``drop`` holds the final set."""
    C = R.shape[0]
    passes = 3 if st.censor else 1
    cost = st.Syy
    for _ in range(passes):
        cost = st.Syy
        for c in range(C):
            a, b, q = _colour_solve(c, G, R, Fb, px, st, drop)
            alpha[c] = a
            beta[c] = b
            cost += q
        same = True
        for i in range(st.nss):
            c = px.sc[i]
            k = px.sk[i]
            r = px.y[c, k] - alpha[c] * Fb[0, k] - (beta[c] * Fb[1, k] if st.use_lobe else 0.0)
            dn = st.censor and r <= 0.0
            dnew[i] = dn
            if dn:
                cost -= r * r
            if dn != drop[i]:
                same = False
        _copy(dnew, drop, st.nss)
        if same:
            # the set is stable: a further pass would repeat this one exactly
            break
    return max(cost, 0.0)


# --------------------------------------------------------------------------------------------
# the Levenberg-Marquardt step and loop
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def _channel_system(c, G, R, Fb, px, st, m, drop, a, bb, w):
    """Channel c's Gram matrix ``Gc`` and residual moments ``rr`` on its active set, the map
    ``T`` from feature rows to the columns ``g_j = alpha dd_j + beta ds_j`` and ``GT = Gc T``."""
    nF, M, nb = st.nF, st.M, (2 if st.use_lobe else 1)
    Gc, rr, T, GT = w.Gc, w.rr, w.T, w.GT
    for i in range(nF):
        rr[i] = R[c, i]
        for j in range(nF):
            Gc[i, j] = G[i, j]
    for i2 in range(st.nss):
        if drop[i2] and px.sc[i2] == c:
            k = px.sk[i2]
            yv = px.y[c, k]
            for i in range(nF):
                fi = Fb[i, k]
                rr[i] -= yv * fi
                for j in range(nF):
                    Gc[i, j] -= fi * Fb[j, k]
    for i in range(nF):
        for j in range(M):
            T[i, j] = 0.0
    for j in range(m):
        T[nb + j, j] = a
        if st.use_lobe:
            T[nb + m + j, j] = bb
    if st.use_lobe:
        T[nb + 2 * m, m] = bb
    for i in range(nF):
        rr[i] -= a * Gc[0, i] + (bb * Gc[1, i] if st.use_lobe else 0.0)
        for j in range(M):
            GT[i, j] = _row_col(Gc, i, T, j, nF)


@njit(cache=True, fastmath=_FM)
def _eliminate_colours(st, a, bb, w):
    """Add channel's ``T^T Gc T`` to ``S`` and ``T^T rr`` to the step, minus the Schur complement
    of its colours (per channel 2 x 2, or 1 x 1 without the lobe; colours at 0 held there)."""
    nF, M = st.nF, st.M
    S, out, T, GT, Gc, rr = w.S, w.step, w.T, w.GT, w.Gc, w.rr
    for j in range(M):
        accf = 0.0
        for i in range(nF):
            accf += T[i, j] * rr[i]
        out[j] += accf
        for l2 in range(M):
            acc = 0.0
            for i in range(nF):
                acc += T[i, j] * GT[i, l2]
            S[j, l2] += acc
    fa = 1.0 if a > 0 else 0.0
    if st.use_lobe:
        fb = 1.0 if bb > 0 else 0.0
        a00 = Gc[0, 0] * fa + (1.0 - fa)
        a11 = Gc[1, 1] * fb + (1.0 - fb)
        a01 = Gc[0, 1] * fa * fb
        ridge = 1e-9 * (a00 + a11)
        a00 += ridge
        a11 += ridge
        det = a00 * a11 - a01 * a01
        if abs(det) < 1e-300:
            det = 1e-300
        i00 = a11 / det
        i11 = a00 / det
        i01 = -a01 / det
        e0 = rr[0] * fa
        e1 = rr[1] * fb
        for j in range(M):
            B0j = GT[0, j] * fa
            B1j = GT[1, j] * fb
            AiB0 = i00 * B0j + i01 * B1j
            AiB1 = i01 * B0j + i11 * B1j
            out[j] -= AiB0 * e0 + AiB1 * e1
            for l2 in range(M):
                S[l2, j] -= GT[0, l2] * fa * AiB0 + GT[1, l2] * fb * AiB1
    else:
        a00 = Gc[0, 0] * fa + (1.0 - fa)
        if a00 < 1e-300:
            a00 = 1e-300
        e0 = rr[0] * fa
        for j in range(M):
            AiB0 = GT[0, j] * fa / a00
            out[j] -= AiB0 * e0
            for l2 in range(M):
                S[l2, j] -= GT[0, l2] * fa * AiB0


@njit(cache=True, fastmath=_FM)
def _damped_step(st, cfg, lam, w):
    """Solve ``(S + lam (diag S + floor)) step = rhs`` in place of the rhs, scale the step into
    the trust region and return the Gauss-Newton model's cost reduction
    ``2 step.rhs - step^T S step``."""
    M = st.M
    S, out, S0, g0 = w.S, w.step, w.S0, w.g0
    dmax = 0.0
    for j in range(M):
        dmax = max(dmax, abs(S[j, j]))
        g0[j] = out[j]
        for l2 in range(M):
            S0[j, l2] = S[j, l2]
    floor = 1e-6 * dmax + 1e-12
    for j in range(M):
        S[j, j] += lam * (max(S[j, j], 0.0) + floor)
    _solve(S, out, M)
    scale = 1.0
    for j in range(M):
        if not np.isfinite(out[j]):
            out[j] = 0.0
        lim = cfg.mls if (st.use_lobe and j == cfg.m) else cfg.mss
        scale = max(scale, abs(out[j]) / lim)
    pred = 0.0
    for j in range(M):
        out[j] = out[j] / scale
    for j in range(M):
        pred += 2.0 * out[j] * g0[j]
        for l2 in range(M):
            pred -= out[j] * S0[j, l2] * out[l2]
    return pred


@njit(cache=True, fastmath=_FM)
def _step_mom(G, R, Fb, px, st, cfg, drop, alpha, beta, lam, w):
    """``_kernel.lm_step`` from the moments into ``w.step``; returns the predicted reduction.

    Channel c's Gram matrix is the shared one downdated by the censored samples of c; the same
    Schur complement, damping and trust region as the numpy engine."""
    M = st.M
    for i in range(M):
        w.step[i] = 0.0
        for j in range(M):
            w.S[i, j] = 0.0
    for c in range(R.shape[0]):
        _channel_system(c, G, R, Fb, px, st, cfg.m, drop, alpha[c], beta[c], w)
        _eliminate_colours(st, alpha[c], beta[c], w)
    return _damped_step(st, cfg, lam, w)


@njit(cache=True, fastmath=_FM)
def _evaluate(th, px, st, cfg, w, F, G, R, drop, dnew, alpha, beta):
    """Features, moments, colours and cost at ``th`` (the active set starts from ``drop``)."""
    _rows(th, px, cfg, st.use_lobe, F, w)
    _gram(F, st.nF, px, G, R)
    return _colours_mom(G, R, F, px, st, drop, dnew, alpha, beta)


@njit(cache=True, fastmath=_FM)
def _accept(st, C, K, alpha, beta, w):
    """Make the trial point (colours, moments, features, active set) the current one."""
    for c in range(C):
        alpha[c] = w.an[c]
        beta[c] = w.bn[c]
    for i in range(st.nF):
        for j in range(st.nF):
            w.G[i, j] = w.Gn[i, j]
        for c in range(C):
            w.R[c, i] = w.Rn[c, i]
        for k in range(K):
            w.Fa[i, k] = w.Fn[i, k]
    _copy(w.dtr, w.drop, st.nss)


@njit(cache=True, fastmath=_FM)
def _lm_mom(th, alpha, beta, px, st, cfg, w):
    """``_kernel.levenberg_marquardt`` on moments for one pixel from ``th``.

    Per iteration one feature evaluation and one shadow-weighted Gram matrix; colours, cost and
    step are small algebra on it, the censored samples enter as downdates. The same iteration,
    acceptance and stopping rules. ``th``, ``alpha``, ``beta`` and ``w.drop`` (the censored set)
    out, ``w.Fa`` the features there; returns (cost, converged)."""
    C = px.wy.shape[0]
    M = st.M
    for i in range(st.nss):
        w.drop[i] = False
    cost = _evaluate(th, px, st, cfg, w, w.Fa, w.G, w.R, w.drop, w.dn, alpha, beta)
    lam = 1e-3
    for _ in range(st.iters):
        w.cnt[0] += 1
        pred = _step_mom(w.G, w.R, w.Fa, px, st, cfg, w.drop, alpha, beta, lam, w)
        if not st.censor and pred <= cfg.ptol * cfg.tol * cost + 1e-14:
            # the model predicts a change below the tolerance: converged, trial skipped
            # (naive stage only: under censoring the active set can change, the model not)
            return cost, True
        moved = 0.0
        for j in range(M):
            w.thn[j] = th[j] + w.step[j]
        _clip(w.thn, cfg, st.use_lobe)
        for j in range(M):
            moved = max(moved, abs(w.thn[j] - th[j]))
        _copy(w.drop, w.dtr, st.nss)
        cn = _evaluate(w.thn, px, st, cfg, w, w.Fn, w.Gn, w.Rn, w.dtr, w.dn, w.an, w.bn)
        small = abs(cost - cn) <= cfg.tol * cost + 1e-14 or moved < 1e-7
        if cn < cost:
            lam = max(lam / 3.0, 1e-7)
            _copy(w.thn, th, M)
            _accept(st, C, w.Fa.shape[1], alpha, beta, w)
            cost = cn
        else:
            lam = min(lam * 8.0, 1e8)
        if small or lam >= 1e8:
            return cost, True
    return cost, False


# --------------------------------------------------------------------------------------------
# coarse search
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def _rescan_mom(th, px, st, cfg, w):
    """Best ``log n`` on the grid at the normal of ``th`` under the censored loss (stage 2's
    re-scan); the lobe per node by the grid's chains (``w.Fn`` rows: d, s, h)."""
    K = px.Lx.shape[0]
    Fr = w.Fn
    Nx, Ny, Nz, inv = _normal(th, cfg.m, cfg.ux, cfg.uy)
    for k in range(K):
        c = Nx * px.Lx[k] + Ny * px.Ly[k] + Nz * px.Lz[k]
        Fr[0, k] = c if c > 0.0 else 0.0
        hk = Nx * px.Xx[k] + Ny * px.Xy[k] + Nz * px.Xz[k]
        Fr[2, k] = hk if hk > 0.0 else 0.0
    bestc = np.inf
    bestn = th[cfg.m]
    for gi in range(cfg.n_grid.shape[0]):
        _chain_lobe(cfg.chain[gi], cfg.n_grid[gi], Fr[2], Fr[1])
        _gram(Fr, 2, px, w.G, w.R)
        for i in range(st.nss):
            w.drop[i] = False
        cc = _colours_mom(w.G, w.R, Fr, px, st, w.drop, w.dn, w.a, w.b)
        if cc < bestc:
            bestc = cc
            bestn = np.log(cfg.n_grid[gi])
    return bestn


@njit(cache=True, fastmath=_FM)
def _candidate_theta(N, th, cfg):
    """Slopes of the unit normal ``N`` (clipped; facing the camera when ``N_z <= 0``) into ``th``."""
    if N[2] > 1e-6:
        sa = min(max(N[0] / N[2], -cfg.max_slope), cfg.max_slope)
        sb = min(max(N[1] / N[2], -cfg.max_slope), cfg.max_slope)
    else:
        sa = 0.0
        sb = 0.0
    if cfg.m == 1:
        th[0] = min(max(sa * cfg.ux + sb * cfg.uy, -cfg.max_slope), cfg.max_slope)
    else:
        th[0] = sa
        th[1] = sb


@njit(cache=True, fastmath=_FM)
def _diffuse_moments(th, px, cfg, use_lobe, w):
    """At the normal of ``th``: ``d = max(N.L, 0)``, ``w d``, ``h = max(N.X, 0)``, the moments
    ``R_d`` per channel into the scratch; returns ``S_dd``."""
    C, K = px.y.shape
    Nx, Ny, Nz, inv = _normal(th, cfg.m, cfg.ux, cfg.uy)
    Sdd = 0.0
    for k in range(K):
        c = Nx * px.Lx[k] + Ny * px.Ly[k] + Nz * px.Lz[k]
        dk = c if c > 0.0 else 0.0
        w.d[k] = dk
        w.wd[k] = px.wsh[k] * dk
        Sdd += w.wd[k] * dk
        if use_lobe:
            hk = Nx * px.Xx[k] + Ny * px.Xy[k] + Nz * px.Xz[k]
            w.h[k] = hk if hk > 0.0 else 0.0
    for c in range(C):
        acc = 0.0
        for k in range(K):
            acc += px.wy[c, k] * w.d[k]
        w.Rdc[c] = acc
    return Sdd


@njit(cache=True, fastmath=_FM)
def _lobe_moments(px, w):
    """``S_ds``, ``S_ss`` and ``R_s`` per channel (into the scratch) of the lobe in ``w.s``."""
    C, K = px.y.shape
    s, wy = w.s, px.wy
    Sds = 0.0
    Sss = 0.0
    if C == 3:
        # one pass for every lobe moment (the common RGB case)
        r0 = 0.0
        r1 = 0.0
        r2 = 0.0
        for k in range(K):
            sv = s[k]
            Sds += w.wd[k] * sv
            Sss += px.wsh[k] * sv * sv
            r0 += wy[0, k] * sv
            r1 += wy[1, k] * sv
            r2 += wy[2, k] * sv
        w.Rsc[0] = r0
        w.Rsc[1] = r1
        w.Rsc[2] = r2
        return Sds, Sss
    for k in range(K):
        Sds += w.wd[k] * s[k]
        Sss += px.wsh[k] * s[k] * s[k]
    for c in range(C):
        acc = 0.0
        for k in range(K):
            acc += wy[c, k] * s[k]
        w.Rsc[c] = acc
    return Sds, Sss


@njit(cache=True, fastmath=_FM)
def _node_cost(Sdd, Sds, Sss, Syy, use_lobe, w):
    """Naive cost at one grid node with closed-form colours (``_nnls2`` with the 2 x 2 inverse
    shared by the channels)."""
    tot = Syy
    iSdd = 1.0 / Sdd if Sdd > 0 else 0.0
    det = Sdd * Sss - Sds * Sds
    okdet = det > 1e-9 * max(Sdd * Sss, 1e-300)
    idet = 1.0 / det if okdet else 0.0
    iSss = 1.0 / Sss if Sss > 0 else 0.0
    for c in range(w.Rdc.shape[0]):
        Rd = w.Rdc[c]
        if not use_lobe:
            aa = max(Rd, 0.0) * iSdd
            tot += aa * aa * Sdd - 2 * aa * Rd
            continue
        Rs = w.Rsc[c]
        a2 = (Sss * Rd - Sds * Rs) * idet
        b2 = (Sdd * Rs - Sds * Rd) * idet
        if okdet and a2 >= 0.0 and b2 >= 0.0:
            aa = a2
            bv = b2
        else:
            rd = max(Rd, 0.0)
            rs = max(Rs, 0.0)
            ad = rd * iSdd
            bs = rs * iSss
            if -ad * rd <= -bs * rs:
                aa = ad
                bv = 0.0
            else:
                aa = 0.0
                bv = bs
        if bv > KS_MAX:
            bv = KS_MAX
            aa = max(Rd - KS_MAX * Sds, 0.0) * iSdd
        tot += aa * aa * Sdd + 2 * aa * bv * Sds + bv * bv * Sss - 2 * (aa * Rd + bv * Rs)
    return tot


@njit(cache=True, fastmath=_FM)
def _grid_fast(ncand, px, st, cfg, w):
    """The coarse search of ``_kernel.grid_search`` over ``w.cands`` x the n grid.

    The lobe at the chain starts 1.5 and 2.25 is ``h sqrt(h)`` and ``h^2 sqrt(sqrt(h))``, the
    doubling steps square it (``s(2n) = s(n)^2``): the grid costs square roots and products only.
    The diffuse sums are shared by every ``n`` of a candidate normal. The best node goes to
    ``w.thb``, the best of the other shininess region to ``w.th2``; returns both costs."""
    M, m = st.M, cfg.m
    th = w.th
    bc0 = 1e300
    bc1 = 1e300
    n_ng = cfg.n_grid.shape[0] if st.use_lobe else 1
    for ci in range(ncand):
        _candidate_theta(w.cands[ci], th, cfg)
        Sdd = _diffuse_moments(th, px, cfg, st.use_lobe, w)
        Sds = 0.0
        Sss = 0.0
        for gi in range(n_ng):
            if st.use_lobe:
                th[m] = np.log(cfg.n_grid[gi])
                _chain_lobe(cfg.chain[gi], cfg.n_grid[gi], w.h, w.s)
                Sds, Sss = _lobe_moments(px, w)
            tot = _node_cost(Sdd, Sds, Sss, st.Syy, st.use_lobe, w)
            if st.use_lobe and cfg.n_grid[gi] > cfg.n_split:
                if tot < bc1:
                    bc1 = tot
                    _copy(th, w.t1, M)
            elif tot < bc0:
                bc0 = tot
                _copy(th, w.t0, M)
    if bc1 < bc0:
        _copy(w.t1, w.thb, M)
        _copy(w.t0, w.th2, M)
        return bc1, bc0
    _copy(w.t0, w.thb, M)
    _copy(w.t1, w.th2, M)
    return bc0, bc1


# --------------------------------------------------------------------------------------------
# preparation: initial normal, shadows, candidates
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def _middle_ranks(px, K, cfg, w):
    """Grey values ``w.g`` and the photometric-stereo samples ``w.use``: ranks ``rank_lo`` to
    ``rank_hi`` of the grey value, unsaturated (insertion sort: K is a few dozen)."""
    C = px.y.shape[0]
    g, gs = w.g, w.gs
    for k in range(K):
        acc = 0.0
        for c in range(C):
            acc += px.y[c, k]
        g[k] = acc / C
        gs[k] = g[k]
    for i in range(1, K):
        v = gs[i]
        j = i - 1
        while j >= 0 and gs[j] > v:
            gs[j + 1] = gs[j]
            j -= 1
        gs[j + 1] = v
    glo = gs[cfg.rank_lo]
    ghi = gs[cfg.rank_hi]
    for k in range(K):
        w.use[k] = g[k] >= glo and g[k] <= ghi and not px.satk[k]


@njit(cache=True, fastmath=_FM)
def _stereo_arc(px, K, cfg, w):
    """Unclamped Lambert ``g ~ b0 (L.u) + b1 L_z`` by least squares on ``w.use``: the normal
    ``(b0 u, b1)`` (not normalised)."""
    ux, uy = cfg.ux, cfg.uy
    M00 = M01 = M11 = r0 = r1 = 0.0
    for k in range(K):
        if w.use[k]:
            c0 = px.Lx[k] * ux + px.Ly[k] * uy
            c1 = px.Lz[k]
            M00 += c0 * c0
            M01 += c0 * c1
            M11 += c1 * c1
            r0 += w.g[k] * c0
            r1 += w.g[k] * c1
    rg = 1e-9 * (M00 + M11) + 1e-30
    a00 = M00 + rg
    a11 = M11 + rg
    det = a00 * a11 - M01 * M01
    b0 = b1 = 0.0
    if det != 0.0:
        b0 = (a11 * r0 - M01 * r1) / det
        b1 = (a00 * r1 - M01 * r0) / det
    if not (np.isfinite(b0) and np.isfinite(b1)):
        b0 = b1 = 0.0
    return b0 * ux, b0 * uy, b1


@njit(cache=True, fastmath=_FM)
def _stereo_dome(px, K, w):
    """Unclamped Lambert ``g ~ b.L`` by least squares on ``w.use`` (Cramer's rule): ``b``."""
    Lx, Ly, Lz, g = px.Lx, px.Ly, px.Lz, w.g
    M00 = M01 = M02 = M11 = M12 = M22 = r0 = r1 = r2 = 0.0
    for k in range(K):
        if w.use[k]:
            M00 += Lx[k] * Lx[k]
            M01 += Lx[k] * Ly[k]
            M02 += Lx[k] * Lz[k]
            M11 += Ly[k] * Ly[k]
            M12 += Ly[k] * Lz[k]
            M22 += Lz[k] * Lz[k]
            r0 += g[k] * Lx[k]
            r1 += g[k] * Ly[k]
            r2 += g[k] * Lz[k]
    rg = 1e-9 * (M00 + M11 + M22) + 1e-30
    a00 = M00 + rg
    a11 = M11 + rg
    a22 = M22 + rg
    c00 = a11 * a22 - M12 * M12
    c01 = M02 * M12 - M01 * a22
    c02 = M01 * M12 - M02 * a11
    det = a00 * c00 + M01 * c01 + M02 * c02
    nx = ny = nz = 0.0
    if det != 0.0:
        c11 = a00 * a22 - M02 * M02
        c12 = M01 * M02 - a00 * M12
        c22 = a00 * a11 - M01 * M01
        nx = (c00 * r0 + c01 * r1 + c02 * r2) / det
        ny = (c01 * r0 + c11 * r1 + c12 * r2) / det
        nz = (c02 * r0 + c12 * r1 + c22 * r2) / det
    if not (np.isfinite(nx) and np.isfinite(ny) and np.isfinite(nz)):
        nx = ny = nz = 0.0
    return nx, ny, nz


@njit(cache=True, fastmath=_FM)
def _prepare(px, K, cfg, w):
    """Initial normal ``w.N0`` and cast-shadow flags ``w.sh`` of one pixel on its first ``K``
    lights (``_kernel.initial_normals`` + ``detect_shadows``); returns the number flagged."""
    _middle_ranks(px, K, cfg, w)
    if cfg.m == 1:
        nx, ny, nz = _stereo_arc(px, K, cfg, w)
    else:
        nx, ny, nz = _stereo_dome(px, K, w)
    if not nz > 1e-9:
        nx = 0.0
        ny = 0.0
        nz = 1.0
    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
    N0 = w.N0
    N0[0] = nx / nn
    N0[1] = ny / nn
    N0[2] = nz / nn
    # cast shadows: much darker than the diffuse prediction of N0
    Sdd = 0.0
    Sdg = 0.0
    for k in range(K):
        dk = N0[0] * px.Lx[k] + N0[1] * px.Ly[k] + N0[2] * px.Lz[k]
        dk = dk if dk > 0.0 else 0.0
        w.gs[k] = dk
        if w.use[k]:
            Sdd += dk * dk
            Sdg += dk * w.g[k]
    alb = Sdg / Sdd if Sdd > 0.0 else 0.0
    n_sh = 0
    for k in range(K):
        pred = alb * w.gs[k]
        f = w.g[k] < cfg.fraction * pred and pred - w.g[k] > cfg.floor and not px.satk[k]
        w.sh[k] = f
        if f:
            n_sh += 1
    return n_sh


@njit(cache=True, fastmath=_FM)
def _candidates(px, K, cfg, w):
    """Candidate normals ``w.cands`` on the segment from ``N0`` to the normal that puts the
    lobe's peak on the brightest unshadowed sample; returns how many."""
    C = px.y.shape[0]
    kmax = 0
    gmax = -1e300
    for k in range(K):
        acc = 0.0
        for c in range(C):
            acc += px.y[c, k] * px.wsh[k]
        if acc > gmax:
            gmax = acc
            kmax = k
    px_, py_, pz_ = px.Xx[kmax], px.Xy[kmax], px.Xz[kmax]
    pn = max(np.sqrt(px_ * px_ + py_ * py_ + pz_ * pz_), 1e-12)
    px_ /= pn
    py_ /= pn
    pz_ /= pn
    N0 = w.N0
    for i in range(cfg.segment.shape[0]):
        f = cfg.segment[i]
        cx = (1.0 - f) * N0[0] + f * px_
        cy = (1.0 - f) * N0[1] + f * py_
        cz = (1.0 - f) * N0[2] + f * pz_
        cn = max(np.sqrt(cx * cx + cy * cy + cz * cz), 1e-12)
        w.cands[i, 0] = cx / cn
        w.cands[i, 1] = cy / cn
        w.cands[i, 2] = cz / cn
    return cfg.segment.shape[0]


@njit(cache=True, fastmath=_FM)
def _load_pixel(p, data, cfg, px, K):
    """Pixel ``p``'s samples, saturation and light / lobe vectors into ``px``; returns the number
    of lights with a saturated channel and the number of saturated samples (listed in sc, sk)."""
    C = px.y.shape[0]
    q = p if data.L.shape[0] > 1 else 0
    qv = p if data.V.shape[0] > 1 else 0
    Vx, Vy, Vz = data.V[qv, 0], data.V[qv, 1], data.V[qv, 2]
    ns = 0
    for k in range(K):
        lx = np.float64(data.L[q, k, 0])
        ly = np.float64(data.L[q, k, 1])
        lz = np.float64(data.L[q, k, 2])
        px.Lx[k] = lx
        px.Ly[k] = ly
        px.Lz[k] = lz
        if cfg.half:
            hx = lx + Vx
            hy = ly + Vy
            hz = lz + Vz
            hn = np.sqrt(hx * hx + hy * hy + hz * hz)
            if hn > 1e-6:
                px.Xx[k] = hx / hn
                px.Xy[k] = hy / hn
                px.Xz[k] = hz / hn
            else:  # L = -V: no half vector (see paper.lobe_vectors)
                px.Xx[k] = 0.0
                px.Xy[k] = 0.0
                px.Xz[k] = 1.0
        else:
            px.Xx[k] = lx
            px.Xy[k] = ly
            px.Xz[k] = lz
        anys = False
        for c in range(C):
            px.y[c, k] = data.stack[p, k, c]
            sv = data.sat[p, k, c]
            px.sb[c, k] = sv
            anys = anys or sv
        px.satk[k] = anys
        if anys:
            ns += 1
    nss = 0
    if ns > 0:
        for k in range(K):
            for c in range(C):
                if px.sb[c, k]:
                    px.sc[nss] = c
                    px.sk[nss] = k
                    nss += 1
    return ns, nss


@njit(cache=True, fastmath=_FM)
def _shadow_weights(px, K, keep_sh, w):
    """Weights ``wsh`` (0 on the flagged shadows when they are kept), ``wy = wsh y``; returns
    (flagged, ``S_yy``)."""
    C = px.y.shape[0]
    nfl = 0
    for k in range(K):
        if keep_sh and w.sh[k]:
            px.wsh[k] = 0.0
            nfl += 1
        else:
            px.wsh[k] = 1.0
    Syy = 0.0
    for c in range(C):
        for k in range(K):
            px.wy[c, k] = px.wsh[k] * px.y[c, k]
            Syy += px.wy[c, k] * px.y[c, k]
    return nfl, Syy


# --------------------------------------------------------------------------------------------
# one pixel's fits
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def _naive_stage(px, K, st, cfg, w):
    """Stage 1: grid, LM from the best node into ``w.th`` / ``w.a``, ``w.b``, and (lobe) the
    second start from the other shininess region; returns (cost, converged)."""
    C = px.y.shape[0]
    M = st.M
    ncand = 1
    if st.use_lobe:
        ncand = _candidates(px, K, cfg, w)
    else:
        for j in range(3):
            w.cands[0, j] = w.N0[j]
    best, alt = _grid_fast(ncand, px, st, cfg, w)
    _copy(w.thb, w.th, M)
    _clip(w.th, cfg, st.use_lobe)
    cst, cv = _lm_mom(w.th, w.a, w.b, px, st, cfg, w)
    if st.use_lobe and alt < cfg.second * cst:
        # second start: the best node of the other shininess region
        _clip(w.th2, cfg, st.use_lobe)
        c2, cv2 = _lm_mom(w.th2, w.a2, w.b2, px, st, cfg, w)
        if c2 < cst:
            cst, cv = c2, cv2
            _copy(w.th2, w.th, M)
            _copy(w.a2, w.a, C)
            _copy(w.b2, w.b, C)
    return cst, cv


@njit(cache=True, fastmath=_FM)
def _censored_stage(px, st, cfg, w, cst, cv):
    """Stage 2 from the naive answer in ``w.th``: (lobe) re-scan n under censoring, LM under the
    censored loss, keep the better of the two answers under that loss; returns (cost, conv)."""
    C = px.y.shape[0]
    M = st.M
    _copy(w.th, w.thb, M)
    for i in range(st.nss):
        w.dropb[i] = False
    st0 = Stage(st.use_lobe, True, st.nss, st.Syy, M, 2 if st.use_lobe else 1, 0)
    c_naive = _evaluate(w.thb, px, st0, cfg, w, w.Fa, w.G, w.R, w.dropb, w.dn, w.ab, w.bb)
    if st.use_lobe:
        w.th[cfg.m] = _rescan_mom(w.th, px, st, cfg, w)
    cs, cvs = _lm_mom(w.th, w.a, w.b, px, st, cfg, w)
    if cs <= c_naive:
        return cs, cvs
    _copy(w.thb, w.th, M)
    _copy(w.ab, w.a, C)
    _copy(w.bb, w.b, C)
    _copy(w.dropb, w.drop, st.nss)
    return c_naive, False


@njit(cache=True, fastmath=_FM)
def _store(p, out, M, C, th, a, b, cost, conv, active, nfl):
    for j in range(M):
        out.theta[p, j] = th[j]
    for c in range(C):
        out.alpha[p, c] = a[c]
        out.beta[p, c] = b[c]
    out.cost[p] = cost
    out.converged[p] = conv
    out.active[p] = active
    out.n_shadow[p] = nfl


@njit(cache=True, fastmath=_FM)
def _fit_pixel(p, px, K, nss, n_flag, cfg, w, out_l, out_d):
    """Pixel ``p``'s lobe and / or diffuse fit from its prepared samples into the outputs."""
    C = px.y.shape[0]
    for fitk in range(2):
        use_lobe = fitk == 0
        if (use_lobe and not cfg.do_lobe) or (not use_lobe and not cfg.do_diffuse):
            continue
        keep_sh = n_flag <= (cfg.max_flag_l if use_lobe else cfg.max_flag_d)
        nfl, Syy = _shadow_weights(px, K, keep_sh, w)
        M = cfg.m + 1 if use_lobe else cfg.m
        nF = _n_features(cfg.m, use_lobe)
        st = Stage(use_lobe, False, 0, Syy, M, nF, cfg.iters_naive)
        cst, cv = _naive_stage(px, K, st, cfg, w)
        act = 0.0
        for k in range(K):
            act += px.wsh[k]
        act *= C
        if cfg.censor and nss > 0:
            st2 = Stage(use_lobe, True, nss, Syy, M, nF, cfg.iters_censored)
            cst, cv = _censored_stage(px, st2, cfg, w, cst, cv)
            for i in range(nss):
                if w.drop[i]:
                    act -= 1.0
        _store(p, out_l if use_lobe else out_d, M, C, w.th, w.a, w.b, cst, cv, act, nfl)


@njit(cache=True)
def _scratch(C, K, Kp, m, nseg):
    """Every buffer of ``_fit_range`` (one allocation per range of pixels)."""
    Ml = m + 1
    nF = 2 * m + 3
    CK = C * K
    px = Pixel(
        np.zeros((C, Kp)),
        np.zeros((C, Kp)),
        np.zeros(Kp),
        np.zeros(Kp),
        np.zeros(Kp),
        np.ones(Kp),  # padding: light and lobe vectors (0, 0, 1) at zero weight
        np.zeros(Kp),
        np.zeros(Kp),
        np.ones(Kp),
        np.zeros((C, K), dtype=np.bool_),
        np.zeros(K, dtype=np.bool_),
        np.zeros(CK, dtype=np.int64),
        np.zeros(CK, dtype=np.int64),
    )
    w = Scratch(
        np.zeros((nF, Kp)),
        np.zeros((nF, Kp)),
        np.zeros((nF, nF)),
        np.zeros((nF, nF)),
        np.zeros((C, nF)),
        np.zeros((C, nF)),
        np.zeros(C),
        np.zeros(C),
        np.zeros(Ml),
        np.zeros(Ml),
        np.zeros((Ml, Ml)),
        np.zeros((Ml, Ml)),
        np.zeros(Ml),
        np.zeros((nF, Ml)),
        np.zeros((nF, Ml)),
        np.zeros(nF),
        np.zeros((nF, nF)),
        np.zeros((5, Kp)),
        np.zeros(Kp, dtype=np.int64),
        np.zeros(CK, dtype=np.bool_),
        np.zeros(CK, dtype=np.bool_),
        np.zeros(CK, dtype=np.bool_),
        np.zeros(CK, dtype=np.bool_),
        np.zeros(1, dtype=np.int64),
        np.zeros(K),
        np.zeros(K),
        np.zeros(K, dtype=np.bool_),
        np.zeros(K, dtype=np.bool_),
        np.zeros(3),
        np.zeros((max(nseg, 1), 3)),
        np.zeros(Kp),
        np.zeros(Kp),
        np.zeros(Kp),
        np.zeros(Kp),
        np.zeros(C),
        np.zeros(C),
        np.zeros(Ml),
        np.zeros(Ml),
        np.zeros(Ml),
        np.zeros(Ml),
        np.zeros(Ml),
        np.zeros(C),
        np.zeros(C),
        np.zeros(C),
        np.zeros(C),
        np.zeros(C),
        np.zeros(C),
    )
    return px, w


@njit(cache=True, fastmath=_FM)
def _fit_range(p0, p1, data, cfg, out_l, out_d, nsat, n_iter):
    """Pixels ``p0 .. p1`` of ``fit_fused`` (its loop body, in a plain function)."""
    P, K, C = data.stack.shape
    # lights padded to a multiple of 16 with zero weight: the vectorised loops over lights
    # then have no scalar remainder
    Kp = ((K + 15) // 16) * 16
    px, w = _scratch(C, K, Kp, cfg.m, cfg.segment.shape[0])
    for p in range(p0, p1):
        ns, nss = _load_pixel(p, data, cfg, px, K)
        nsat[p] = ns
        n_flag = _prepare(px, K, cfg, w)
        w.cnt[0] = 0
        _fit_pixel(p, px, K, nss, n_flag, cfg, w, out_l, out_d)
        n_iter[p] = w.cnt[0]


def outputs(P: int, M: int, C: int) -> Fits:
    """Zeroed ``Fits`` of P pixels with M nonlinear parameters and C channels."""
    return Fits(
        np.zeros((P, M)),
        np.zeros((P, C)),
        np.zeros((P, C)),
        np.zeros(P),
        np.zeros(P, dtype=np.bool_),
        np.zeros(P),
        np.zeros(P, dtype=np.int32),
    )


@njit(cache=True, parallel=True)
def fit_fused(data, cfg, out_l, out_d, nsat, n_iter, order):
    """The whole fit of the paper family, one pixel per iteration, parallel over pixels.

    Reads ``data`` (stack and mask ``(P, K, C)``, lights ``(1|P, K, 3)``, view ``(1|P, 3)``) in
    the caller's layout and does, per pixel, what ``_kernel.fit_block`` does per block: lobe
    vectors, initial normal, cast shadows, candidate normals, coarse search, LM, second start,
    censored stage. With ``do_lobe`` and ``do_diffuse`` both set (``auto``) the two fits share
    the preparation.

    Writes the lobe fit ``out_l`` (theta (P, m+1)), the diffuse fit ``out_d`` (theta (P, m),
    beta 0; ``outputs``), the number of lights with a saturated channel per pixel ``nsat`` and
    the LM iterations spent ``n_iter`` (diagnostic).
    """
    P = data.stack.shape[0]
    # contiguous chunks (the inputs stream through the caches in order), visited in the
    # scrambled ``order``: numba's static schedule gives each thread a run of iterations, so
    # this spreads every thread over the whole tile and saturated regions do not pile up on one
    n_chunks = order.shape[0]
    for i in prange(n_chunks):
        ch = order[i]
        _fit_range(ch * P // n_chunks, (ch + 1) * P // n_chunks, data, cfg, out_l, out_d, nsat, n_iter)


# --------------------------------------------------------------------------------------------
# residuals of given parameters
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath=_FM)
def _residual_range(p0, p1, data, kd, ks, N, n, lobe_code, out):
    """Pixels ``p0 .. p1`` of ``residuals``."""
    P, K, C = data.stack.shape
    for p in range(p0, p1):
        q = p if data.L.shape[0] > 1 else 0
        qv = p if data.V.shape[0] > 1 else 0
        Nx, Ny, Nz = np.float64(N[p, 0]), np.float64(N[p, 1]), np.float64(N[p, 2])
        code = lobe_code[p]
        nn = max(np.float64(n[p]), 1e-3)
        for k in range(K):
            lx = np.float64(data.L[q, k, 0])
            ly = np.float64(data.L[q, k, 1])
            lz = np.float64(data.L[q, k, 2])
            d = max(Nx * lx + Ny * ly + Nz * lz, 0.0)
            s = 0.0
            if code != 0:
                xx, xy, xz = lx, ly, lz
                if code == 1:
                    hx, hy, hz = lx + data.V[qv, 0], ly + data.V[qv, 1], lz + data.V[qv, 2]
                    hn = np.sqrt(hx * hx + hy * hy + hz * hz)
                    xx, xy, xz = (hx / hn, hy / hn, hz / hn) if hn > 1e-6 else (0.0, 0.0, 1.0)
                h = Nx * xx + Ny * xy + Nz * xz
                s = np.exp(nn * np.log(h)) if h > 0.0 else 0.0
            for c in range(C):
                r = data.stack[p, k, c] - (kd[p, c] * d + ks[p, c] * s)
                out[p, k, c] = 0.0 if (data.sat[p, k, c] and r <= 0.0) else r


@njit(cache=True, parallel=True)
def residuals(data, kd, ks, N, n, lobe_code, out, order):
    """Censored residuals ``I - f(params)`` of the paper family into ``out`` (P, K, C) float32,
    in one pass over the samples (``models.paper.render`` builds several (P, K) temporaries):
    0 where a saturated sample is predicted at or above its value."""
    P = data.stack.shape[0]
    n_chunks = order.shape[0]
    for i in prange(n_chunks):
        ch = order[i]
        _residual_range(ch * P // n_chunks, (ch + 1) * P // n_chunks, data, kd, ks, N, n, lobe_code, out)


# --------------------------------------------------------------------------------------------
# linear baselines
# --------------------------------------------------------------------------------------------

_ptm_terms = njit(cache=True, inline="always", fastmath=_FM)(basis.ptm_terms)
_hsh_terms = njit(cache=True, inline="always", fastmath=_FM)(basis.hsh_terms)


@njit(cache=True, fastmath=_FM)
def _basis_rows(kind, L, p, K, B):
    """The basis (``paintlight.basis``) at pixel ``p``'s lights into ``B`` (K, M)."""
    for k in range(K):
        lx, ly, lz = np.float64(L[p, k, 0]), np.float64(L[p, k, 1]), np.float64(L[p, k, 2])
        if kind == 0:
            row = _ptm_terms(lx, ly, lz)
            for i in range(6):
                B[k, i] = row[i]
        else:
            row9 = _hsh_terms(lx, ly, lz)
            for i in range(kind * kind):
                B[k, i] = row9[i]


@njit(cache=True, fastmath=_FM)
def _normal_equations(B, stack, p, ridge, G, rhs):
    """``G = B^T B + (ridge tr + 1e-12) I`` (lower triangle) and ``rhs = B^T y_c`` of pixel p."""
    K, M = B.shape
    C = stack.shape[2]
    tr = 0.0
    for i in range(M):
        for j in range(i + 1):
            acc = 0.0
            for k in range(K):
                acc += B[k, i] * B[k, j]
            G[i, j] = acc
        tr += G[i, i]
        for c in range(C):
            acc = 0.0
            for k in range(K):
                acc += B[k, i] * stack[p, k, c]
            rhs[i, c] = acc
    rg = ridge * tr + 1e-12
    for i in range(M):
        G[i, i] += rg


@njit(cache=True, fastmath=_FM)
def _cholesky_solve(G, rhs, Lc):
    """Solve ``G x_c = rhs_c`` in place of ``rhs`` by Cholesky ``G = Lc Lc^T`` (lower)."""
    M, C = rhs.shape
    for i in range(M):
        for j in range(i + 1):
            acc = G[i, j]
            for l2 in range(j):
                acc -= Lc[i, l2] * Lc[j, l2]
            if i == j:
                Lc[i, i] = np.sqrt(acc) if acc > 1e-300 else 1e-150
            else:
                Lc[i, j] = acc / Lc[j, j]
    for c in range(C):
        for i in range(M):
            acc = rhs[i, c]
            for l2 in range(i):
                acc -= Lc[i, l2] * rhs[l2, c]
            rhs[i, c] = acc / Lc[i, i]
        for i in range(M - 1, -1, -1):
            acc = rhs[i, c]
            for l2 in range(i + 1, M):
                acc -= Lc[l2, i] * rhs[l2, c]
            rhs[i, c] = acc / Lc[i, i]


@njit(cache=True, fastmath=_FM)
def _linear_range(p0, p1, stack, L, kind, M, ridge, coef, rms):
    """Pixels ``p0 .. p1`` of ``fit_linear`` (a plain function: see ``_fit_range``)."""
    P, K, C = stack.shape
    B = np.zeros((K, M))
    G = np.zeros((M, M))
    Lc = np.zeros((M, M))
    rhs = np.zeros((M, C))
    for p in range(p0, p1):
        _basis_rows(kind, L, p, K, B)
        _normal_equations(B, stack, p, ridge, G, rhs)
        _cholesky_solve(G, rhs, Lc)
        ss = 0.0
        for k in range(K):
            for c in range(C):
                pr = 0.0
                for i in range(M):
                    pr += B[k, i] * rhs[i, c]
                r = stack[p, k, c] - pr
                ss += r * r
        rms[p] = np.sqrt(ss / (K * C))
        for i in range(M):
            for c in range(C):
                v = rhs[i, c]
                coef[p, i, c] = v if np.isfinite(v) else 0.0


@njit(cache=True, parallel=True)
def fit_linear(stack, L, kind, M, ridge, order):
    """Per-pixel least squares of a linear basis model with per-pixel lights ``L`` (P, K, 3).

    Per pixel: the basis ``B`` (K, M) (``kind`` 0 PTM, 2 or 3 the HSH order), the normal
    equations ``(B^T B + (ridge tr + 1e-12) I) x_c = B^T y_c`` for every channel at once, solved
    by Cholesky (the matrix is symmetric positive definite after the ridge), and the RMS
    residual. Returns ``coef`` (P, M, C) float64 and ``rms`` (P,)."""
    P, K, C = stack.shape
    coef = np.zeros((P, M, C))
    rms = np.zeros(P)
    n_chunks = order.shape[0]
    for i in prange(n_chunks):
        ch = order[i]
        _linear_range(ch * P // n_chunks, (ch + 1) * P // n_chunks, stack, L, kind, M, ridge, coef, rms)
    return coef, rms


def chunk_order(P: int) -> np.ndarray:
    """Chunks of at least 64 pixels (at most 4096 chunks) in a scrambled order for ``prange``:
    chunk ``i`` visited at position ``i * 0.618... mod 1`` (a low-discrepancy permutation)."""
    n = max(min(P // 64, 4096), 1)
    return np.argsort((np.arange(n) * 0.6180339887498949) % 1.0, kind="stable").astype(np.int64)


def threads() -> int:
    """Threads numba will use (``NUMBA_NUM_THREADS``)."""
    return int(numba.get_num_threads())
