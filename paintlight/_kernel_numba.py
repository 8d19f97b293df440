"""The numba engine of the paper family and of the linear baselines (private; ``paintlight._kernel``).

Importable only where numba is installed: ``paintlight._kernel.NUMBA`` is the one place that
imports it (and honours ``PAINTLIGHT_NUMBA=0``).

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
- the ``prange`` body is a plain function (``_fused_range``): numba compiles a ``prange`` body as
  a parallel gufunc, which vectorises this code much worse;
- the per-pixel code runs without numba's reference counting (``_PIXEL``): it allocates
  nothing, and the atomic increments and decrements on every array it was passed had been
  30 % of the fit's time;
- the step's products with the sparse parameter map ``T_c`` are sums of two scaled columns;
- the coarse search takes a node's lobe moments and its square's (the next node) in one pass;
- the LM step, the feature rows and the Gram matrix are compiled once for each rig and fit
  (``_step_mom_2l``, ``_rows_2l``, ``_gram_7``, ...): with the parameter and row counts
  constants their small loops unroll. In one process, tiles of the benchmark capture took
  14-16 us a pixel against 21-23 us with the counts as arguments (one thread, the same answers
  to rounding); with the residual pass on flat rows and the race's screen, 4 MP end-to-end runs
  took 40-49 s against 55-61 s (README, "What it costs").

Every function is compiled with ``cache=True`` (once per machine, not once per process).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numba import njit, prange

from paintlight import basis
from paintlight._kernel_params import KS_MAX

#: ln 2 split for the argument reduction of exp (Cody and Waite)
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10

#: the fields of ``fit_fused``'s configuration record ``cfg``, in order (``_fused_range`` and its
#: helpers index it by position: numba compiles a tuple's constant indices away)
CONFIG_FIELDS = (
    "half", "m", "ux", "uy", "do_lobe", "do_diffuse", "censor", "n_grid", "chain", "segment",
    "max_slope", "lo", "hi", "iters_naive", "iters_censored", "tol", "ptol", "mss", "mls", "n_split",
    "second", "fraction", "floor", "max_flag_l", "max_flag_d", "rank_lo", "rank_hi", "second_trial",
    "keep_floor2", "keep_dk",
)

# fast-math without the no-NaN / no-inf assumptions (the finiteness guards must stay)
_FM = {"reassoc", "contract", "arcp", "nsz", "afn"}
#: how the per-pixel code is compiled: cached, fast-math, and without numba's reference counting
#: (``_nrt=False``). None of it allocates, and with the runtime every array it was passed, or
#: unpacked from a tuple of buffers, cost an atomic increment and decrement per call: in a perf
#: profile of the paper fit, 30 % of its time sat on those two instructions. Division by zero
#: follows numpy (``inf``/``nan``, no exception check): every division here is guarded anyway.
_PIXEL = dict(cache=True, fastmath=_FM, _nrt=False, error_model="numpy")


class Data(NamedTuple):
    """The caller's samples and geometry, in its layout (``_kernel._numba_data``)."""

    stack: np.ndarray  # (P, K, C) float32
    sat: np.ndarray  # (P, K, C) bool
    L: np.ndarray  # (1|P, K, 3) float32
    V: np.ndarray  # (1|P, 3) float64



@njit(inline="always", **_PIXEL)
def _normal(th0, th1, m, ux, uy):
    if m == 1:
        a = th0 * ux
        b = th0 * uy
    else:
        a = th0
        b = th1
    inv = 1.0 / np.sqrt(1.0 + a * a + b * b)
    return a * inv, b * inv, inv, inv

@njit(inline="always", **_PIXEL)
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

@njit(inline="always", **_PIXEL)
def _nnls2(Sdd, Sds, Sss, Rd, Rs):
    a, b = _nnls2_free(Sdd, Sds, Sss, Rd, Rs)
    if b > KS_MAX:  # the same guard as the numpy engine
        b = KS_MAX
        a = max(Rd - KS_MAX * Sds, 0.0) / Sdd if Sdd > 0 else 0.0
    return a, b

@njit(**_PIXEL)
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

@njit(**_PIXEL)
def _clip(th, m, use_lobe, max_slope, lo, hi):
    for j in range(m):
        th[j] = min(max(th[j], -max_slope), max_slope)
    if use_lobe:
        th[m] = min(max(th[m], lo), hi)

@njit(**_PIXEL)
def _powlog(h, n, s, lh, ib, mb, eb):
    """``s = h^n`` and ``lh = log h`` (both 0 where ``h <= 0``) in loops the compiler vectorises.

    libm's scalar exp and log were most of an LM iteration. Here ``log`` splits ``h = m 2^e``
    with ``m`` in [sqrt(1/2), sqrt(2)) by bit operations and sums ``2 atanh((m-1)/(m+1))`` to
    ``f^21`` (|f| <= 0.172: error below 1e-16); ``exp`` reduces ``x = k ln 2 + r``, |r| <= ln2/2,
    and sums the Taylor series of ``e^r`` to ``r^13`` (error below 1e-16), times ``2^k`` built
    from bits. Measured against libm: relative error of ``s`` below 1e-13 for n up to 500.
    ``h`` below 1e-300 is treated as 1e-300 (``s`` underflows to 0 long before)."""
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
        p = p * f2 + 1.0 / 19.0
        p = p * f2 + 1.0 / 17.0
        p = p * f2 + 1.0 / 15.0
        p = p * f2 + 1.0 / 13.0
        p = p * f2 + 1.0 / 11.0
        p = p * f2 + 1.0 / 9.0
        p = p * f2 + 1.0 / 7.0
        p = p * f2 + 1.0 / 5.0
        p = p * f2 + 1.0 / 3.0
        p = p * f2 + 1.0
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

@njit(**_PIXEL)
def lobe(h, n, s, ds_dh, ds_dlogn, ib, mb, eb):
    """The lobe ``s = max(h, 0)^n`` of ``h = N.X`` and its derivatives, for every light at once.

    ``ds_dh = n s / h`` and ``ds_dlogn = n log(h) s`` (all 0 where ``h <= 0``); ``ib`` (int64),
    ``mb`` and ``eb`` are scratch of the same length (``_powlog``)."""
    _powlog(h, n, s, ds_dlogn, ib, mb, eb)
    for k in range(h.shape[0]):
        hk = h[k]
        sv = s[k]
        ds_dh[k] = n * sv / hk if hk > 0.0 else 0.0
        ds_dlogn[k] = n * ds_dlogn[k] * sv


@njit(**_PIXEL)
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


@njit(inline="always", **_PIXEL)
def _rows_any(th, m, ux, uy, use_lobe, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi):
    """Basis rows and derivatives into ``Fb`` (nF, K), the layout of ``_kernel.features``:
    d, [s], dd_j (m), [ds_j (m), ds/dlog n]."""
    K = Lx.shape[0]
    th1 = th[1] if m == 2 else 0.0
    Nx, Ny, Nz, inv = _normal(th[0], th1, m, ux, uy)
    nb = 2 if use_lobe else 1
    if m == 1:
        e0x, e0y = ux, uy
    else:
        e0x, e0y = 1.0, 0.0
    Ne0 = Nx * e0x + Ny * e0y
    Ne1 = Ny
    for k in range(K):
        c = Nx * Lx[k] + Ny * Ly[k] + Nz * Lz[k]
        lit = c > 0.0
        Fb[0, k] = c if lit else 0.0
        Fb[nb, k] = (Lx[k] * e0x + Ly[k] * e0y - c * Ne0) * inv if lit else 0.0
        if m == 2:
            Fb[nb + 1, k] = (Ly[k] - c * Ne1) * inv if lit else 0.0
    if use_lobe:
        n = np.exp(th[m])
        hb, sb, nsh, dln = wb[0], wb[2], wb[5], wb[1]
        for k in range(K):
            hb[k] = Nx * Xx[k] + Ny * Xy[k] + Nz * Xz[k]
        lobe(hb, n, sb, nsh, dln, wi, wb[3], wb[4])
        for k in range(K):
            hk = hb[k]
            Fb[1, k] = sb[k]
            Fb[nb + m, k] = nsh[k] * (Xx[k] * e0x + Xy[k] * e0y - hk * Ne0) * inv
            if m == 2:
                Fb[nb + m + 1, k] = nsh[k] * (Xy[k] - hk * Ne1) * inv
            Fb[nb + 2 * m, k] = dln[k]


# ``_rows_any`` for each rig and fit (``_rows``)


@njit(**_PIXEL)
def _rows_1d(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi):
    _rows_any(th, 1, ux, uy, False, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)


@njit(**_PIXEL)
def _rows_1l(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi):
    _rows_any(th, 1, ux, uy, True, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)


@njit(**_PIXEL)
def _rows_2d(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi):
    _rows_any(th, 2, ux, uy, False, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)


