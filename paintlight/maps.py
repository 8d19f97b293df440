r"""Surface maps a conservator reads: normals and diffuse albedo by Lambertian photometric stereo.

A light-basis asset (``paintlight.lightbasis``) stores how each pixel's appearance changes with
the light, not a surface model; its normal and albedo maps are derived from it here, by fitting
Lambert's law to the asset's own predictions at the captured light directions. The same function
applied to the photographs is the classic baseline (Woodham 1980) the paper model's maps are
compared against.

Per pixel, with grey intensities :math:`g_k` (the channel mean, linear light) at unit directions
:math:`l_k`, samples that are saturated (:math:`\ge 1`) or in shadow (below ``shadow_fraction``
of the pixel's median) left out with weights :math:`w_k \in \{0, 1\}`:

.. math::
    b = \Big(\sum_k w_k l_k l_k^T\Big)^{-1} \sum_k w_k g_k l_k, \qquad
    N = b / \lVert b\rVert, \qquad
    \rho_c = \frac{\sum_k w_k I_{kc} (N \cdot l_k)}{\sum_k w_k (N \cdot l_k)^2}.

Pixels with fewer than 3 usable samples, or a singular system, get the view axis and zero albedo.
When the lights lie in one plane (an arc), the normal's component out of that plane is held at 0.
"""

from __future__ import annotations

import numpy as np

from paintlight.errors import InputError


def photometric_stereo(stack: np.ndarray, L: np.ndarray, *, shadow_fraction: float = 0.1,
                       saturated: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lambertian normals ``(P, 3)`` and albedo ``(P, C)`` (float32) of a linear stack ``(P, K, C)``.

    Parameters
    ----------
    stack : ndarray (P, K, C)
        Linear intensities, 1.0 = the clip level.
    L : ndarray (K, 3) or (P, K, 3)
        Unit light directions.
    shadow_fraction : float
        A sample darker than this fraction of the pixel's median grey value is a shadow.
    saturated : ndarray (P, K, C) bool, optional
        Default ``stack >= 1``.
    """
    # the (P, K, C) samples in float32 (normals need no more); the 3 x 3 systems in float64
    stack = np.asarray(stack, dtype=np.float32)
    if stack.ndim != 3:
        raise InputError(f"stack must be (P, K, C), got shape {stack.shape}")
    P, K, C = stack.shape
    L = np.asarray(L, dtype=np.float64)
    if L.shape not in ((K, 3), (P, K, 3)):
        raise InputError(f"lights must be ({K}, 3) or ({P}, {K}, 3), got {L.shape}")
    sat = (stack >= 1.0) if saturated is None else np.asarray(saturated, bool)
    g = stack.mean(axis=2)  # (P, K)
    med = np.median(g, axis=1, keepdims=True)
    w = (~sat.any(axis=2)) & (g > shadow_fraction * med)
    shared = L.ndim == 2
    if shared:  # one set of directions for every pixel: the sums over lights are matrix products
        A = (w @ np.einsum("ki,kj->kij", L, L).reshape(K, 9)).reshape(P, 3, 3)
        rhs = (w * g) @ L
    else:
        A = np.einsum("pk,pki,pkj->pij", w, L, L)
        rhs = np.einsum("pk,pk,pki->pi", w, g, L)
    # lights in one plane (an arc rig) leave the normal's component out of that plane unknown: it
    # is held at 0 (the paper's one-angle arc geometry) by a ridge along the plane's normal
    _, sv, vt = np.linalg.svd(L if shared else L.mean(axis=0), full_matrices=False)
    if sv[2] < 0.05 * sv[0]:
        A = A + (np.trace(A, axis1=1, axis2=2) / 3.0)[:, None, None] * np.outer(vt[2], vt[2])
    ok = (w.sum(axis=1) >= 3) & (np.abs(np.linalg.det(A)) > 1e-9)
    A[~ok] = np.eye(3)
    rhs[~ok] = (0.0, 0.0, 1.0)
    b = np.linalg.solve(A, rhs[..., None])[..., 0]
    norm = np.linalg.norm(b, axis=1, keepdims=True)
    N = np.where(norm > 1e-12, b / np.maximum(norm, 1e-12), (0.0, 0.0, 1.0))
    N[N[:, 2] < 0] *= -1.0  # a normal faces the camera
    shade = (N @ L.T if shared else np.einsum("pki,pi->pk", L, N)) * w
    albedo = np.einsum("pkc,pk->pc", stack, shade) / np.maximum(np.sum(shade * shade, axis=1), 1e-12)[:, None]
    albedo[~ok] = 0.0
    return N.astype(np.float32), np.maximum(albedo, 0.0).astype(np.float32)


def angular_error_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit vectors ``a`` and ``b`` (..., 3)."""
    c = np.clip(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(c))
