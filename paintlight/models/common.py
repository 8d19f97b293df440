"""Input checking shared by every model: the one dtype and shape rule of the kernel."""

from __future__ import annotations

import numpy as np

from paintlight import _kernel
from paintlight.errors import FitError, InputError

ENGINES = ("auto", "numpy", "numba")


def resolve_engine(engine: str) -> str:
    """``"numpy"`` or ``"numba"`` for an ``engine`` option; ``"auto"`` is numba where installed."""
    if engine not in ENGINES:
        raise InputError(f"engine must be 'auto', 'numpy' or 'numba', got {engine!r}")
    if engine == "numba" and _kernel.NUMBA is None:
        raise InputError("engine 'numba' requested but numba is not installed (pip install numba)")
    if engine == "auto":
        return "numpy" if _kernel.NUMBA is None else "numba"
    return engine


def check_lights(L, P: int | None = None) -> np.ndarray:
    """Unit light directions as float32 ``(K, 3)`` or ``(P, K, 3)`` (normalised here)."""
    L = np.asarray(L, dtype=np.float32)
    if L.ndim not in (2, 3) or L.shape[-1] != 3:
        raise InputError(f"light directions must be (K, 3) or (P, K, 3), got shape {L.shape}")
    if L.ndim == 3 and P is not None and L.shape[0] != P:
        raise InputError(f"per-pixel light directions have {L.shape[0]} pixels, the stack has {P}")
    # the squared lengths are NaN or inf where a component is (one test instead of two passes
    # over a (P, K, 3) array); by components, twice as fast as einsum's strided product here
    n2 = np.square(L[..., 0])
    n2 += np.square(L[..., 1])
    n2 += np.square(L[..., 2])
    if not np.all(np.isfinite(n2)):
        raise InputError("light directions contain NaN or inf")
    if np.any(n2 < 1e-12):
        k = int(np.argwhere(n2 < 1e-12)[0][-1])
        raise InputError(f"light direction {k} has zero length")
    if np.all((n2 > (1.0 - 1e-6) ** 2) & (n2 < (1.0 + 1e-6) ** 2)):
        return L  # already unit to 1e-6 (the common case): no copy of a (P, K, 3) array
    return (L / np.sqrt(n2)[..., None]).astype(np.float32)


def check_view(V, P: int) -> np.ndarray:
    """Unit view direction(s): float32 ``(3,)`` or ``(P, 3)``; None -> (0, 0, 1)."""
    if V is None:
        return np.array([0.0, 0.0, 1.0], dtype=np.float32)
    V = np.asarray(V, dtype=np.float32)
    if not (V.shape == (3,) or V.shape == (P, 3)):
        raise InputError(f"view direction must be (3,) or ({P}, 3), got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise InputError("view directions contain NaN or inf")
    n = np.linalg.norm(V, axis=-1, keepdims=True)
    if np.any(n < 1e-6):
        raise InputError("view direction has zero length")
    return (V / n).astype(np.float32)


def check_stack(stack, L, saturated):
    """Validate ``stack`` (P, K, C), lights and the saturation mask.

    ``saturated=None`` means: samples at or above the clip level 1.0 are saturated.
    Returns float32 stack, float32 lights, bool mask.
    """
    stack = np.asarray(stack)
    if stack.ndim != 3:
        raise InputError(f"stack must be (pixels, lights, channels), got shape {stack.shape}")
    P, K, C = stack.shape
    if C < 1 or K < 1:
        raise InputError(f"stack has an empty axis: shape {stack.shape}")
    stack = stack.astype(np.float32, copy=False)
    # one BLAS pass over a contiguous stack first (1.3 ms against 3.8 ms for a 256 x 256 tile of
    # 43 lights, which every fit and residual checks): a NaN or infinity makes the sum of squares
    # non-finite; so does a finite value beyond about 1e19, which the exact test then clears
    flat = stack.ravel() if stack.flags.c_contiguous else None
    with np.errstate(over="ignore", invalid="ignore"):
        quick = flat is not None and bool(np.isfinite(np.dot(flat, flat)))
        finite = quick or bool(np.all(np.isfinite(stack)))
    if not finite:
        bad = np.argwhere(~np.isfinite(stack))[0].tolist()
        raise InputError(f"stack contains NaN or inf (first at pixel, light, channel = {bad})")
    L = check_lights(L, P)
    if L.shape[-2] != K:
        raise InputError(f"{L.shape[-2]} light directions for a stack of {K} lights")
    if saturated is None:
        sat = stack >= 1.0
    else:
        sat = np.asarray(saturated, dtype=bool)
        if sat.shape != stack.shape:
            raise InputError(f"saturated mask shape {sat.shape} does not match the stack {stack.shape}")
    return stack, L, sat


def require_lights(K: int, n_params: int, model: str) -> None:
    """Raise FitError when there are fewer lights than per-pixel parameters."""
    if K < n_params:
        raise FitError(
            f"model {model!r} has {n_params} parameters per pixel but the capture has only {K} "
            f"lights: use at least {n_params} lights or a simpler model"
        )