@njit(**_PIXEL)
def _rows_2l(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi):
    _rows_any(th, 2, ux, uy, True, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)


@njit(inline="always", **_PIXEL)
def _rows(th, m, ux, uy, use_lobe, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi):
    """``_rows_any`` in the copy compiled for the rig and fit."""
    if m == 2:
        if use_lobe:
            _rows_2l(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)
        else:
            _rows_2d(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)
    elif use_lobe:
        _rows_1l(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)
    else:
        _rows_1d(th, ux, uy, Lx, Ly, Lz, Xx, Xy, Xz, Fb, wb, wi)

@njit(inline="always", **_PIXEL)
def _gram_any(Fb, nF, wsh, wy, G, R, wrow):
    """``G = F diag(w) F^T`` (nF x nF) and ``R_c = F diag(w) y_c`` (C x nF); ``wrow`` is scratch
    of one row (each weighted row once: its products then cost one load and one multiply-add)."""
    C, K = wy.shape
    for i in range(nF):
        Fi = Fb[i]
        for k in range(K):
            wrow[k] = wsh[k] * Fi[k]
        for j in range(i, nF):
            Fj = Fb[j]
            acc = 0.0
            for k in range(K):
                acc += wrow[k] * Fj[k]
            G[i, j] = acc
            G[j, i] = acc
        for c in range(C):
            yc = wy[c]
            acc = 0.0
            for k in range(K):
                acc += yc[k] * Fi[k]
            R[c, i] = acc


# ``_gram_any`` with its row count a constant: the loops over rows unroll (``_gram``). One
# compiled copy a row count the fits use: 1, 2 (the censored stage's and re-scan's d, s rows;
# the arc rig's diffuse fit), 3 (dome, diffuse), 5 (arc, lobe), 7 (dome, lobe).


@njit(**_PIXEL)
def _gram_1(Fb, wsh, wy, G, R, wrow):
    _gram_any(Fb, 1, wsh, wy, G, R, wrow)


@njit(**_PIXEL)
def _gram_2(Fb, wsh, wy, G, R, wrow):
    _gram_any(Fb, 2, wsh, wy, G, R, wrow)


@njit(**_PIXEL)
def _gram_3(Fb, wsh, wy, G, R, wrow):
    _gram_any(Fb, 3, wsh, wy, G, R, wrow)


@njit(**_PIXEL)
def _gram_5(Fb, wsh, wy, G, R, wrow):
    _gram_any(Fb, 5, wsh, wy, G, R, wrow)


@njit(**_PIXEL)
def _gram_7(Fb, wsh, wy, G, R, wrow):
    _gram_any(Fb, 7, wsh, wy, G, R, wrow)


@njit(inline="always", **_PIXEL)
def _gram(Fb, nF, wsh, wy, G, R, wrow):
    """``_gram_any`` in the copy compiled for ``nF`` rows (the constant row count unrolls its
    loops over rows: 15 % of its time at 7 rows and 43 lights, measured alone)."""
    if nF == 7:
        _gram_7(Fb, wsh, wy, G, R, wrow)
    elif nF == 3:
        _gram_3(Fb, wsh, wy, G, R, wrow)
    elif nF == 5:
        _gram_5(Fb, wsh, wy, G, R, wrow)
    elif nF == 2:
        _gram_2(Fb, wsh, wy, G, R, wrow)
    elif nF == 1:
        _gram_1(Fb, wsh, wy, G, R, wrow)
    else:
        _gram_any(Fb, nF, wsh, wy, G, R, wrow)


@njit(**_PIXEL)
def _colours_mom(G, R, Syy, Fb, y, sc, sk, nss, drop, dnew, censor_on, use_lobe, alpha, beta):
    """Colours and cost of ``_colours`` from the shared moments ``G``, ``R`` (shadow weights)
    with the censored samples taken out by downdating.

    Only saturated samples can leave the active set, and there are few of them: channel c's
    moments are the shared ones minus the dropped samples' terms, the cost is the shared
    quadratic minus their squared residuals. ``drop`` (the active set in) and the same
    three passes as ``_colours``: solve on the current set, then re-test every saturated
    sample (censored when predicted at or above its value). Returns the cost; ``drop``
    holds the final set."""
    C = R.shape[0]
    passes = 3 if censor_on else 1
    cost = Syy
    for _ in range(passes):
        cost = Syy
        for c in range(C):
            Sdd = G[0, 0]
            Rd = R[c, 0]
            Sds = 0.0
            Sss = 0.0
            Rs = 0.0
            if use_lobe:
                Sds = G[0, 1]
                Sss = G[1, 1]
                Rs = R[c, 1]
            for i in range(nss):
                if drop[i] and sc[i] == c:
                    k = sk[i]
                    dk = Fb[0, k]
                    yv = y[c, k]
                    Sdd -= dk * dk
                    Rd -= yv * dk
                    if use_lobe:
                        sv = Fb[1, k]
                        Sds -= dk * sv
                        Sss -= sv * sv
                        Rs -= yv * sv
            if use_lobe:
                a, b = _nnls2(Sdd, Sds, Sss, Rd, Rs)
            else:
                a = max(Rd, 0.0) / Sdd if Sdd > 0 else 0.0
                b = 0.0
            alpha[c] = a
            beta[c] = b
            # the full (shadow-weighted) quadratic at these colours
            Sdd0 = G[0, 0]
            Rd0 = R[c, 0]
            q = a * a * Sdd0 - 2 * a * Rd0
            if use_lobe:
                q += 2 * a * b * G[0, 1] + b * b * G[1, 1] - 2 * b * R[c, 1]
            cost += q
        same = True
        for i in range(nss):
            c = sc[i]
            k = sk[i]
            r = y[c, k] - alpha[c] * Fb[0, k] - (beta[c] * Fb[1, k] if use_lobe else 0.0)
            dn = censor_on and r <= 0.0
            dnew[i] = dn
            if dn:
                cost -= r * r
            if dn != drop[i]:
                same = False
        for i in range(nss):
            drop[i] = dnew[i]
        if same:
            # the set is stable: a further pass would repeat this one exactly
            break
    return max(cost, 0.0)

@njit(inline="always", **_PIXEL)
def _step_mom_any(G, R, Fb, alpha, beta, M, use_lobe, lam, nss, out, S, GT, pix, buf, geo):
    """``_step`` from the moments: channel c's Gram matrix is the shared one downdated by
    the censored samples of c; the same Schur complement, damping and trust region.

    The Jacobian of channel c's prediction in ``theta`` is ``F^T T_c`` with a sparse ``T_c``:
    column ``j`` of it is ``alpha_c`` on the diffuse derivative row ``nb + j`` plus ``beta_c`` on
    the lobe derivative row ``nb + m + j`` (``log n``: ``beta_c`` on row ``nb + 2m`` only). So
    ``G T_c`` and ``T_c^T G T_c`` are sums of two scaled columns and entries of ``G``, not
    products with a mostly zero matrix; a channel with no censored sample uses ``G`` itself."""
    y, sc, sk = pix[0], pix[9], pix[10]
    drop, rr, Gc, S0, g0 = buf[0], buf[15], buf[16], buf[17], buf[18]
    m, mss, mls = geo[0], geo[8], geo[9]
    C = R.shape[0]
    nb = 2 if use_lobe else 1
    nF = nb + m + (m + 1 if use_lobe else 0)
    for i in range(M):
        out[i] = 0.0
        for j in range(M):
            S[i, j] = 0.0
    for c in range(C):
        a = alpha[c]
        bb = beta[c]
        for i in range(nF):
            rr[i] = R[c, i]
        n_drop = 0
        for i2 in range(nss):
            if drop[i2] and sc[i2] == c:
                n_drop += 1
        # channel c's moments: the shared ones, downdated by its censored samples
        Gm = G
        if n_drop > 0:
            Gm = Gc
            for i in range(nF):
                for j in range(nF):
                    Gc[i, j] = G[i, j]
            for i2 in range(nss):
                if drop[i2] and sc[i2] == c:
                    k = sk[i2]
                    yv = y[c, k]
                    for i in range(nF):
                        fi = Fb[i, k]
                        rr[i] -= yv * fi
                        for j in range(nF):
                            Gc[i, j] -= fi * Fb[j, k]
        # the residual moments, and GT = Gm T_c (nF x M): two scaled columns of Gm a parameter
        for i in range(nF):
            rr[i] -= a * Gm[0, i] + (bb * Gm[1, i] if use_lobe else 0.0)
            for j in range(m):
                v = a * Gm[i, nb + j]
                if use_lobe:
                    v += bb * Gm[i, nb + m + j]
                GT[i, j] = v
            if use_lobe:
                GT[i, m] = bb * Gm[i, nb + 2 * m]
        # out += T_c^T rr and S += T_c^T GT: parameter j's two rows of rr and GT
        tb = bb if use_lobe else 0.0
        for j in range(M):
            if j < m:
                ta, ia, ib = a, nb + j, nb + m + j
            else:
                ta, ia, ib = 0.0, 0, nb + 2 * m
            if not use_lobe:
                ib = ia
            out[j] += ta * rr[ia] + tb * rr[ib]
            for l2 in range(M):
                S[j, l2] += ta * GT[ia, l2] + tb * GT[ib, l2]
        rr0, rr1 = rr[0], rr[1]
        G00, G11, G01 = Gm[0, 0], Gm[1, 1], Gm[0, 1]
        fa = 1.0 if a > 0 else 0.0
        if use_lobe:
            fb = 1.0 if bb > 0 else 0.0
            a00 = G00 * fa + (1.0 - fa)
            a11 = G11 * fb + (1.0 - fb)
            a01 = G01 * fa * fb
            ridge = 1e-9 * (a00 + a11)
            a00 += ridge
            a11 += ridge
            det = a00 * a11 - a01 * a01
            if abs(det) < 1e-300:
                det = 1e-300
            i00 = a11 / det
            i11 = a00 / det
            i01 = -a01 / det
            e0 = rr0 * fa
            e1 = rr1 * fb
            for j in range(M):
                B0j = GT[0, j] * fa
                B1j = GT[1, j] * fb
                AiB0 = i00 * B0j + i01 * B1j
                AiB1 = i01 * B0j + i11 * B1j
                out[j] -= AiB0 * e0 + AiB1 * e1
                for l2 in range(M):
                    S[l2, j] -= GT[0, l2] * fa * AiB0 + GT[1, l2] * fb * AiB1
        else:
            a00 = G00 * fa + (1.0 - fa)
            if a00 < 1e-300:
                a00 = 1e-300
            e0 = rr0 * fa
            for j in range(M):
                AiB0 = GT[0, j] * fa / a00
                out[j] -= AiB0 * e0
                for l2 in range(M):
                    S[l2, j] -= GT[0, l2] * fa * AiB0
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
        lim = mls if (use_lobe and j == m) else mss
        scale = max(scale, abs(out[j]) / lim)
    pred = 0.0
    for j in range(M):
        out[j] = out[j] / scale
    # the Gauss-Newton model's cost reduction: 2 step.rhs - step^T S step
    for j in range(M):
        pred += 2.0 * out[j] * g0[j]
        for l2 in range(M):
            pred -= out[j] * S0[j, l2] * out[l2]
    return pred


