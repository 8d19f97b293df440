"""Linear baselines: polynomial texture maps (PTM) and hemispherical harmonics (HSH).

Each is ``I_kc = sum_j coef_jc B_j(L_k)`` with one basis function ``B`` used by both the fit and
:meth:`evaluate` (one forward model). Fit: per-pixel, per-channel least squares; optionally
censored at saturated samples (active-set: a saturated sample predicted at or above its recorded
value is dropped and the system re-solved), off by default, as the classic baselines are plain LS.

The bases are ``paintlight.basis`` (PTM of Malzbender, Gelb and Wolters 2001; HSH of Gautron et
al. 2004 with the RTI tools' normalisation), the same functions in both engines.
"""

from __future__ import annotations

import numpy as np

from paintlight import _kernel
from paintlight.basis import hsh_basis, ptm_basis
from paintlight.models.base import FitResult, Model
from paintlight.models.common import check_lights, check_stack, require_lights, resolve_engine


class LinearBasisModel(Model):
    """``I = B(L) @ coef`` per pixel and channel; ``coef`` (P, M, C) float32."""

    n_basis = 0

    def __init__(self, censor: bool = False, ridge: float = 1e-7, engine: str = "auto"):
        self.censor = bool(censor)
        self.ridge = float(ridge)
        self.engine = resolve_engine(engine)

    def basis(self, L: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def param_shapes(self, channels: int) -> dict[str, tuple[int, ...]]:
        return {"coef": (self.n_basis, channels)}

    def evaluate(self, params, L, V=None) -> np.ndarray:
        coef = np.asarray(params["coef"], dtype=np.float64)
        L = check_lights(L, coef.shape[0])
        B = self.basis(L)
        if B.ndim == 2:
            out = np.einsum("km,pmc->pkc", B, coef)
        else:
            out = np.einsum("pkm,pmc->pkc", B, coef)
        return out.astype(np.float32)

    def fit(self, stack, L, *, V=None, saturated=None) -> FitResult:
        stack, L, sat = check_stack(stack, L, saturated)
        P, K, C = stack.shape
        M = self.n_basis
        require_lights(K, M, self.name)
        if L.ndim == 3 and self.engine == "numba" and not (self.censor and sat.any()):
            # per-pixel lights: the same normal equations, one fused parallel pass (numba)
            nb = _kernel.NUMBA
            L = np.ascontiguousarray(L)
            coef, rms = nb.fit_linear(stack, L, self.kind, M, self.ridge, nb.chunk_order(P))
            return self._result(coef, rms, sat)
        B = self.basis(L)  # (K, M) or (P, K, M)
        Y = stack.astype(np.float64)
        Bp = np.broadcast_to(B, (P, K, M)) if B.ndim == 2 else B
        if B.ndim == 2:
            # one pseudo-inverse for every pixel (rank-deficient lights are handled by pinv)
            coef = np.einsum("mk,pkc->pmc", np.linalg.pinv(B), Y)
        else:
            # per-pixel design matrices: one normal-equation system per pixel, C right-hand sides
            G = np.matmul(B.transpose(0, 2, 1), B)
            tr = np.einsum("pmm->p", G)
            G = G + np.eye(M) * (self.ridge * tr + 1e-12)[:, None, None]
            coef = np.linalg.solve(G, np.matmul(B.transpose(0, 2, 1), Y))
        W = np.ones((P, K, C))
        if self.censor and sat.any():
            idx = np.flatnonzero(sat.any(axis=(1, 2)))
            Bi = Bp[idx]
            for _ in range(4):
                pred = np.einsum("pkm,pmc->pkc", Bi, coef[idx])
                Wi = ~(sat[idx] & (pred >= Y[idx]))
                coef[idx] = self._solve(Bi, Y[idx], Wi.astype(np.float64))
            W[idx] = Wi
        pred = np.einsum("km,pmc->pkc", B, coef) if B.ndim == 2 else np.matmul(B, coef)
        r = (Y - pred) * W
        rms = np.sqrt(np.einsum("pkc,pkc->p", r, r) / np.maximum(W.sum(axis=(1, 2)), 1))
        return self._result(coef, rms, sat)

    def _result(self, coef, rms, sat) -> FitResult:
        P = coef.shape[0]
        coef = np.nan_to_num(coef, nan=0.0, posinf=0.0, neginf=0.0)
        diag = {
            "fit_rms": np.nan_to_num(rms, nan=0.0, posinf=0.0).astype(np.float32),
            "converged": np.ones(P, bool),
            "n_saturated": np.minimum(sat.any(axis=2).sum(axis=1), 32767).astype(np.int16),
            "n_shadowed": np.zeros(P, np.int16),
        }
        return FitResult(params={"coef": coef.astype(np.float32)}, diagnostics=diag)

    def _solve(self, B, Y, W):
        """Weighted normal equations per pixel and channel, ridge-regularised (never singular)."""
        G = np.einsum("pkm,pkc,pkn->pcmn", B, W, B)
        r = np.einsum("pkm,pkc,pkc->pcm", B, W, Y)
        tr = np.einsum("pcmm->pc", G)
        G = G + np.eye(B.shape[-1]) * (self.ridge * tr + 1e-12)[..., None, None]
        x = np.linalg.solve(G, r[..., None])[..., 0]  # (P, C, M)
        return x.transpose(0, 2, 1)


class PTMModel(LinearBasisModel):
    """Polynomial texture map, 6 coefficients per channel (Malzbender 2001)."""

    name = "ptm"
    n_basis = 6
    kind = 0  # the numba kernel's basis code

    def basis(self, L):
        return ptm_basis(L)


class HSHModel(LinearBasisModel):
    """Hemispherical harmonics of order 2 (4 coefficients) or 3 (9), per channel."""

    def __init__(self, order: int = 2, **kw):
        super().__init__(**kw)
        self.order = int(order)
        self.n_basis = self.order**2
        self.name = f"hsh{self.order}"
        self.kind = self.order  # the numba kernel's basis code

    def basis(self, L):
        return hsh_basis(L, self.order)
