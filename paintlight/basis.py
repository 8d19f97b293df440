"""The light bases of the linear models: PTM and HSH, one definition for every engine.

``ptm_terms`` and ``hsh_terms`` take the components of unit light directions and return the tuple
of basis values. They are self-contained (numba compiles only what they call) and written in
arithmetic that means the same on numpy arrays (``paintlight.models.linear``, the light-basis
models, the PTM export) and on scalars (the numba engine compiles these very functions), so the
engines cannot drift apart. The web viewer's copy is tied to them by the browser tests.

PTM (Malzbender, Gelb and Wolters 2001), with ``(l_u, l_v) = (L_x, L_y)``:

.. math:: B(L) = (l_u^2, l_v^2, l_u l_v, l_u, l_v, 1)

HSH (Gautron, Krivanek, Pattanaik and Bouatouch 2004), ``phi = atan2(L_y, L_x)``,
``t = cos(theta) = L_z`` clipped to [0, 1], ``w = sqrt(t - t^2)``:

.. math::
   H_0 = 1/\\sqrt{2\\pi},\\; H_1 = \\sqrt{6/\\pi}\\cos\\phi\\, w,\\; H_2 = \\sqrt{3/(2\\pi)}(2t - 1),\\;
   H_3 = \\sqrt{6/\\pi}\\sin\\phi\\, w

and for order 3 additionally

.. math::
   H_4 = \\sqrt{30/\\pi}\\cos 2\\phi\\,(t^2 - t),\\; H_5 = \\sqrt{30/\\pi}\\cos\\phi\\,(2t-1) w,\\;
   H_6 = \\sqrt{5/(2\\pi)}(1 - 6t + 6t^2),\\; H_7 = \\sqrt{30/\\pi}\\sin\\phi\\,(2t-1) w,\\;
   H_8 = \\sqrt{30/\\pi}\\sin 2\\phi\\,(t^2 - t)

(the normalisation of the RTI tools, so that coefficients are interchangeable with theirs).
``cos phi`` and ``sin phi`` are ``L_x / r`` and ``L_y / r`` with ``r = |(L_x, L_y)|``, and
(1, 0) at ``r = 0`` (``atan2(0, 0) = 0``).
"""

from __future__ import annotations

import numpy as np


def ptm_terms(lx, ly, lz):
    """The six PTM basis values of light ``(lx, ly, lz)`` (``lz`` unused)."""
    return (lx * lx, ly * ly, lx * ly, lx, ly, 1.0 + 0.0 * lx)


def hsh_terms(lx, ly, lz):
    """The nine HSH basis values of order 3; order 2 is the first four."""
    t = np.minimum(np.maximum(lz, 0.0), 1.0)
    r = np.sqrt(lx * lx + ly * ly)
    flat = r <= 0.0
    cp = lx / (r + flat * 1.0) + flat * 1.0
    sp = ly / (r + flat * 1.0)
    w = np.sqrt(np.maximum(t - t * t, 0.0))
    c30 = np.sqrt(30 / np.pi)
    return (
        1.0 / np.sqrt(2 * np.pi) + 0.0 * t,
        np.sqrt(6 / np.pi) * cp * w,
        np.sqrt(3 / (2 * np.pi)) * (2 * t - 1),
        np.sqrt(6 / np.pi) * sp * w,
        c30 * (cp * cp - sp * sp) * (t * t - t),
        c30 * cp * (2 * t - 1) * w,
        np.sqrt(5 / (2 * np.pi)) * (1 - 6 * t + 6 * t * t),
        c30 * sp * (2 * t - 1) * w,
        c30 * (2.0 * sp * cp) * (t * t - t),
    )


def _stacked(terms, L, n: int) -> np.ndarray:
    L = np.asarray(L, dtype=np.float64)
    return np.stack(terms(L[..., 0], L[..., 1], L[..., 2])[:n], axis=-1)


def ptm_basis(L) -> np.ndarray:
    """PTM basis ``(..., K, 6)`` float64 for unit directions ``L`` (..., K, 3)."""
    return _stacked(ptm_terms, L, 6)


def hsh_basis(L, order: int) -> np.ndarray:
    """HSH basis ``(..., K, order**2)`` float64 (order 2 or 3) for unit directions ``L``."""
    if order not in (2, 3):
        raise ValueError(f"HSH order must be 2 or 3, got {order}")
    return _stacked(hsh_terms, L, order * order)