# ``_step_mom_any`` for each rig (``m``: 1 arc, 2 dome) and fit (with or without the lobe), the
# sizes constants: its loops over parameters and feature rows unroll (``_step_mom``)


@njit(**_PIXEL)
def _step_mom_1d(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo):
    g1 = (1, geo[1], geo[2], geo[3], geo[4], geo[5], geo[6], geo[7], geo[8], geo[9])
    return _step_mom_any(G, R, Fb, alpha, beta, 1, False, lam, nss, out, S, GT, pix, buf, g1)


@njit(**_PIXEL)
def _step_mom_1l(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo):
    g1 = (1, geo[1], geo[2], geo[3], geo[4], geo[5], geo[6], geo[7], geo[8], geo[9])
    return _step_mom_any(G, R, Fb, alpha, beta, 2, True, lam, nss, out, S, GT, pix, buf, g1)


@njit(**_PIXEL)
def _step_mom_2d(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo):
    g2 = (2, geo[1], geo[2], geo[3], geo[4], geo[5], geo[6], geo[7], geo[8], geo[9])
    return _step_mom_any(G, R, Fb, alpha, beta, 2, False, lam, nss, out, S, GT, pix, buf, g2)


@njit(**_PIXEL)
def _step_mom_2l(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo):
    g2 = (2, geo[1], geo[2], geo[3], geo[4], geo[5], geo[6], geo[7], geo[8], geo[9])
    return _step_mom_any(G, R, Fb, alpha, beta, 3, True, lam, nss, out, S, GT, pix, buf, g2)


@njit(inline="always", **_PIXEL)
def _step_mom(G, R, Fb, alpha, beta, M, use_lobe, lam, nss, out, S, GT, pix, buf, geo):
    """``_step_mom_any`` in the copy compiled for the rig and fit (``M = m + use_lobe``): with
    the sizes constants it took 408 ns a step against 559 ns (dome, lobe; measured alone)."""
    if geo[0] == 2:
        if use_lobe:
            return _step_mom_2l(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo)
        return _step_mom_2d(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo)
    if use_lobe:
        return _step_mom_1l(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo)
    return _step_mom_1d(G, R, Fb, alpha, beta, lam, nss, out, S, GT, pix, buf, geo)

@njit(**_PIXEL)
def _lm_mom(th, alpha, beta, use_lobe, censor_on, iters, nss, Syy, px, buf, geo, goal):
    """``_lm`` on moments: per iteration one feature evaluation and one shadow-weighted Gram
    matrix (vectorised over lights); colours, cost and step are small algebra on it, the
    censored samples enter as downdates. The same iteration, acceptance and stopping rules.
    ``th``, ``alpha``, ``beta``, ``drop`` (the censored set) out; returns (cost, converged).
    ``Fa`` holds the features of the returned point. ``goal``: stop, not converged, before
    trying a step whose predicted cost is not below it (``inf``: never; the race of
    ``_naive_stage``)."""
    y, wsh, wy, Lx, Ly, Lz, Xx, Xy, Xz, sc, sk = px
    drop, dn, dtr, Fa, Fn, G, R, Gn, Rn, an, bn, thn_all, step_all, S_all, GT_all = buf[:15]
    rr, Gc, S0, g0, wb, wi, cnt = buf[15:]
    m, ux, uy, max_slope, lo, hi, tol, ptol, mss, mls = geo
    M = th.shape[0]
    thn, step, S, GT = thn_all[:M], step_all[:M], S_all[:M, :M], GT_all[:, :M]
    C = wy.shape[0]
    nb = 2 if use_lobe else 1
    nF = nb + m + (m + 1 if use_lobe else 0)
    _rows(th, m, ux, uy, use_lobe, Lx, Ly, Lz, Xx, Xy, Xz, Fa, wb, wi)
    _gram(Fa, nF, wsh, wy, G, R, wb[3])
    for i in range(nss):
        drop[i] = False
    cost = _colours_mom(G, R, Syy, Fa, y, sc, sk, nss, drop, dn, censor_on, use_lobe, alpha, beta)
    lam = 1e-3
    conv = False
    for _ in range(iters):
        cnt[0] += 1
        pred = _step_mom(G, R, Fa, alpha, beta, M, use_lobe, lam, nss, step, S, GT, px, buf, geo)
        if not censor_on and pred <= ptol * tol * cost + 1e-14:
            # the model predicts a change below the tolerance: converged, trial skipped
            # (naive stage only: under censoring the active set can change, the model not)
            conv = True
            break
        if cost - pred >= goal:
            # the Gauss-Newton model does not expect this step to reach the goal: not tried
            break
        moved = 0.0
        for j in range(M):
            thn[j] = th[j] + step[j]
        _clip(thn, m, use_lobe, max_slope, lo, hi)
        for j in range(M):
            moved = max(moved, abs(thn[j] - th[j]))
        _rows(thn, m, ux, uy, use_lobe, Lx, Ly, Lz, Xx, Xy, Xz, Fn, wb, wi)
        _gram(Fn, nF, wsh, wy, Gn, Rn, wb[3])
        for i in range(nss):
            dtr[i] = drop[i]
        cn = _colours_mom(Gn, Rn, Syy, Fn, y, sc, sk, nss, dtr, dn, censor_on, use_lobe, an, bn)
        acc = cn < cost
        small = abs(cost - cn) <= tol * cost + 1e-14 or moved < 1e-7
        if acc:
            lam = max(lam / 3.0, 1e-7)
            for j in range(M):
                th[j] = thn[j]
            for c in range(C):
                alpha[c] = an[c]
                beta[c] = bn[c]
            for i in range(nF):
                for j in range(nF):
                    G[i, j] = Gn[i, j]
                for c in range(C):
                    R[c, i] = Rn[c, i]
            for i in range(nF):
                for k in range(Fa.shape[1]):
                    Fa[i, k] = Fn[i, k]
            for i in range(nss):
                drop[i] = dtr[i]
            cost = cn
        else:
            lam = min(lam * 8.0, 1e8)
        if small or lam >= 1e8:
            conv = True
            break
    return cost, conv

