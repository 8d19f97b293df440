"""The paper's model (Lambert + Phong-type lobe), diffuse-only, and per-pixel automatic choice.

.. math:: I_{kc} = C_{d,c} \\max(N \\cdot L_k, 0) + C_{s,c} \\max(N \\cdot X_k, 0)^n + r_{kc}

Parameters per pixel: ``kd`` (C,) = :math:`C_d`, ``ks`` (C,) = :math:`C_s` (both >= 0), ``normal``
(3,) unit, ``shininess`` n in ``[n_min, n_max]`` (default [1, 500]), ``lobe`` uint8:

- 0: diffuse only (``ks`` is 0);
- 1: half-vector lobe ``X = H = normalize(L + V)``, ``(N.H)^n`` (Blinn), the default;
- 2: the paper's simplified lobe ``X = L``, ``(N.L)^n`` (eq. 2, valid for N close to V).

Storing the lobe shape in ``lobe`` makes :meth:`evaluate` self-describing: whatever options a
map was fitted with, ``get_model("paper").evaluate`` renders it the same way.

The fit (``paintlight._kernel``): variable projection with closed-form non-negative colours, a
coarse search over orientation and ``n``, vectorised Levenberg-Marquardt, the paper's two stages
(naive, then censored at saturated samples), cast shadows excluded. ``rig="auto"`` fits one angle
(the paper's xi, normal in the arc plane) when every light lies in one plane through the view
axis, else the two slopes of the normal.
"""

from __future__ import annotations

import numpy as np

from paintlight import _kernel, geometry
from paintlight.errors import InputError
from paintlight.models.base import FitResult, Model
from paintlight.models.common import check_lights, check_stack, check_view, require_lights, resolve_engine
from paintlight.select import choose_lobe, noise_floor_default

LOBE_NONE, LOBE_HALF, LOBE_NL = 0, 1, 2
_LOBE_CODE = {"half": LOBE_HALF, "nl": LOBE_NL}


def lobe_vectors(L: np.ndarray, V: np.ndarray, kind: str) -> np.ndarray:
    """``X`` of the lobe: ``normalize(L + V)`` for ``"half"``, ``L`` for ``"nl"``.

    ``L`` (K, 3) or (P, K, 3); ``V`` (3,) or (P, 3). Returns the broadcast shape, float32.
    """
    if kind == "nl":
        return L
    Vb = V if V.ndim == 1 else V[:, None, :]
    H = L + Vb
    n = np.sqrt(np.einsum("...i,...i->...", H, H))[..., None]
    # L = -V (light behind the surface, opposite the camera): no half vector; any unit vector
    # does, the lobe is clamped to 0 there anyway because N.L < 0 for every admissible N.
    return np.where(n > 1e-6, H / np.maximum(n, 1e-6), np.float32([0.0, 0.0, 1.0])).astype(np.float32)


def render(params: dict, L: np.ndarray, V: np.ndarray | None = None) -> np.ndarray:
    """The forward model of the paper family (float32 (P, K, C)); see the module docstring."""
    kd = np.asarray(params["kd"], dtype=np.float32)
    P = kd.shape[0]
    ks = np.asarray(params["ks"], dtype=np.float32)
    N = np.asarray(params["normal"], dtype=np.float32)
    n = np.asarray(params["shininess"], dtype=np.float32)
    lobe = np.asarray(params["lobe"]).astype(np.uint8)
    L = check_lights(L, P)
    V = check_view(V, P)

    def dot(N, A):
        return N @ A.T if A.ndim == 2 else np.einsum("pj,pkj->pk", N, A)

    out = kd[:, None, :] * np.maximum(dot(N, L), 0.0)[:, :, None]
    for code, kind in ((LOBE_HALF, "half"), (LOBE_NL, "nl")):
        sel = lobe == code
        if not sel.any():
            continue
        idx = np.flatnonzero(sel)
        Ls = L if L.ndim == 2 else L[idx]
        Vs = V if V.ndim == 1 else V[idx]
        h = np.maximum(dot(N[idx], lobe_vectors(Ls, Vs, kind)), 0.0)
        s = _kernel.lobe(h, np.maximum(n[idx], 1e-3)[:, None])
        out[idx] += ks[idx][:, None, :] * s[:, :, None]
    return out.astype(np.float32)


