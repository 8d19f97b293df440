"""Optional numba engine for the paper-family fit: the same algorithm as ``paintlight._kernel``.

Per pixel (parallel over pixels with ``numba.prange``; the thread count follows numba's own
``NUMBA_NUM_THREADS``): the same candidate normals, the same ``n`` grid with closed-form
non-negative colours, the same damped Gauss-Newton step with the colours eliminated by a Schur
complement, the same trust region, bounds, acceptance and stopping rules, the same naive then
censored stages. It differs from the numpy engine only in rounding (sums here are float64), so the
two give the same answers to within the optimiser's tolerance (tested).

Import is guarded: ``AVAILABLE`` is False when numba is missing or ``PAINTLIGHT_NUMBA=0``.
"""

from __future__ import annotations

import os

import numpy as np

from paintlight._kernel_params import KS_MAX

AVAILABLE = False
if os.environ.get("PAINTLIGHT_NUMBA", "1") != "0":
    try:  # numba is an optional extra ("fast")
        import numba
        from numba import njit, prange

        AVAILABLE = True
        # fast-math without the no-NaN / no-inf assumptions (the finiteness guards must stay)
        _FM = {"reassoc", "contract", "arcp", "nsz", "afn"}
    except ImportError:  # pragma: no cover - depends on the environment
        AVAILABLE = False