@njit(**_PIXEL)
def _rescan_mom(th, Syy, nss, a, b, pix, buf, geo, grid):
    """Best ``log n`` on the grid at the normal of ``th`` under the censored loss (stage 2's
    re-scan); the lobe per node by the grid's chains (``Fr`` rows: d, s, h)."""
    y, wsh, wy, Lx, Ly, Lz, Xx, Xy, Xz, sc, sk = pix
    drop, dn, Fr, G, R = buf[0], buf[1], buf[4], buf[5], buf[6]
    m, ux, uy = geo[:3]
    n_grid, chain, lgrid = grid[0], grid[1], grid[3]
    K = Lx.shape[0]
    th1 = th[1] if m == 2 else 0.0
    Nx, Ny, Nz, inv = _normal(th[0], th1, m, ux, uy)
    for k in range(K):
        c = Nx * Lx[k] + Ny * Ly[k] + Nz * Lz[k]
        Fr[0, k] = c if c > 0.0 else 0.0
        hk = Nx * Xx[k] + Ny * Xy[k] + Nz * Xz[k]
        Fr[2, k] = hk if hk > 0.0 else 0.0
    bestc = np.inf
    bestn = th[m]
    for gi in range(n_grid.shape[0]):
        _chain_lobe(chain[gi], n_grid[gi], Fr[2], Fr[1])
        _gram(Fr, 2, wsh, wy, G, R, buf[19][3])
        for i in range(nss):
            drop[i] = False
        cc = _colours_mom(G, R, Syy, Fr, y, sc, sk, nss, drop, dn, True, True, a, b)
        if cc < bestc:
            bestc = cc
            bestn = lgrid[gi]
    return bestn

@njit(**_PIXEL)
def _lobe_moments(n_ng, n_grid, chain, h, s, wd, wsh, wy, mom):
    """The lobe moments of every n of the grid at one normal (RGB): ``mom[g]`` = (sum wd s,
    sum w s^2, sum wy_c s for c = 0, 1, 2) with ``s = h^n_g`` by the grid's chains. A node whose
    successor squares it shares its pass with that successor (the loads of the weights and
    observations, and the loop, once for both)."""
    K = h.shape[0]
    wy0, wy1, wy2 = wy[0], wy[1], wy[2]
    gi = 0
    while gi < n_ng:
        _chain_lobe(chain[gi], n_grid[gi], h, s)
        if gi + 1 < n_ng and chain[gi + 1] == 0:
            a0, a1, a2, a3, a4 = 0.0, 0.0, 0.0, 0.0, 0.0
            b0, b1, b2, b3, b4 = 0.0, 0.0, 0.0, 0.0, 0.0
            for k in range(K):
                sv = s[k]
                s2 = sv * sv
                a0 += wd[k] * sv
                a1 += wsh[k] * s2
                a2 += wy0[k] * sv
                a3 += wy1[k] * sv
                a4 += wy2[k] * sv
                b0 += wd[k] * s2
                b1 += wsh[k] * s2 * s2
                b2 += wy0[k] * s2
                b3 += wy1[k] * s2
                b4 += wy2[k] * s2
                s[k] = s2
            mom[gi, 0], mom[gi, 1], mom[gi, 2], mom[gi, 3], mom[gi, 4] = a0, a1, a2, a3, a4
            mom[gi + 1, 0], mom[gi + 1, 1], mom[gi + 1, 2] = b0, b1, b2
            mom[gi + 1, 3], mom[gi + 1, 4] = b3, b4
            gi += 2
        else:
            a0, a1, a2, a3, a4 = 0.0, 0.0, 0.0, 0.0, 0.0
            for k in range(K):
                sv = s[k]
                a0 += wd[k] * sv
                a1 += wsh[k] * sv * sv
                a2 += wy0[k] * sv
                a3 += wy1[k] * sv
                a4 += wy2[k] * sv
            mom[gi, 0], mom[gi, 1], mom[gi, 2], mom[gi, 3], mom[gi, 4] = a0, a1, a2, a3, a4
            gi += 1


@njit(inline="always", **_PIXEL)
def _theta_of_normal(Nx, Ny, Nz, m, ux, uy, max_slope, th):
    """The orientation parameters ``th[:m]`` of a normal (its slopes, clipped)."""
    sa = min(max(Nx / Nz, -max_slope), max_slope) if Nz > 1e-6 else 0.0
    sb = min(max(Ny / Nz, -max_slope), max_slope) if Nz > 1e-6 else 0.0
    if m == 1:
        th[0] = min(max(sa * ux + sb * uy, -max_slope), max_slope)
    else:
        th[0] = sa
        th[1] = sb


@njit(**_PIXEL)
def _grid_fast(cands, ncand, use_lobe, Syy, th, t0, t1, thb, tha, pix, geo, grid):
    """The coarse search of ``_grid`` without transcendental functions where the n grid allows.

    The lobe at the chain starts 1.5 and 2.25 is ``h sqrt(h)`` and ``h^2 sqrt(sqrt(h))``, the
    doubling steps square it (``s(2n) = s(n)^2``): the whole grid costs square roots and
    products only (a generic start falls back to ``exp(n log h)``). The diffuse sums and the
    weighted observations are shared by every ``n`` of a candidate normal."""
    y, wsh, wy, Lx, Ly, Lz, Xx, Xy, Xz = pix[:9]
    m, ux, uy, max_slope = geo[:4]
    n_grid, chain, n_split, lgrid, mom, d, s, h, wd, Rdc, Rsc = grid
    C, K = y.shape
    M = th.shape[0]
    bc0 = 1e300
    bc1 = 1e300
    n_ng = n_grid.shape[0] if use_lobe else 1
    for ci in range(ncand):
        _theta_of_normal(cands[ci, 0], cands[ci, 1], cands[ci, 2], m, ux, uy, max_slope, th)
        th1 = th[1] if m == 2 else 0.0
        Nx, Ny, Nz, inv = _normal(th[0], th1, m, ux, uy)
        Sdd = 0.0
        for k in range(K):
            c = Nx * Lx[k] + Ny * Ly[k] + Nz * Lz[k]
            dk = c if c > 0.0 else 0.0
            d[k] = dk
            wd[k] = wsh[k] * dk
            Sdd += wd[k] * dk
            if use_lobe:
                hk = Nx * Xx[k] + Ny * Xy[k] + Nz * Xz[k]
                h[k] = hk if hk > 0.0 else 0.0
        for c in range(C):
            acc = 0.0
            for k in range(K):
                acc += wy[c, k] * d[k]
            Rdc[c] = acc
        iSdd = 1.0 / Sdd if Sdd > 0 else 0.0
        if use_lobe and C == 3:
            _lobe_moments(n_ng, n_grid, chain, h, s, wd, wsh, wy, mom)
        for gi in range(n_ng):
            if use_lobe:
                th[m] = lgrid[gi]
                if C == 3:
                    Sds, Sss = mom[gi, 0], mom[gi, 1]
                    Rsc[0], Rsc[1], Rsc[2] = mom[gi, 2], mom[gi, 3], mom[gi, 4]
                else:
                    Sds = 0.0
                    Sss = 0.0
                    _chain_lobe(chain[gi], n_grid[gi], h, s)
                    for k in range(K):
                        Sds += wd[k] * s[k]
                        Sss += wsh[k] * s[k] * s[k]
                    for c in range(C):
                        acc = 0.0
                        for k in range(K):
                            acc += wy[c, k] * s[k]
                        Rsc[c] = acc
            tot = Syy
            if use_lobe:
                # the 2 x 2 matrix is shared by the channels: its inverses once per node
                det = Sdd * Sss - Sds * Sds
                okdet = det > 1e-9 * max(Sdd * Sss, 1e-300)
                idet = 1.0 / det if okdet else 0.0
                iSss = 1.0 / Sss if Sss > 0 else 0.0
            for c in range(C):
                Rd = Rdc[c]
                if use_lobe:
                    Rs = Rsc[c]
                    # _nnls2 with the shared reciprocals (same active-set enumeration)
                    a2 = (Sss * Rd - Sds * Rs) * idet
                    b2 = (Sdd * Rs - Sds * Rd) * idet
                    if okdet and a2 >= 0.0 and b2 >= 0.0:
                        aa, bv = a2, b2
                    else:
                        rd = max(Rd, 0.0)
                        rs = max(Rs, 0.0)
                        ad = rd * iSdd
                        bs = rs * iSss
                        aa, bv = (ad, 0.0) if -ad * rd <= -bs * rs else (0.0, bs)
                    if bv > KS_MAX:
                        bv = KS_MAX
                        aa = max(Rd - KS_MAX * Sds, 0.0) * iSdd
                    tot += aa * aa * Sdd + 2 * aa * bv * Sds + bv * bv * Sss - 2 * (aa * Rd + bv * Rs)
                else:
                    aa = max(Rd, 0.0) * iSdd
                    tot += aa * aa * Sdd - 2 * aa * Rd
            if use_lobe and n_grid[gi] > n_split:
                if tot < bc1:
                    bc1 = tot
                    for j in range(M):
                        t1[j] = th[j]
            elif tot < bc0:
                bc0 = tot
                for j in range(M):
                    t0[j] = th[j]
    if bc1 < bc0:
        for j in range(M):
            thb[j] = t1[j]
            tha[j] = t0[j]
        return bc1, bc0
    for j in range(M):
        thb[j] = t0[j]
        tha[j] = t1[j]
    return bc0, bc1

