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
    """Encode linear light in [0, 1] (clipped) to sRGB values in [0, 1], float32.

    Notes
    -----
    .. math:: v = 12.92 L \\; (L \\le 0.0031308), \\quad 1.055 L^{1/2.4} - 0.055 \\; \\text{otherwise}

    Every operation is in float32, in place on two arrays of the input's size: the metrics encode
    samples of tens of MB many times over (a component count's error curve, 17 encodings of a
    20,000-pixel sample), and each further temporary was fresh memory on a first call.
    """
    v = np.asarray(v)
    out = np.clip(v, 0.0, 1.0, out=np.empty(v.shape, np.float32), dtype=np.float32, casting="same_kind")
    low = out <= 0.0031308
    high = np.maximum(out, np.float32(0.0031308), out=np.empty_like(out))
    np.power(high, np.float32(1 / 2.4), out=high)
    high *= np.float32(1.055)
    high -= np.float32(0.055)
    out *= np.float32(12.92)
    np.copyto(out, high, where=~low)
    return out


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