def _components(A: np.ndarray, sl: slice, K: int):
    """x, y, z of shared (K, 3) or per-pixel (P, K, 3) vectors for block ``sl``: (1|Pb, K) each."""
    A = A if A.ndim == 2 else A[sl]
    return tuple(np.ascontiguousarray(A[..., i]).reshape(-1 if A.ndim == 3 else 1, K) for i in range(3))


class PaperModel(Model):
    """Lambert + lobe (``mode="paper"``), Lambert only (``"diffuse"``) or per-pixel BIC (``"auto"``).

    Parameters (``get_model`` options)
    ----------------------------------
    lobe : {"half", "nl"}
        Lobe shape to fit (see the module docstring). Default ``"half"``: it predicts held-out
        lights better on the synthetic captures and on most real ones (a clay relief was the
        exception); ``tests/test_models_paper.py`` asserts the synthetic case.
    rig : {"auto", "arc", "dome"}
        ``"arc"``: one orientation angle in the plane of the lights (the paper); ``"dome"``: two.
    censor : bool
        Stage 2 censoring of saturated samples (default True).
    n_min, n_max : float
        Bounds of the shininess n (default 1 and 500).
    max_tilt : float
        Largest angle of the normal from the z axis, degrees (default 60).
    shadow_fraction, shadow_floor : float
        A sample is a cast shadow when its grey value is below ``shadow_fraction`` (0.35) of the
        first-pass diffuse prediction and darker than it by ``shadow_floor`` (0.02, linear).
    noise_floor : float
        Noise standard deviation floor of the BIC (``auto``), linear units (default 2e-3).
    min_lobe_shininess : float
        ``auto`` keeps a pixel's lobe only when its shininess is at least this (default 10). A
        broader lobe is not a highlight: :math:`(N \\cdot H)^n` with :math:`n < 10` is about as wide
        as the cosine of Lambert's law, and the fit trades diffuse colour for it (a matte
        watercolour fitted without this rule lost more than half its ``kd`` to such lobes).
    peak_margin : float or None
        Cap on the specular colour: :math:`C_s \\le` ``peak_margin`` :math:`\\times \\max_k I_k` per
        pixel and channel, the brightest photograph of that pixel. A lobe's peak is :math:`C_s`;
        a narrow lobe whose peak falls between the captured lights is otherwise free to be far
        brighter than anything photographed, and flares at lights no photograph constrains.
        Default None (no cap: the plain least-squares fit); the pipeline uses 1.25.
    block : int
        Pixels per vectorised block of the numpy engine (memory / cache trade-off; default
        4096). The numba engine fits every pixel in one fused parallel pass.
    search : {"fast", "thorough"} or ``_kernel.Search``
        How hard each pixel is searched (``_kernel.SEARCHES``). ``"fast"`` (default): 3 candidate
        normals x 9 shininess nodes, LM to 1e-3 relative, no second start, and in ``auto`` the
        lobe's LM stops where it cannot reach the cost the BIC would keep it at
        (``Search.lobe_goal``: a matte scene fits about twice as fast, a glossy one as before);
        ``"thorough"``: 5 x 13 nodes, LM to 1e-4, a second start from the other shininess region,
        every lobe to convergence. ``bench.search`` measures both: the fast one 0.00-0.04 dB below
        on the held-out lights of the real captures and of synthetic ones no paintlight model
        renders, at 1.2-2.8x the rate (the most on matte scenes).
    engine : {"auto", "numpy", "numba"}
        ``auto`` uses numba when it is installed (same algorithm and answers to rounding, several
        times faster per core; threads follow ``NUMBA_NUM_THREADS``), else numpy.
    """

    def __init__(
        self,
        mode: str = "paper",
        lobe: str = "half",
        rig: str = "auto",
        censor: bool = True,
        n_min: float = 1.0,
        n_max: float = 500.0,
        max_tilt: float = 60.0,
        shadow_fraction: float = 0.35,
        shadow_floor: float = 0.02,
        noise_floor: float = noise_floor_default,
        min_lobe_shininess: float = 10.0,
        peak_margin: float | None = None,
        block: int = 4096,
        iters_naive: int = 25,
        iters_censored: int = 25,
        search="fast",
        engine: str = "auto",
    ):
        if mode not in ("paper", "diffuse", "auto"):
            raise InputError(f"unknown mode {mode!r} (paper, diffuse, auto)")
        if lobe not in _LOBE_CODE:
            raise InputError(f"lobe must be 'half' or 'nl', got {lobe!r}")
        if rig not in ("auto", "arc", "dome"):
            raise InputError(f"rig must be 'auto', 'arc' or 'dome', got {rig!r}")
        if not (0 < n_min < n_max):
            raise InputError(f"need 0 < n_min < n_max, got {n_min}, {n_max}")
        if not (0 < max_tilt < 89):
            raise InputError(f"max_tilt must be in (0, 89) degrees, got {max_tilt}")
        self.engine = resolve_engine(engine)
        self.name = mode
        self.mode, self.lobe, self.rig, self.censor = mode, lobe, rig, bool(censor)
        self.n_min, self.n_max, self.max_tilt = float(n_min), float(n_max), float(max_tilt)
        self.shadow_fraction, self.shadow_floor = float(shadow_fraction), float(shadow_floor)
        self.noise_floor, self.block = float(noise_floor), max(int(block), 1)
        self.min_lobe_shininess = float(min_lobe_shininess)
        if peak_margin is not None and not peak_margin > 0:
            raise InputError(f"peak_margin must be positive, got {peak_margin}")
        self.peak_margin = None if peak_margin is None else float(peak_margin)
        self.iters_naive, self.iters_censored = int(iters_naive), int(iters_censored)
        self.search = _kernel.search_preset(search)

    # ---------------------------------------------------------------------------------------
    def param_shapes(self, channels: int) -> dict[str, tuple[int, ...]]:
        return {"kd": (channels,), "ks": (channels,), "normal": (3,), "shininess": (), "lobe": ()}

    def param_dtypes(self) -> dict[str, np.dtype]:
        """The dtype of each parameter map ``fit`` returns (the lobe is a code, the rest float32)."""
        f32 = np.dtype(np.float32)
        return {"kd": f32, "ks": f32, "normal": f32, "shininess": f32, "lobe": np.dtype(np.uint8)}

    def evaluate(self, params, L, V=None) -> np.ndarray:
        return render(params, L, V)

    def residuals(self, params, stack, L, V=None, saturated=None) -> np.ndarray:
        if self.engine != "numba":
            return super().residuals(params, stack, L, V, saturated)
        stack, L, sat = check_stack(stack, L, saturated)
        P = stack.shape[0]
        return _kernel.residuals_numba(stack, sat, L, check_view(V, P), params)

    def n_params(self, C: int, m: int) -> int:
        return C + m if self.mode == "diffuse" else 2 * C + m + 1

    # ---------------------------------------------------------------------------------------
    def fit(self, stack, L, *, V=None, saturated=None) -> FitResult:
        stack, L, sat = check_stack(stack, L, saturated)
        P, K, C = stack.shape
        V = check_view(V, P)
        rig = self.rig if self.rig != "auto" else geometry.rig_kind(L)
        Lmean = L if L.ndim == 2 else L.mean(axis=0)
        geo = _kernel.Geometry(rig, geometry.arc_axis(Lmean), self.max_tilt)
        m = geo.m
        require_lights(K, self.n_params(C, m), self.name)

        kd = np.zeros((P, C), np.float32)
        ks = np.zeros((P, C), np.float32)
        normal = np.zeros((P, 3), np.float32)
        shin = np.full(P, self.n_min, np.float32)
        lobe = np.zeros(P, np.uint8)
        rms = np.zeros(P, np.float32)
        conv = np.zeros(P, bool)
        n_sh = np.zeros(P, np.int16)
        opts = _kernel.FitOptions(
            lobe=self.lobe,
            censor=self.censor,
            n_min=self.n_min,
            n_max=self.n_max,
            shadow_fraction=self.shadow_fraction,
            shadow_floor=self.shadow_floor,
            iters_naive=self.iters_naive,
            iters_censored=self.iters_censored,
            search=self.search,
        )
        n_lobe, n_diffuse = 2 * C + m + 1, C + m
        do_lobe, do_diffuse = self.mode in ("paper", "auto"), self.mode in ("diffuse", "auto")

        counted = {}  # the numba pass counts the saturated lights and takes the peaks itself

        def blocks():
            """(slice, lobe result, diffuse result) per block of the fit."""
            if self.engine == "numba":
                # one fused parallel pass over every pixel: no per-block copies
                rl, rd, nsat, _, peak = _kernel.fit_pixels_numba(
                    stack, sat, L, V, geo, opts, do_lobe=do_lobe, do_diffuse=do_diffuse,
                    n_params=(n_lobe, n_diffuse), noise_floor=self.noise_floor,
                )
                counted["n_sat"] = nsat
                counted["peak"] = peak
                yield slice(0, P), rl, rd
                return
            X = lobe_vectors(L, V, self.lobe)
            for p0 in range(0, P, self.block):
                sl = slice(p0, min(P, p0 + self.block))
                Y = np.ascontiguousarray(stack[sl].transpose(0, 2, 1))
                S = np.ascontiguousarray(sat[sl].transpose(0, 2, 1)) if sat[sl].any() else None
                Lc, Xc = _components(L, sl, K), _components(X, sl, K)
                rl = rd = None
                if do_diffuse:
                    rd = _kernel.fit_block(Y, S, Lc, Xc, geo, opts, use_lobe=False, n_params=n_diffuse)
                if do_lobe:
                    keep = None if rd is None else (rd["cost"], n_diffuse, self.noise_floor)
                    rl = _kernel.fit_block(Y, S, Lc, Xc, geo, opts, use_lobe=True, n_params=n_lobe, keep=keep)
                yield sl, rl, rd

        for sl, rl, rd in blocks():
            Pb = sl.stop - sl.start
            if self.mode == "auto":
                keep = choose_lobe(rd["cost"], rl["cost"], rl["active"], n_diffuse, n_lobe, self.noise_floor)
                keep &= rl["theta"][:, m] >= np.log(self.min_lobe_shininess)
            else:
                keep = np.full(Pb, self.mode == "paper")
            pick = rl if rd is None else (rd if rl is None else None)
            if pick is None:
                # per-pixel choice between the two fits
                alpha, cost, cv, nsh, act = (
                    _kernel._select(keep, rl[k], rd[k])
                    for k in ("alpha", "cost", "converged", "n_shadow", "active")
                )
                beta = np.where(keep[:, None], rl["beta"], 0.0)
                tg = _kernel._select(keep, rl["theta"][:, :m], rd["theta"][:, :m])
                logn = np.where(keep, rl["theta"][:, m], np.log(self.n_min))
            else:
                alpha, cost, cv, nsh, act = (
                    pick[k] for k in ("alpha", "cost", "converged", "n_shadow", "active")
                )
                beta = pick["beta"]
                tg = pick["theta"][:, :m]
                logn = pick["theta"][:, m] if pick is rl else np.full(Pb, np.log(self.n_min))
            a, b = geo.slopes(np.asarray(tg))
            Nn, _ = _kernel.normals_from_slopes(a, b)
            kd[sl] = alpha
            ks[sl] = beta
            normal[sl] = Nn
            shin[sl] = np.exp(logn)
            lobe[sl] = np.where(keep, _LOBE_CODE[self.lobe], LOBE_NONE)
            rms[sl] = np.sqrt(np.maximum(cost, 0.0) / np.maximum(act, 1))
            conv[sl] = cv
            n_sh[sl] = nsh
        if "n_sat" in counted:
            n_sat = np.minimum(counted["n_sat"], np.iinfo(np.int16).max).astype(np.int16)
        else:
            n_sat = np.minimum(sat.any(axis=2).sum(axis=1), np.iinfo(np.int16).max).astype(np.int16)
        if self.peak_margin is not None:
            peak = counted["peak"] if "peak" in counted else stack.max(axis=1)
            np.minimum(ks, self.peak_margin * peak, out=ks)
        params = {"kd": kd, "ks": ks, "normal": normal, "shininess": shin, "lobe": lobe}
        for v in params.values():
            np.nan_to_num(v, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        diagnostics = {
            "fit_rms": np.nan_to_num(rms, nan=0.0, posinf=0.0),
            "converged": conv,
            "n_saturated": n_sat,
            "n_shadowed": n_sh,
        }
        return FitResult(params=params, diagnostics=diagnostics)