@njit(**_PIXEL)
def _prepare(y, K, satk, Lx, Ly, Lz, m, ux, uy, rank_lo, rank_hi, fraction, floor, g, gs, use, sh, N0):
    """Initial normal and cast shadows of one pixel (``initial_normals`` + ``detect_shadows``)
    on its first ``K`` lights (the buffers may be padded).

    Returns the number of flagged samples; ``sh`` holds the flags, ``N0`` the normal."""
    _initial_normal(y, K, satk, Lx, Ly, Lz, m, ux, uy, rank_lo, rank_hi, g, use, N0)
    return _cast_shadows(K, satk, Lx, Ly, Lz, fraction, floor, g, gs, use, sh, N0)


@njit(inline="always", **_PIXEL)
def _initial_normal(y, K, satk, Lx, Ly, Lz, m, ux, uy, rank_lo, rank_hi, g, use, N0):
    """``N0`` by unclamped Lambert least squares on the grey values ``g`` of the middle ranks
    (``rank_lo`` to ``rank_hi``), unsaturated; ``use`` flags the samples it used."""
    C = y.shape[0]
    for k in range(K):
        acc = 0.0
        for c in range(C):
            acc += y[c, k]
        g[k] = acc / C
    # the rank_lo-th and rank_hi-th order statistics (from 0): with a value's rank the number of
    # values below it, the q-th is the largest value of rank <= q (ties included). The count is
    # a branch-free loop the compiler vectorises; an insertion sort's data-dependent branches
    # cost more at a few dozen lights
    glo = -np.inf
    ghi = -np.inf
    for k in range(K):
        gk = g[k]
        r = 0
        for j in range(K):
            r += 1 if g[j] < gk else 0
        if r <= rank_lo and gk > glo:
            glo = gk
        if r <= rank_hi and gk > ghi:
            ghi = gk
    # unclamped Lambert by least squares on the middle ranks, unsaturated
    M00 = 0.0
    M01 = 0.0
    M02 = 0.0
    M11 = 0.0
    M12 = 0.0
    M22 = 0.0
    r0 = 0.0
    r1 = 0.0
    r2 = 0.0
    for k in range(K):
        u = g[k] >= glo and g[k] <= ghi and not satk[k]
        use[k] = u
        if not u:
            continue
        if m == 1:
            c0 = Lx[k] * ux + Ly[k] * uy
            c1 = Lz[k]
            M00 += c0 * c0
            M01 += c0 * c1
            M11 += c1 * c1
            r0 += g[k] * c0
            r1 += g[k] * c1
        else:
            M00 += Lx[k] * Lx[k]
            M01 += Lx[k] * Ly[k]
            M02 += Lx[k] * Lz[k]
            M11 += Ly[k] * Ly[k]
            M12 += Ly[k] * Lz[k]
            M22 += Lz[k] * Lz[k]
            r0 += g[k] * Lx[k]
            r1 += g[k] * Ly[k]
            r2 += g[k] * Lz[k]
    if m == 1:
        rg = 1e-9 * (M00 + M11) + 1e-30
        a00 = M00 + rg
        a11 = M11 + rg
        det = a00 * a11 - M01 * M01
        if det != 0.0:
            b0 = (a11 * r0 - M01 * r1) / det
            b1 = (a00 * r1 - M01 * r0) / det
        else:
            b0 = 0.0
            b1 = 0.0
        if not (np.isfinite(b0) and np.isfinite(b1)):
            b0 = 0.0
            b1 = 0.0
        nx = b0 * ux
        ny = b0 * uy
        nz = b1
    else:
        rg = 1e-9 * (M00 + M11 + M22) + 1e-30
        a00 = M00 + rg
        a11 = M11 + rg
        a22 = M22 + rg
        # Cramer's rule on the symmetric 3 x 3 system
        c00 = a11 * a22 - M12 * M12
        c01 = M02 * M12 - M01 * a22
        c02 = M01 * M12 - M02 * a11
        det = a00 * c00 + M01 * c01 + M02 * c02
        if det != 0.0:
            c11 = a00 * a22 - M02 * M02
            c12 = M01 * M02 - a00 * M12
            c22 = a00 * a11 - M01 * M01
            nx = (c00 * r0 + c01 * r1 + c02 * r2) / det
            ny = (c01 * r0 + c11 * r1 + c12 * r2) / det
            nz = (c02 * r0 + c12 * r1 + c22 * r2) / det
        else:
            nx = 0.0
            ny = 0.0
            nz = 0.0
        if not (np.isfinite(nx) and np.isfinite(ny) and np.isfinite(nz)):
            nx = 0.0
            ny = 0.0
            nz = 0.0
    if not nz > 1e-9:
        nx = 0.0
        ny = 0.0
        nz = 1.0
    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
    N0[0] = nx / nn
    N0[1] = ny / nn
    N0[2] = nz / nn


@njit(inline="always", **_PIXEL)
def _cast_shadows(K, satk, Lx, Ly, Lz, fraction, floor, g, gs, use, sh, N0):
    """Cast-shadow flags ``sh``: unsaturated samples much darker than the diffuse prediction
    of ``N0`` (albedo fitted on the ``use`` samples). Returns their number."""
    Sdd = 0.0
    Sdg = 0.0
    for k in range(K):
        dk = N0[0] * Lx[k] + N0[1] * Ly[k] + N0[2] * Lz[k]
        dk = dk if dk > 0.0 else 0.0
        gs[k] = dk
        if use[k]:
            Sdd += dk * dk
            Sdg += dk * g[k]
    alb = Sdg / Sdd if Sdd > 0.0 else 0.0
    n_sh = 0
    for k in range(K):
        pred = alb * gs[k]
        f = g[k] < fraction * pred and pred - g[k] > floor and not satk[k]
        sh[k] = f
        if f:
            n_sh += 1
    return n_sh

@njit(cache=True, fastmath=_FM)
def _scratch(K, Kp, C, m, nseg):
    """The buffers one ``_fused_range`` call shares between its pixels, grouped as its helpers
    take them: ``pix`` (the pixel's samples, weights and geometry), ``buf`` (LM scratch),
    ``grid`` arrays (the coarse search), ``fit`` (prepare, start and colour vectors). The helpers
    unpack them by position (the names here are the ones they use)."""
    Ml = m + 1
    nFx = 2 * m + 3
    # lights padded to a multiple of 16 with zero weight: the vectorised loops over
    # lights then have no scalar remainder (43 lights would leave 11 of 43 scalar)
    Lx = np.zeros(Kp)
    Ly = np.zeros(Kp)
    Lz = np.zeros(Kp)
    Xx = np.zeros(Kp)
    Xy = np.zeros(Kp)
    Xz = np.zeros(Kp)
    for k in range(K, Kp):
        Lz[k] = 1.0
        Xz[k] = 1.0
    sc = np.zeros(C * K, dtype=np.int64)
    sk = np.zeros(C * K, dtype=np.int64)
    y = np.zeros((C, Kp))
    wsh = np.zeros(Kp)
    wy = np.zeros((C, Kp))
    pix = (y, wsh, wy, Lx, Ly, Lz, Xx, Xy, Xz, sc, sk)
    # LM: censored-set flags, features and moments at the current and the trial point, colours
    # and parameters of the trial, the step's small matrices, lobe scratch, iteration counter
    drop = np.zeros(C * K, dtype=np.bool_)
    dn = np.zeros(C * K, dtype=np.bool_)
    dtr = np.zeros(C * K, dtype=np.bool_)
    Fa = np.zeros((nFx, Kp))
    Fn = np.zeros((nFx, Kp))
    G = np.zeros((nFx, nFx))
    R = np.zeros((C, nFx))
    Gn = np.zeros((nFx, nFx))
    Rn = np.zeros((C, nFx))
    an = np.zeros(C)
    bn = np.zeros(C)
    thn = np.zeros(Ml)
    step = np.zeros(Ml)
    S = np.zeros((Ml, Ml))
    GT = np.zeros((nFx, Ml))
    rr = np.zeros(nFx)
    Gc = np.zeros((nFx, nFx))
    S0 = np.zeros((Ml, Ml))
    g0 = np.zeros(Ml)
    wb = np.zeros((6, Kp))
    wi = np.zeros(Kp, dtype=np.int64)
    cnt = np.zeros(1, dtype=np.int64)
    buf = (drop, dn, dtr, Fa, Fn, G, R, Gn, Rn, an, bn, thn, step, S, GT, rr, Gc, S0, g0, wb, wi, cnt)
    # coarse search: diffuse row, lobe row, clamped N.X, shadow-weighted diffuse row, sums
    d = np.zeros(Kp)
    s = np.zeros(Kp)
    h = np.zeros(Kp)
    wd = np.zeros(Kp)
    Rdc = np.zeros(C)
    Rsc = np.zeros(C)
    grid = (d, s, h, wd, Rdc, Rsc)
    # one fit: saturation flags, grey values and their diffuse prediction (``_cast_shadows``), PS
    # and shadow flags, N0, candidate normals; theta (result, best node, other region's node,
    # region bests); colours (result, naive answer, second start); the naive answer's censored set
    sb = np.zeros((C, K), dtype=np.bool_)
    satk = np.zeros(K, dtype=np.bool_)
    g = np.zeros(K)
    gs = np.zeros(K)
    use = np.zeros(K, dtype=np.bool_)
    sh = np.zeros(K, dtype=np.bool_)
    N0 = np.zeros(3)
    cands = np.zeros((max(nseg, 1), 3))
    th = np.zeros(Ml)
    thb = np.zeros(Ml)
    th2 = np.zeros(Ml)
    t0 = np.zeros(Ml)
    t1 = np.zeros(Ml)
    a = np.zeros(C)
    b = np.zeros(C)
    ab = np.zeros(C)
    bbv = np.zeros(C)
    a2 = np.zeros(C)
    b2 = np.zeros(C)
    dropb = np.zeros(C * K, dtype=np.bool_)
    fit = (sb, satk, g, gs, use, sh, N0, cands, th, thb, th2, t0, t1, a, b, ab, bbv, a2, b2, dropb)
    return pix, buf, grid, fit


