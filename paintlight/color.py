"""Colour encodings: the one place sRGB is decoded and encoded.

Fitting, residuals and rendering work in linear light (physical reflectance adds linearly);
grey-level metrics and display images are sRGB-encoded 8-bit, as the photographs are.
"""

from __future__ import annotations

import numpy as np


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    """Decode sRGB values in [0, 1] to linear light (IEC 61966-2-1), float32.

    Notes
    -----
    .. math:: L = v / 12.92 \\; (v \\le 0.04045), \\quad ((v + 0.055) / 1.055)^{2.4} \\; \\text{otherwise}
    """
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((np.maximum(v, 0.04045) + 0.055) / 1.055) ** 2.4).astype(
        np.float32
    )


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    """Encode linear light in [0, 1] (clipped) to sRGB values in [0, 1], float32."""
    v = np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)
    return np.where(
        v <= 0.0031308, v * 12.92, 1.055 * np.power(np.maximum(v, 0.0031308), 1 / 2.4) - 0.055
    ).astype(np.float32)


def encode(v: np.ndarray, colorspace: str) -> np.ndarray:
    """Linear [0, 1] to display values in [0, 1] for ``colorspace`` (``"srgb"`` or ``"linear"``)."""
    if colorspace == "srgb":
        return linear_to_srgb(v)
    return np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)


def decode(v: np.ndarray, colorspace: str) -> np.ndarray:
    """Display values in [0, 1] to linear for ``colorspace``."""
    if colorspace == "srgb":
        return srgb_to_linear(v)
    return np.asarray(v, dtype=np.float32)


def to_uint8(display: np.ndarray) -> np.ndarray:
    """Display values in [0, 1] to 8-bit with rounding."""
    return np.clip(np.rint(np.asarray(display, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