if AVAILABLE:

    @njit(cache=True, inline="always", fastmath=_FM)
    def _normal(th0, th1, m, ux, uy):
        if m == 1:
            a = th0 * ux
            b = th0 * uy
        else:
            a = th0
            b = th1
        inv = 1.0 / np.sqrt(1.0 + a * a + b * b)
        return a * inv, b * inv, inv, inv

    @njit(cache=True, fastmath=_FM)
    def _features(th, m, ux, uy, use_lobe, deriv, Lx, Ly, Lz, Xx, Xy, Xz, d, s, Dd, Ds):
        """d, s and (deriv) Dd[j], Ds[j] (j < m geo, Ds[m] = ds/dlog n) into the buffers."""
        K = d.shape[0]
        th1 = th[1] if m == 2 else 0.0
        Nx, Ny, Nz, inv = _normal(th[0], th1, m, ux, uy)
        n = np.exp(th[m]) if use_lobe else 1.0
        for k in range(K):
            c = Nx * Lx[k] + Ny * Ly[k] + Nz * Lz[k]
            d[k] = c if c > 0.0 else 0.0
            if deriv:
                for j in range(m):
                    if m == 1:
                        ex, ey = ux, uy
                    elif j == 0:
                        ex, ey = 1.0, 0.0
                    else:
                        ex, ey = 0.0, 1.0
                    if c > 0.0:
                        Le = Lx[k] * ex + Ly[k] * ey
                        Ne = Nx * ex + Ny * ey
                        Dd[j, k] = (Le - c * Ne) * inv
                    else:
                        Dd[j, k] = 0.0
            if use_lobe:
                h = Nx * Xx[k] + Ny * Xy[k] + Nz * Xz[k]
                if h > 0.0:
                    lh = np.log(h)
                    sv = np.exp(n * lh)
                else:
                    lh = 0.0
                    sv = 0.0
                s[k] = sv
                if deriv:
                    for j in range(m):
                        if m == 1:
                            ex, ey = ux, uy
                        elif j == 0:
                            ex, ey = 1.0, 0.0
                        else:
                            ex, ey = 0.0, 1.0
                        if h > 0.0:
                            Xe = Xx[k] * ex + Xy[k] * ey
                            Ne = Nx * ex + Ny * ey
                            Ds[j, k] = n * sv / h * (Xe - h * Ne) * inv
                        else:
                            Ds[j, k] = 0.0
                    Ds[m, k] = n * lh * sv if h > 0.0 else 0.0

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
        a, b = _nnls2_free(Sdd, Sds, Sss, Rd, Rs)
        if b > KS_MAX:  # the same guard as the numpy engine
            b = KS_MAX
            a = max(Rd - KS_MAX * Sds, 0.0) / Sdd if Sdd > 0 else 0.0
        return a, b

    @njit(cache=True, fastmath=_FM)
    def _colours(y, sat, wsh, W, d, s, use_lobe, censor_on, inner, alpha, beta):
        """Colours and censored cost; W (C, K) is the active set in and out. Returns cost."""
        C, K = y.shape
        passes = inner if censor_on else 1
        cost = 0.0
        for _ in range(passes):
            for c in range(C):
                Sdd = 0.0
                Sds = 0.0
                Sss = 0.0
                Rd = 0.0
                Rs = 0.0
                for k in range(K):
                    w = W[c, k]
                    if w != 0.0:
                        Sdd += w * d[k] * d[k]
                        Rd += w * y[c, k] * d[k]
                        if use_lobe:
                            Sds += w * d[k] * s[k]
                            Sss += w * s[k] * s[k]
                            Rs += w * y[c, k] * s[k]
                if use_lobe:
                    a, b = _nnls2(Sdd, Sds, Sss, Rd, Rs)
                else:
                    a = max(Rd, 0.0) / Sdd if Sdd > 0 else 0.0
                    b = 0.0
                alpha[c] = a
                beta[c] = b
            cost = 0.0
            for c in range(C):
                for k in range(K):
                    r = y[c, k] - alpha[c] * d[k] - beta[c] * s[k]
                    w = wsh[k]
                    if censor_on:
                        if sat[c, k] and r <= 0.0:
                            w = 0.0
                        W[c, k] = w
                    cost += w * r * r
        return cost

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
    def _step(y, W, d, s, Dd, Ds, alpha, beta, m, M, use_lobe, lam, max_slope_step, max_logn_step, out, wk):
        C, K = y.shape
        nb = 2 if use_lobe else 1
        # views into the caller's workspace: no allocation in the inner loop
        S = wk[0 : M * M].reshape((M, M))
        rhs = wk[M * M : M * M + M]
        g = wk[M * M + M : M * M + 2 * M]
        B = wk[M * M + 2 * M : M * M + 4 * M].reshape((2, M))
        S[:, :] = 0.0
        rhs[:] = 0.0
        for c in range(C):
            a = alpha[c]
            bb = beta[c]
            A00 = 0.0
            A01 = 0.0
            A11 = 0.0
            B[:, :] = 0.0
            e0 = 0.0
            e1 = 0.0
            for k in range(K):
                w = W[c, k]
                if w == 0.0:
                    continue
                r = y[c, k] - a * d[k] - bb * s[k]
                for j in range(m):
                    g[j] = a * Dd[j, k] + (bb * Ds[j, k] if use_lobe else 0.0)
                if use_lobe:
                    g[m] = bb * Ds[m, k]
                A00 += w * d[k] * d[k]
                e0 += w * r * d[k]
                if use_lobe:
                    A01 += w * d[k] * s[k]
                    A11 += w * s[k] * s[k]
                    e1 += w * r * s[k]
                for j in range(M):
                    B[0, j] += w * d[k] * g[j]
                    if use_lobe:
                        B[1, j] += w * s[k] * g[j]
                    rhs[j] += w * r * g[j]
                    for l2 in range(M):
                        S[j, l2] += w * g[j] * g[l2]
            fa = 1.0 if a > 0 else 0.0
            fb = 1.0 if (use_lobe and bb > 0) else 0.0
            if nb == 2:
                a00 = A00 * fa + (1.0 - fa)
                a11 = A11 * fb + (1.0 - fb)
                a01 = A01 * fa * fb
                ridge = 1e-9 * (a00 + a11)
                a00 += ridge
                a11 += ridge
                det = a00 * a11 - a01 * a01
                if abs(det) < 1e-300:
                    det = 1e-300
                i00 = a11 / det
                i11 = a00 / det
                i01 = -a01 / det
                for j in range(M):
                    B[0, j] *= fa
                    B[1, j] *= fb
                e0 *= fa
                e1 *= fb
                for j in range(M):
                    AiB0 = i00 * B[0, j] + i01 * B[1, j]
                    AiB1 = i01 * B[0, j] + i11 * B[1, j]
                    rhs[j] -= AiB0 * e0 + AiB1 * e1
                    for l2 in range(M):
                        S[l2, j] -= B[0, l2] * AiB0 + B[1, l2] * AiB1
            else:
                a00 = A00 * fa + (1.0 - fa)
                if a00 < 1e-300:
                    a00 = 1e-300
                for j in range(M):
                    B[0, j] *= fa
                e0 *= fa
                for j in range(M):
                    AiB0 = B[0, j] / a00
                    rhs[j] -= AiB0 * e0
                    for l2 in range(M):
                        S[l2, j] -= B[0, l2] * AiB0
        dmax = 0.0
        for j in range(M):
            dmax = max(dmax, abs(S[j, j]))
        floor = 1e-6 * dmax + 1e-12
        for j in range(M):
            S[j, j] += lam * (max(S[j, j], 0.0) + floor)
        _solve(S, rhs, M)
        scale = 1.0
        for j in range(M):
            if not np.isfinite(rhs[j]):
                rhs[j] = 0.0
            lim = max_logn_step if (use_lobe and j == m) else max_slope_step
            scale = max(scale, abs(rhs[j]) / lim)
        for j in range(M):
            out[j] = rhs[j] / scale

    @njit(cache=True, fastmath=_FM)
    def _clip(th, m, use_lobe, max_slope, lo, hi):
        for j in range(m):
            th[j] = min(max(th[j], -max_slope), max_slope)
        if use_lobe:
            th[m] = min(max(th[m], lo), hi)

    @njit(cache=True, fastmath=_FM)
    def _lm(
        th,
        y,
        sat,
        wsh,
        W,
        Lx,
        Ly,
        Lz,
        Xx,
        Xy,
        Xz,
        m,
        ux,
        uy,
        use_lobe,
        censor_on,
        iters,
        max_slope,
        lo,
        hi,
        alpha,
        beta,
        d,
        s,
        Dd,
        Ds,
        tol,
        mss,
        mls,
        wk,
    ):
        """LM from ``th`` (in place). W, alpha, beta in/out. Returns (cost, converged).

        The trial point's features are computed with their derivatives, so an accepted trial
        needs no second evaluation (the numpy engine does the same)."""
        C, K = y.shape
        M = th.shape[0]
        _features(th, m, ux, uy, use_lobe, True, Lx, Ly, Lz, Xx, Xy, Xz, d, s, Dd, Ds)
        for c in range(C):
            for k in range(K):
                W[c, k] = wsh[k]
        cost = _colours(y, sat, wsh, W, d, s, use_lobe, censor_on, 3, alpha, beta)
        lam = 1e-3
        conv = False
        o = 0
        step = wk[o : o + M]
        o += M
        thn = wk[o : o + M]
        o += M
        an = wk[o : o + C]
        o += C
        bn = wk[o : o + C]
        o += C
        Wn = wk[o : o + C * K].reshape((C, K))
        o += C * K
        dn = wk[o : o + K]
        o += K
        sn = wk[o : o + K]
        o += K
        Ddn = wk[o : o + Dd.shape[0] * K].reshape((Dd.shape[0], K))
        o += Dd.shape[0] * K
        Dsn = wk[o : o + Ds.shape[0] * K].reshape((Ds.shape[0], K))
        o += Ds.shape[0] * K
        wstep = wk[o:]
        for _ in range(iters):
            _step(y, W, d, s, Dd, Ds, alpha, beta, m, M, use_lobe, lam, mss, mls, step, wstep)
            moved = 0.0
            for j in range(M):
                thn[j] = th[j] + step[j]
            _clip(thn, m, use_lobe, max_slope, lo, hi)
            for j in range(M):
                moved = max(moved, abs(thn[j] - th[j]))
            _features(thn, m, ux, uy, use_lobe, True, Lx, Ly, Lz, Xx, Xy, Xz, dn, sn, Ddn, Dsn)
            for c in range(C):
                for k in range(K):
                    Wn[c, k] = W[c, k]
            cn = _colours(y, sat, wsh, Wn, dn, sn, use_lobe, censor_on, 3, an, bn)
            acc = cn < cost
            small = abs(cost - cn) <= tol * cost + 1e-14 or moved < 1e-7
            if acc:
                lam = max(lam / 3.0, 1e-7)
                for j in range(M):
                    th[j] = thn[j]
                for c in range(C):
                    alpha[c] = an[c]
                    beta[c] = bn[c]
                    for k in range(K):
                        W[c, k] = Wn[c, k]
                for k in range(K):
                    d[k] = dn[k]
                    s[k] = sn[k]
                    for j in range(Dd.shape[0]):
                        Dd[j, k] = Ddn[j, k]
                    for j in range(Ds.shape[0]):
                        Ds[j, k] = Dsn[j, k]
                cost = cn
            else:
                lam = min(lam * 8.0, 1e8)
            if small or lam >= 1e8:
                conv = True
                break
        return cost, conv

    @njit(cache=True, fastmath=_FM)
    def _grid(
        cand,
        y,
        wsh,
        Lx,
        Ly,
        Lz,
        Xx,
        Xy,
        Xz,
        m,
        ux,
        uy,
        use_lobe,
        n_grid,
        max_slope,
        d,
        s,
        Dd,
        Ds,
        th,
        thb,
        tha,
        n_split,
    ):
        """Coarse search (naive loss, closed-form colours): best node into ``thb`` and the best of
        the other shininess region into ``tha``; returns (best cost, other region's cost)."""
        C, K = y.shape
        M = th.shape[0]
        Syy = 0.0
        for c in range(C):
            for k in range(K):
                Syy += wsh[k] * y[c, k] * y[c, k]
        bc0 = 1e300
        bc1 = 1e300
        Rdc = np.zeros(C)
        wss = np.zeros(K)
        Sdd = 0.0
        t0 = np.zeros(M)
        t1 = np.zeros(M)
        n_ng = n_grid.shape[0] if use_lobe else 1
        for ci in range(cand.shape[0]):
            Nx = cand[ci, 0]
            Ny = cand[ci, 1]
            Nz = cand[ci, 2]
            if Nz > 1e-6:
                sa = min(max(Nx / Nz, -max_slope), max_slope)
                sb = min(max(Ny / Nz, -max_slope), max_slope)
            else:
                sa = 0.0
                sb = 0.0
            if m == 1:
                th[0] = min(max(sa * ux + sb * uy, -max_slope), max_slope)
            else:
                th[0] = sa
                th[1] = sb
            # n_grid is made of doubling chains: s(2n) = s(n)^2, one exp per chain
            for gi in range(n_ng):
                if use_lobe:
                    th[m] = np.log(n_grid[gi])
                if use_lobe and gi > 0 and abs(n_grid[gi] - 2.0 * n_grid[gi - 1]) < 1e-9 * n_grid[gi]:
                    for k in range(K):
                        s[k] = s[k] * s[k]
                else:
                    _features(th, m, ux, uy, use_lobe, False, Lx, Ly, Lz, Xx, Xy, Xz, d, s, Dd, Ds)
                if gi == 0:
                    # the diffuse sums depend on the normal only, not on n
                    Sdd = 0.0
                    for k in range(K):
                        Sdd += wsh[k] * d[k] * d[k]
                    for c in range(C):
                        acc = 0.0
                        for k in range(K):
                            acc += wsh[k] * y[c, k] * d[k]
                        Rdc[c] = acc
                Sds = 0.0
                Sss = 0.0
                if use_lobe:
                    for k in range(K):
                        ws = wsh[k] * s[k]
                        Sds += ws * d[k]
                        Sss += ws * s[k]
                        wss[k] = ws
                tot = Syy
                for c in range(C):
                    Rd = Rdc[c]
                    Rs = 0.0
                    if use_lobe:
                        for k in range(K):
                            Rs += wss[k] * y[c, k]
                    if use_lobe:
                        aa, bv = _nnls2(Sdd, Sds, Sss, Rd, Rs)
                        tot += aa * aa * Sdd + 2 * aa * bv * Sds + bv * bv * Sss - 2 * (aa * Rd + bv * Rs)
                    else:
                        aa = max(Rd, 0.0) / Sdd if Sdd > 0 else 0.0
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

    @njit(cache=True, parallel=True, fastmath=_FM)
    def fit_pixels(
        Y,
        SAT,
        has_sat,
        WSH,
        Lx,
        Ly,
        Lz,
        Xx,
        Xy,
        Xz,
        cands,
        m,
        ux,
        uy,
        use_lobe,
        censor,
        n_grid,
        max_slope,
        lo,
        hi,
        iters_naive,
        iters_censored,
        tol,
        mss,
        mls,
        n_split,
        second,
    ):
        P, C, K = Y.shape
        M = m + (1 if use_lobe else 0)
        theta = np.zeros((P, M))
        alpha = np.zeros((P, C))
        beta = np.zeros((P, C))
        cost = np.zeros(P)
        conv = np.zeros(P, dtype=np.bool_)
        active = np.zeros(P)
        per_pixel_L = Lx.shape[0] > 1
        n_chunks = min(P, 256)
        for ch in prange(n_chunks):
            d = np.zeros(K)
            s = np.zeros(K)
            Dd = np.zeros((max(m, 1), K))
            Ds = np.zeros((m + 1, K))
            W = np.zeros((C, K))
            Wb = np.zeros((C, K))
            a = np.zeros(C)
            b = np.zeros(C)
            ab = np.zeros(C)
            bbv = np.zeros(C)
            th = np.zeros(M)
            thb = np.zeros(M)
            th2 = np.zeros(M)
            a2 = np.zeros(C)
            b2 = np.zeros(C)
            W2 = np.zeros((C, K))
            wk = np.zeros(2 * M + 2 * C + C * K + 2 * K + (max(m, 1) + m + 1) * K + M * M + 4 * M + 8)
            for p in range(ch, P, n_chunks):
                q = p if per_pixel_L else 0
                y = Y[p]
                sat = SAT[p]
                wsh = WSH[p]
                best, alt = _grid(
                    cands[p],
                    y,
                    wsh,
                    Lx[q],
                    Ly[q],
                    Lz[q],
                    Xx[q],
                    Xy[q],
                    Xz[q],
                    m,
                    ux,
                    uy,
                    use_lobe,
                    n_grid,
                    max_slope,
                    d,
                    s,
                    Dd,
                    Ds,
                    th,
                    thb,
                    th2,
                    n_split,
                )
                for j in range(M):
                    th[j] = thb[j]
                _clip(th, m, use_lobe, max_slope, lo, hi)
                cst, cv = _lm(
                    th,
                    y,
                    sat,
                    wsh,
                    W,
                    Lx[q],
                    Ly[q],
                    Lz[q],
                    Xx[q],
                    Xy[q],
                    Xz[q],
                    m,
                    ux,
                    uy,
                    use_lobe,
                    False,
                    iters_naive,
                    max_slope,
                    lo,
                    hi,
                    a,
                    b,
                    d,
                    s,
                    Dd,
                    Ds,
                    tol,
                    mss,
                    mls,
                    wk,
                )
                if use_lobe and alt < second * cst:
                    # second start: the best node of the other shininess region
                    _clip(th2, m, use_lobe, max_slope, lo, hi)
                    c2, cv2 = _lm(
                        th2,
                        y,
                        sat,
                        wsh,
                        W2,
                        Lx[q],
                        Ly[q],
                        Lz[q],
                        Xx[q],
                        Xy[q],
                        Xz[q],
                        m,
                        ux,
                        uy,
                        use_lobe,
                        False,
                        iters_naive,
                        max_slope,
                        lo,
                        hi,
                        a2,
                        b2,
                        d,
                        s,
                        Dd,
                        Ds,
                        tol,
                        mss,
                        mls,
                        wk,
                    )
                    if c2 < cst:
                        cst, cv = c2, cv2
                        for j in range(M):
                            th[j] = th2[j]
                        for c in range(C):
                            a[c] = a2[c]
                            b[c] = b2[c]
                            for k in range(K):
                                W[c, k] = W2[c, k]
                if censor and has_sat[p]:
                    # censored cost of the naive answer (same colour solve as the numpy engine)
                    for j in range(M):
                        thb[j] = th[j]
                    _features(
                        thb,
                        m,
                        ux,
                        uy,
                        use_lobe,
                        False,
                        Lx[q],
                        Ly[q],
                        Lz[q],
                        Xx[q],
                        Xy[q],
                        Xz[q],
                        d,
                        s,
                        Dd,
                        Ds,
                    )
                    for c in range(C):
                        for k in range(K):
                            Wb[c, k] = wsh[k]
                    c_naive = _colours(y, sat, wsh, Wb, d, s, use_lobe, True, 3, ab, bbv)
                    # stage 2: re-scan n under censoring at the naive normal, then LM
                    if use_lobe:
                        bestc = np.inf
                        bestn = th[m]
                        for gi in range(n_grid.shape[0]):
                            th[m] = np.log(n_grid[gi])
                            _features(
                                th,
                                m,
                                ux,
                                uy,
                                use_lobe,
                                False,
                                Lx[q],
                                Ly[q],
                                Lz[q],
                                Xx[q],
                                Xy[q],
                                Xz[q],
                                d,
                                s,
                                Dd,
                                Ds,
                            )
                            for c in range(C):
                                for k in range(K):
                                    W[c, k] = wsh[k]
                            cc = _colours(y, sat, wsh, W, d, s, use_lobe, True, 3, a, b)
                            if cc < bestc:
                                bestc = cc
                                bestn = th[m]
                        th[m] = bestn
                    cs, cvs = _lm(
                        th,
                        y,
                        sat,
                        wsh,
                        W,
                        Lx[q],
                        Ly[q],
                        Lz[q],
                        Xx[q],
                        Xy[q],
                        Xz[q],
                        m,
                        ux,
                        uy,
                        use_lobe,
                        True,
                        iters_censored,
                        max_slope,
                        lo,
                        hi,
                        a,
                        b,
                        d,
                        s,
                        Dd,
                        Ds,
                        tol,
                        mss,
                        mls,
                        wk,
                    )
                    if cs <= c_naive:
                        cst, cv = cs, cvs
                    else:
                        for j in range(M):
                            th[j] = thb[j]
                        for c in range(C):
                            a[c] = ab[c]
                            b[c] = bbv[c]
                            for k in range(K):
                                W[c, k] = Wb[c, k]
                        cst, cv = c_naive, False
                    act = 0.0
                    for c in range(C):
                        for k in range(K):
                            act += W[c, k]
                    active[p] = act
                else:
                    act = 0.0
                    for k in range(K):
                        act += wsh[k]
                    active[p] = act * C
                for j in range(M):
                    theta[p, j] = th[j]
                for c in range(C):
                    alpha[p, c] = a[c]
                    beta[p, c] = b[c]
                cost[p] = cst
                conv[p] = cv
        return theta, alpha, beta, cost, conv, active


def threads() -> int:
    """Threads numba will use (``NUMBA_NUM_THREADS``), 0 when unavailable."""
    return int(numba.get_num_threads()) if AVAILABLE else 0