# The per-pixel stages below are inlined into ``_fused_range`` (numba IR inlining): as separate
# calls, passing them their buffers per pixel cost the paper fit measurably (bench.kernel).


@njit(inline="always", **_PIXEL)
def _load_lights(q, qv, Lall, Vall, half, pix):
    """Light vectors ``Lall[q]`` and lobe vectors (half vectors with the view ``Vall[qv]``, or the
    lights) into ``pix``, in float64."""
    Lx, Ly, Lz, Xx, Xy, Xz = pix[3:9]
    for k in range(Lall.shape[1]):
        lx = np.float64(Lall[q, k, 0])
        ly = np.float64(Lall[q, k, 1])
        lz = np.float64(Lall[q, k, 2])
        Lx[k] = lx
        Ly[k] = ly
        Lz[k] = lz
        if half:
            hx = lx + Vall[qv, 0]
            hy = ly + Vall[qv, 1]
            hz = lz + Vall[qv, 2]
            hn = np.sqrt(hx * hx + hy * hy + hz * hz)
            if hn > 1e-6:
                Xx[k] = hx / hn
                Xy[k] = hy / hn
                Xz[k] = hz / hn
            else:  # L = -V: no half vector (see paper.lobe_vectors)
                Xx[k] = 0.0
                Xy[k] = 0.0
                Xz[k] = 1.0
        else:
            Xx[k] = lx
            Xy[k] = ly
            Xz[k] = lz


@njit(inline="always", **_PIXEL)
def _load_samples(p, stack, satm, pix, sb, satk):
    """Pixel ``p``'s samples into ``pix`` (float64, lights padded) and its saturation flags into
    ``sb`` (C, K) and ``satk`` (K, any channel). Returns the number of lights with a saturated
    channel and the number ``nss`` of saturated samples, listed in ``pix``'s ``sc``, ``sk``
    (channel, light): the only samples the censoring can take out."""
    y, sc, sk = pix[0], pix[9], pix[10]
    K, C = stack.shape[1], stack.shape[2]
    # flat rows (``_residual_pixel``: indexed as (K, C), such loops stay scalar)
    yp, sp = stack[p].reshape(-1), satm[p].reshape(-1)
    ns = 0
    for k in range(K):
        anys = False
        for c in range(C):
            y[c, k] = yp[k * C + c]
            sv = sp[k * C + c]
            sb[c, k] = sv
            anys = anys or sv
        satk[k] = anys
        if anys:
            ns += 1
    nss = 0
    if ns > 0:
        for k in range(K):
            for c in range(C):
                if sb[c, k]:
                    sc[nss] = c
                    sk[nss] = k
                    nss += 1
    return ns, nss


@njit(inline="always", **_PIXEL)
def _shadow_weights(K, sh, keep, pix):
    """Shadow weights ``wsh`` (0 on the kept cast-shadow flags), ``wy = wsh y``; returns the
    number of weighted-out samples and ``Syy = sum wsh y^2``."""
    y, wsh, wy = pix[0], pix[1], pix[2]
    nfl = 0
    for k in range(K):
        if keep and sh[k]:
            wsh[k] = 0.0
            nfl += 1
        else:
            wsh[k] = 1.0
    Syy = 0.0
    for c in range(y.shape[0]):
        for k in range(K):
            wy[c, k] = wsh[k] * y[c, k]
            Syy += wy[c, k] * y[c, k]
    return nfl, Syy


@njit(inline="always", **_PIXEL)
def _lobe_candidates(K, N0, segment, pix, cands):
    """The coarse search's candidate normals: ``segment`` points from ``N0`` towards the peak
    normal (the lobe's peak on the brightest unshadowed sample). Returns their number."""
    y, wsh, Xx, Xy, Xz = pix[0], pix[1], pix[6], pix[7], pix[8]
    kmax = 0
    gmax = -1e300
    for k in range(K):
        acc = 0.0
        for c in range(y.shape[0]):
            acc += y[c, k] * wsh[k]
        if acc > gmax:
            gmax = acc
            kmax = k
    px = Xx[kmax]
    py = Xy[kmax]
    pz = Xz[kmax]
    pn = max(np.sqrt(px * px + py * py + pz * pz), 1e-12)
    px /= pn
    py /= pn
    pz /= pn
    for i in range(segment.shape[0]):
        f = segment[i]
        cx = (1.0 - f) * N0[0] + f * px
        cy = (1.0 - f) * N0[1] + f * py
        cz = (1.0 - f) * N0[2] + f * pz
        cn = max(np.sqrt(cx * cx + cy * cy + cz * cz), 1e-12)
        cands[i, 0] = cx / cn
        cands[i, 1] = cy / cn
        cands[i, 2] = cz / cn
    return segment.shape[0]


@njit(inline="always", **_PIXEL)
def _naive_stage(use_lobe, ncand, Syy, cands, cfg, fit, pix, buf, geo, grid, goal):
    """Stage 1 of one fit: coarse search, LM, and the second start from the best node of the
    other shininess region where that node is competitive (a race: ``second_trial`` steps, then
    on only where it is ahead). ``goal``: LM stops before a step not predicted to reach it
    (``lobe_goal``; ``inf``: never). ``th``, ``a``, ``b`` out (the start vectors of ``fit``);
    returns (cost, converged)."""
    m, max_slope, lo, hi = cfg[1], cfg[10], cfg[11], cfg[12]
    iters, second, trial = cfg[13], cfg[20], min(cfg[27], cfg[13])
    th, thb, th2, t0, t1, a, b = fit[8:15]
    a2, b2 = fit[17], fit[18]
    M = m + 1 if use_lobe else m
    thv = th[:M]
    th2v = th2[:M]
    if use_lobe:
        _, alt = _grid_fast(cands, ncand, use_lobe, Syy, thv, t0[:M], t1[:M], thb[:M], th2v, pix, geo, grid)
        for j in range(M):
            thv[j] = thb[j]
    else:
        # one candidate normal and no n: the coarse search's only node, without its cost
        _theta_of_normal(cands[0, 0], cands[0, 1], cands[0, 2], m, geo[1], geo[2], max_slope, thv)
        alt = np.inf
    _clip(thv, m, use_lobe, max_slope, lo, hi)
    cst, cv = _lm_mom(thv, a, b, use_lobe, False, iters, 0, Syy, pix, buf, geo, goal)
    if use_lobe and alt < second * cst:
        _clip(th2v, m, use_lobe, max_slope, lo, hi)
        # a race: ``trial`` steps, then to convergence only where it is already ahead; a
        # step the model does not expect to get ahead is not tried (a race only: with
        # ``trial`` at the iteration limit the second start runs to convergence)
        race = min(cst, goal) if trial < iters else goal
        c2, cv2 = _lm_mom(th2v, a2, b2, use_lobe, False, trial, 0, Syy, pix, buf, geo, race)
        if trial < iters and c2 < cst and not cv2:
            c2, cv2 = _lm_mom(th2v, a2, b2, use_lobe, False, iters - trial, 0, Syy, pix, buf, geo, goal)
        if c2 < cst:
            cst, cv = c2, cv2
            for j in range(M):
                thv[j] = th2v[j]
            for c in range(a.shape[0]):
                a[c] = a2[c]
                b[c] = b2[c]
    return cst, cv


@njit(inline="always", **_PIXEL)
def _keep_threshold(rss_diffuse, n, floor2, dk):
    """``select.keep_threshold`` of one pixel: the lobe cost below which the BIC keeps it."""
    nf = n * floor2
    return (max(rss_diffuse, 0.0) + nf) * np.exp(-dk * np.log(n) / n) - nf


@njit(inline="always", **_PIXEL)
def _censored_stage(use_lobe, nss, Syy, cst, cv, cfg, fit, pix, buf, geo, grid):
    """Stage 2 of one fit on a pixel with saturated samples: the censored cost of the naive
    answer, a re-scan of ``n`` under censoring (lobe fits), LM under censoring, and the better
    of the two answers. Updates ``th``, ``a``, ``b`` and the censored set; returns
    (cost, converged)."""
    m, ux, uy, iters = cfg[1], cfg[2], cfg[3], cfg[14]
    y, wsh, wy, Lx, Ly, Lz, Xx, Xy, Xz, sc, sk = pix
    drop, dn, Fa, G, R, wb, wi = buf[0], buf[1], buf[3], buf[5], buf[6], buf[19], buf[20]
    th, thb, a, b, ab, bbv, dropb = fit[8], fit[9], fit[13], fit[14], fit[15], fit[16], fit[19]
    M = m + 1 if use_lobe else m
    thv = th[:M]
    thbv = thb[:M]
    for j in range(M):
        thbv[j] = thv[j]
    _rows(thbv, m, ux, uy, use_lobe, Lx, Ly, Lz, Xx, Xy, Xz, Fa, wb, wi)
    _gram(Fa, 2 if use_lobe else 1, wsh, wy, G, R, wb[3])
    for i in range(nss):
        dropb[i] = False
    c_naive = _colours_mom(G, R, Syy, Fa, y, sc, sk, nss, dropb, dn, True, use_lobe, ab, bbv)
    if use_lobe:
        thv[m] = _rescan_mom(thv, Syy, nss, a, b, pix, buf, geo, grid)
    cs, cvs = _lm_mom(thv, a, b, use_lobe, True, iters, nss, Syy, pix, buf, geo, np.inf)
    if cs <= c_naive:
        return cs, cvs
    for j in range(M):
        thv[j] = thbv[j]
    for c in range(a.shape[0]):
        a[c] = ab[c]
        b[c] = bbv[c]
    for i in range(nss):
        drop[i] = dropb[i]
    return c_naive, False


@njit(inline="always", **_PIXEL)
def _store_fit(p, use_lobe, M, cst, cv, act, nfl, fit, outs):
    """One fit's answer of pixel ``p`` into the lobe (``use_lobe``) or diffuse outputs."""
    th, a, b = fit[8], fit[13], fit[14]
    (th_l, al, bl, cl, vl, actl, th_d, ad, cd, vd, actd, nsh_l, nsh_d) = outs[:13]
    for j in range(M):
        if use_lobe:
            th_l[p, j] = th[j]
        else:
            th_d[p, j] = th[j]
    for c in range(a.shape[0]):
        if use_lobe:
            al[p, c] = a[c]
            bl[p, c] = b[c]
        else:
            ad[p, c] = a[c]
    if use_lobe:
        cl[p] = cst
        vl[p] = cv
        actl[p] = act
        nsh_l[p] = nfl
    else:
        cd[p] = cst
        vd[p] = cv
        actd[p] = act
        nsh_d[p] = nfl


@njit(cache=True, fastmath=_FM)
def _fused_range(p0, p1, stack, satm, Lall, Vall, cfg, outs, dims):
    """Pixels ``p0 .. p1`` of ``fit_fused`` (its loop body, in a plain function: numba
    compiles a ``prange`` body as a parallel gufunc, which vectorises this code much worse).
    Allocates the range's buffers (the one place with numba's runtime) and fits its pixels."""
    P, K, C, Ml, per_L, per_V, nseg, Kp = dims
    pix, buf, grid_arrays, fit = _scratch(K, Kp, C, cfg[1], nseg)
    lgrid = np.log(cfg[7])
    mom = np.zeros((lgrid.shape[0], 5))
    _fused_pixels(p0, p1, stack, satm, Lall, Vall, cfg, outs, dims, pix, buf, lgrid, mom, grid_arrays, fit)


@njit(**_PIXEL)
def _fused_pixels(p0, p1, stack, satm, Lall, Vall, cfg, outs, dims, pix, buf, lgrid, mom, grid_arrays, fit):
    """The fits of pixels ``p0 .. p1`` in the buffers of ``_scratch`` (``lgrid``: log of the n
    grid; ``mom``: the coarse search's lobe moments, one row a node)."""
    half, m, ux, uy, do_lobe, do_diffuse, censor, n_grid, chain, segment, max_slope, lo, hi = cfg[:13]
    tol, ptol, mss, mls, n_split = cfg[15:20]
    fraction, floor, max_flag_l, max_flag_d, rank_lo, rank_hi = cfg[21:27]
    keep_floor2, keep_dk = cfg[28], cfg[29]
    cost_d = outs[8]
    nsat, n_iter, peak = outs[13], outs[14], outs[15]
    P, K, C, Ml, per_L, per_V, nseg, Kp = dims
    y, Lx, Ly, Lz, drop, cnt = pix[0], pix[3], pix[4], pix[5], buf[0], buf[21]
    sb, satk, g, gs, use, sh, N0, cands = fit[:8]
    geo = (m, ux, uy, max_slope, lo, hi, tol, ptol, mss, mls)
    grid = (n_grid, chain, n_split, lgrid, mom) + grid_arrays
    if not (per_L or per_V):
        # one set of lights and one view for every pixel: their vectors once per range
        _load_lights(0, 0, Lall, Vall, half, pix)
    for p in range(p0, p1):
        if per_L or per_V:
            _load_lights(p if per_L else 0, p if per_V else 0, Lall, Vall, half, pix)
        ns, nss = _load_samples(p, stack, satm, pix, sb, satk)
        nsat[p] = ns
        for c in range(C):
            top = y[c, 0]
            for k in range(1, K):
                top = max(top, y[c, k])
            peak[p, c] = top
        n_flag = _prepare(
            y, K, satk, Lx, Ly, Lz, m, ux, uy, rank_lo, rank_hi, fraction, floor, g, gs, use, sh, N0
        )
        cnt[0] = 0
        # the diffuse fit first: with ``keep_floor2 >= 0`` (``lobe_goal``) the lobe's LM aims at
        # the cost the BIC would keep it at, which the diffuse cost sets
        for use_lobe in (False, True):
            if not (do_lobe if use_lobe else do_diffuse):
                continue
            nfl, Syy = _shadow_weights(K, sh, n_flag <= (max_flag_l if use_lobe else max_flag_d), pix)
            goal = np.inf
            if use_lobe:
                ncand = _lobe_candidates(K, N0, segment, pix, cands)
                if keep_floor2 >= 0.0 and do_diffuse and not (censor and ns > 0):
                    goal = _keep_threshold(cost_d[p], float(max(C * (K - nfl), 1)), keep_floor2, keep_dk)
            else:
                cands[0, 0] = N0[0]
                cands[0, 1] = N0[1]
                cands[0, 2] = N0[2]
                ncand = 1
            cst, cv = _naive_stage(use_lobe, ncand, Syy, cands, cfg, fit, pix, buf, geo, grid, goal)
            act = C * (K - nfl)
            if censor and ns > 0:
                cst, cv = _censored_stage(use_lobe, nss, Syy, cst, cv, cfg, fit, pix, buf, geo, grid)
                for i in range(nss):
                    if drop[i]:
                        act -= 1
            _store_fit(p, use_lobe, m + 1 if use_lobe else m, cst, cv, float(act), nfl, fit, outs)
        n_iter[p] = cnt[0]


@njit(cache=True, parallel=True)
def fit_fused(stack, satm, Lall, Vall, cfg, order):
    """The whole fit of the paper family, one pixel per iteration, parallel over pixels.

    Reads the stack ``(P, K, C)``, the mask ``(P, K, C)``, lights ``(1|P, K, 3)`` and view
    ``(1|P, 3)`` in the caller's layout (no transposed copies), with the settings ``cfg``
    (``CONFIG_FIELDS``) and the chunk ``order`` (``chunk_order``), and does, per pixel and without
    temporaries, what ``_kernel.fit_block`` does per block: lobe vectors, initial normal,
    cast shadows, candidate normals, coarse search, LM, second start, censored stage. With
    ``do_lobe`` and ``do_diffuse`` both set (``auto``) the two fits share the preparation.

    Returns lobe fit ``(theta (P, m+1), alpha, beta (P, C), cost, converged, active)``, the
    same for the diffuse fit (``theta (P, m)``, ``beta`` 0), shadow counts of each fit, the
    number of lights with a saturated channel, the LM iterations spent (diagnostic), and each
    pixel's brightest sample per channel ``(P, C)`` float32 (``stack.max(axis=1)``, taken in the
    pass that reads the samples anyway; a strided reduction cost 5 % of the fit).
    """
    P, K, C = stack.shape
    m, do_lobe, do_diffuse, segment = cfg[1], cfg[4], cfg[5], cfg[9]
    Ml = m + 1
    Pl = P if do_lobe else 0
    Pd = P if do_diffuse else 0
    th_l = np.zeros((Pl, Ml))
    al = np.zeros((Pl, C))
    bl = np.zeros((Pl, C))
    cl = np.zeros(Pl)
    vl = np.zeros(Pl, dtype=np.bool_)
    actl = np.zeros(Pl)
    th_d = np.zeros((Pd, m))
    ad = np.zeros((Pd, C))
    cd = np.zeros(Pd)
    vd = np.zeros(Pd, dtype=np.bool_)
    actd = np.zeros(Pd)
    nsh_l = np.zeros(P, dtype=np.int32)
    nsh_d = np.zeros(P, dtype=np.int32)
    nsat = np.zeros(P, dtype=np.int32)
    n_iter = np.zeros(P, dtype=np.int32)
    peak = np.zeros((P, C), dtype=np.float32)
    per_L = Lall.shape[0] > 1
    per_V = Vall.shape[0] > 1
    nseg = segment.shape[0]
    # contiguous chunks (the inputs stream through the caches in order), visited in the
    # scrambled ``order``: numba's static schedule gives each thread a run of iterations, so
    # this spreads every thread over the whole tile and saturated regions do not pile up on one
    n_chunks = order.shape[0]
    Kp = ((K + 15) // 16) * 16
    outs = (
        th_l, al, bl, cl, vl, actl, th_d, ad, cd, vd, actd, nsh_l, nsh_d, nsat, n_iter, peak,
    )
    dims = (P, K, C, Ml, per_L, per_V, nseg, Kp)
    for i in prange(n_chunks):
        ch = order[i]
        _fused_range(ch * P // n_chunks, (ch + 1) * P // n_chunks, stack, satm, Lall, Vall, cfg, outs, dims)
    return th_l, al, bl, cl, vl, actl, th_d, ad, cd, vd, actd, nsh_l, nsh_d, nsat, n_iter, peak


# --------------------------------------------------------------------------------------------
# residuals of given parameters
# --------------------------------------------------------------------------------------------


@njit(**_PIXEL)
def _residual_pixel(p, stack, sat, kd, ks, N, n, code, vec, d, h, s, lh, ib, mb, eb, out):
    """Pixel ``p`` of ``residuals``: ``vec`` holds its light and half vectors (``_load_lights``),
    the rest is scratch of one light each. The lobe comes from ``_powlog`` as in the fit."""
    K, C = stack.shape[1], stack.shape[2]
    Lx, Ly, Lz, Hx, Hy, Hz = vec[3:9]
    Nx, Ny, Nz = np.float64(N[p, 0]), np.float64(N[p, 1]), np.float64(N[p, 2])
    for k in range(K):
        d[k] = max(Nx * Lx[k] + Ny * Ly[k] + Nz * Lz[k], 0.0)
    if code == 0:
        for k in range(K):
            s[k] = 0.0
    else:
        # half-vector lobe (code 1) or the light itself (``nl``)
        Xx, Xy, Xz = (Hx, Hy, Hz) if code == 1 else (Lx, Ly, Lz)
        for k in range(K):
            h[k] = Nx * Xx[k] + Ny * Xy[k] + Nz * Xz[k]
        _powlog(h, max(np.float64(n[p]), 1e-3), s, lh, ib, mb, eb)
    # the pixel's samples as flat (K C) rows: indexed as (K, C) views, the loop below ran 3 to 4
    # times slower (the compiler kept it scalar)
    y, sp, o = stack[p].reshape(-1), sat[p].reshape(-1), out[p].reshape(-1)
    if C == 3:
        # the colours as scalars, loaded once (the compiler cannot tell that the float32 output
        # does not overwrite them), the channels unrolled
        kd0, kd1, kd2 = kd[p, 0], kd[p, 1], kd[p, 2]
        ks0, ks1, ks2 = ks[p, 0], ks[p, 1], ks[p, 2]
        for k in range(K):
            dk, sk = d[k], s[k]
            j = 3 * k
            r0 = y[j] - (kd0 * dk + ks0 * sk)
            r1 = y[j + 1] - (kd1 * dk + ks1 * sk)
            r2 = y[j + 2] - (kd2 * dk + ks2 * sk)
            o[j] = 0.0 if (sp[j] and r0 <= 0.0) else r0
            o[j + 1] = 0.0 if (sp[j + 1] and r1 <= 0.0) else r1
            o[j + 2] = 0.0 if (sp[j + 2] and r2 <= 0.0) else r2
        return
    for k in range(K):
        dk, sk = d[k], s[k]
        for c in range(C):
            j = k * C + c
            r = y[j] - (kd[p, c] * dk + ks[p, c] * sk)
            o[j] = 0.0 if (sp[j] and r <= 0.0) else r


@njit(cache=True, fastmath=_FM)
def _residual_range(p0, p1, data, kd, ks, N, n, lobe_code, out):
    """Pixels ``p0 .. p1`` of ``residuals``: the scratch of the range, its lights once when every
    pixel shares them."""
    K = data.stack.shape[1]
    per_pixel = data.L.shape[0] > 1 or data.V.shape[0] > 1
    # ``_load_lights`` fills entries 3-8 of a fit's pixel buffers (the lights, then the half
    # vectors): the first three are not used here
    unused = np.zeros(1)
    vec = (unused, unused, unused, np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K),
           np.zeros(K))
    d, h, s, lh = np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K)
    ib = np.zeros(K, dtype=np.int64)
    mb = np.zeros(K)
    eb = np.zeros(K)
    if not per_pixel:
        _load_lights(0, 0, data.L, data.V, True, vec)
    for p in range(p0, p1):
        if per_pixel:
            _load_lights(p if data.L.shape[0] > 1 else 0, p if data.V.shape[0] > 1 else 0, data.L, data.V,
                         True, vec)
        _residual_pixel(p, data.stack, data.sat, kd, ks, N, n, lobe_code[p], vec, d, h, s, lh, ib, mb, eb,
                        out)


@njit(cache=True, parallel=True)
def residuals(data, kd, ks, N, n, lobe_code, out, order):
    """Censored residuals ``I - f(params)`` of the paper family into ``out`` (P, K, C) float32,
    in one pass over the samples (``models.paper.render`` builds several (P, K) temporaries):
    0 where a saturated sample is predicted at or above its value."""
    data_stack = data.stack
    P = data_stack.shape[0]
    n_chunks = order.shape[0]
    for i in prange(n_chunks):
        ch = order[i]
        _residual_range(ch * P // n_chunks, (ch + 1) * P // n_chunks, data, kd, ks, N, n, lobe_code, out)


# --------------------------------------------------------------------------------------------
# linear baselines
# --------------------------------------------------------------------------------------------

_ptm_terms = njit(cache=True, inline="always", fastmath=_FM)(basis.ptm_terms)
_hsh_terms = njit(cache=True, inline="always", fastmath=_FM)(basis.hsh_terms)


@njit(**_PIXEL)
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


@njit(**_PIXEL)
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


@njit(**_PIXEL)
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
    """Pixels ``p0 .. p1`` of ``fit_linear`` (a plain function: see ``_fused_range``)."""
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


# --------------------------------------------------------------------------------------------
# decoding
# --------------------------------------------------------------------------------------------

@njit(cache=True)
def decode_by_table(raw, table, level, values, saturated):
    """``values = table[raw]`` and ``saturated = raw >= level`` in one pass over 1-D arrays.

    numpy makes them two passes and a gather (a 256 x 256 tile of 43 RGB photographs: 29 ms in
    numpy, 9 ms here, on one thread)."""
    for i in range(raw.shape[0]):
        v = raw[i]
        values[i] = table[v]
        saturated[i] = v >= level


def chunk_order(P: int) -> np.ndarray:
    """Chunks of at least 64 pixels (at most 4096 chunks) in a scrambled order for ``prange``:
    chunk ``i`` visited at position ``i * 0.618... mod 1`` (a low-discrepancy permutation)."""
    n = max(min(P // 64, 4096), 1)
    return np.argsort((np.arange(n) * 0.6180339887498949) % 1.0, kind="stable").astype(np.int64)


def threads() -> int:
    """Threads numba will use (``NUMBA_NUM_THREADS``)."""
    return int(numba.get_num_threads())
