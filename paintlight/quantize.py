r"""Compact storage of residual coefficient planes: 8- or 16-bit integers with a scale and bias.

Each plane m (one residual component) is stored as ``q = clip(rint((c - bias_m) / scale_m), 0,
2^b - 1)`` and read back as ``c' = q * scale_m + bias_m`` (:class:`paintlight.asset.QuantizedPlanes`).
Values beyond the clamp range (rare outliers: specular glints, deep cast shadows) are clamped.

The pipeline is tiled, so the scale and bias must be known before any tile is quantised, without
an extra pass over the painting. Two sources, both available after the PCA reduction:

- :func:`scale_bias_from_bounds`: the range every pixel's coefficient is known to lie in, from the
  per-feature extremes the PCA state tracks (``ResidualBasis.coeff_lo``/``coeff_hi``): nothing is
  clamped. The default, because residual coefficients are heavy-tailed (a cast shadow is a large
  coefficient on a few pixels), so a clamp costs more than a coarser step;
- :func:`scale_bias_from_variances`: ``+-z * sqrt(variance_m)`` from the PCA itself (coefficients
  have mean 0 over the painting, by construction);
- :func:`scale_bias_from_sample`: the range that minimises clamping plus rounding error on the
  coefficients of a uniform pixel sample (:class:`paintlight.residual.PixelSample`); it follows
  the heavy tails of residual coefficients (a cast shadow is a large coefficient on few pixels),
  and is the better rule for 8 bits.

Notes
-----
Rounding error is uniform on ``[-scale/2, scale/2]``, so its variance is ``scale^2 / 12`` per plane
and the linear error it adds to a render at light l is about
:math:`\sqrt{\sum_m (s_m^2/12)\, u_m(l)^2}` (unit-norm components spread this over the lights).
"""

from __future__ import annotations

import numpy as np

from paintlight.asset import QuantizedPlanes
from paintlight.errors import InputError

#: default clamp of the variance rule, in standard deviations, by bits
DEFAULT_Z = {8: 8.0, 16: 16.0}


def _levels(bits: int) -> int:
    if bits not in (8, 16):
        raise InputError(f"coefficient bits must be 8 or 16, got {bits}")
    return (1 << bits) - 1


def _dtype(bits: int):
    return np.uint8 if bits == 8 else np.uint16


def _finish(lo: np.ndarray, hi: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    span = hi - lo
    # A constant plane: any positive scale reproduces it exactly through the bias.
    scale = np.where(span > 0, span / levels, 1.0)
    return scale.astype(np.float32), lo.astype(np.float32)


def scale_bias_from_bounds(lo: np.ndarray, hi: np.ndarray, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """Scale and bias covering ``[lo_m, hi_m]`` per plane: nothing inside is clamped.

    With ``ResidualBasis.coeff_lo`` / ``coeff_hi`` (bounds that hold for every pixel, from the
    PCA reduction alone) this is the default rule: residual coefficients are heavy-tailed (a cast
    shadow is a large coefficient on a few pixels), so any clamp learnt from a sample or from the
    variances cuts the pixels that need the residual most. Measured on the synthetic oil with
    relief 3 (render difference against float coefficients, grey levels RMS): this rule 0.50
    (8 bit) / 0.002 (16 bit); the true per-plane minimum and maximum (not knowable without an extra
    pass) 0.22 / 0.001; the error-minimising range of a 5 % sample 1.25 / 0.82.
    """
    lo = np.asarray(lo, dtype=np.float64).reshape(-1)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1)
    if lo.shape != hi.shape or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
        raise InputError("coefficient bounds must be finite with lo <= hi, one pair per plane")
    return _finish(lo, hi, _levels(bits))


def scale_bias_from_variances(
    variances: np.ndarray, bits: int, z: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Scale and bias covering ``[-z sigma_m, +z sigma_m]`` per plane (coefficients have mean 0).

    Parameters
    ----------
    variances : ndarray, (M,)
        ``ResidualBasis.variances`` (the mean squared coefficient of each plane).
    bits : {8, 16}
    z : float, optional
        Clamp in standard deviations; default :data:`DEFAULT_Z` for ``bits`` (8 for 8 bits, 16
        for 16 bits). Residual coefficients are heavy-tailed (a cast shadow is a large
        coefficient on a few pixels), and clamping them costs far more than a coarser step, so
        ``z`` is wide; with 16 bits the step stays fine even so.

    Returns
    -------
    scale, bias : ndarray, float32, (M,)
    """
    levels = _levels(bits)
    z = DEFAULT_Z[bits] if z is None else z
    if not z > 0:
        raise InputError(f"z must be positive, got {z}")
    sigma = np.sqrt(np.clip(np.asarray(variances, dtype=np.float64), 0.0, None))
    return _finish(-z * sigma, z * sigma, levels)


# Candidate clamp quantiles for the error-minimising rule (each end separately).
_QUANTILES = np.array([0.0, 1e-6, 3e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2])


def scale_bias_from_sample(
    sample: np.ndarray, bits: int, clip_quantile: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    r"""Scale and bias per plane from a sample of coefficients.

    Parameters
    ----------
    sample : ndarray, (..., M)
        Coefficients of a uniform pixel sample (or of the whole painting when it fits in memory).
    bits : {8, 16}
    clip_quantile : float, optional
        Clamp at the ``clip_quantile`` and ``1 - clip_quantile`` quantiles of each plane, in
        ``[0, 0.5)``. Default ``None``: choose the range that minimises the expected squared
        error on the sample,

        .. math:: \operatorname{mean}\big((c - \mathrm{clamp}(c, lo, hi))^2\big)
                  + \frac{1}{12}\Big(\frac{hi - lo}{2^b - 1}\Big)^2,

        over ``lo``, ``hi`` at the sample quantiles :data:`_QUANTILES` (each end separately):
        clamping error against rounding error. Each component has unit norm over the lights,
        so this is also the mean squared linear error the plane adds to renders.
    """
    levels = _levels(bits)
    x = np.asarray(sample, dtype=np.float32)
    if x.ndim < 1:
        raise InputError("coefficient sample must have a trailing plane axis")
    x = x.reshape(-1, x.shape[-1]).astype(np.float64)
    if x.shape[0] == 0:
        raise InputError("coefficient sample is empty")
    if clip_quantile is not None:
        if not 0 <= clip_quantile < 0.5:
            raise InputError(f"clip quantile must be in [0, 0.5), got {clip_quantile}")
        lo, hi = np.quantile(x, [clip_quantile, 1.0 - clip_quantile], axis=0)
        return _finish(lo, hi, levels)
    los = np.quantile(x, _QUANTILES, axis=0)  # (Q, M)
    his = np.quantile(x, 1.0 - _QUANTILES, axis=0)
    best = np.full(x.shape[1], np.inf)
    lo_best, hi_best = los[0].copy(), his[0].copy()
    # Clamping error splits into the two ends; sweep all Q x Q pairs (Q = 10), vectorised over planes.
    below = np.stack([np.mean(np.square(np.minimum(x - lo, 0.0)), axis=0) for lo in los])  # (Q, M)
    above = np.stack([np.mean(np.square(np.maximum(x - hi, 0.0)), axis=0) for hi in his])
    for i in range(len(_QUANTILES)):
        for j in range(len(_QUANTILES)):
            step = (his[j] - los[i]) / levels
            cost = below[i] + above[j] + step * step / 12.0
            better = cost < best
            best = np.where(better, cost, best)
            lo_best = np.where(better, los[i], lo_best)
            hi_best = np.where(better, his[j], hi_best)
    return _finish(lo_best, hi_best, levels)


def quantize(
    coeffs: np.ndarray,
    bits: int,
    scale: np.ndarray | None = None,
    bias: np.ndarray | None = None,
    clip_quantile: float | None = None,
) -> QuantizedPlanes:
    """Quantise coefficient planes ``(..., M)`` to ``bits`` (8 or 16) with per-plane scale and bias.

    Parameters
    ----------
    coeffs : ndarray, (..., M)
        Float coefficients (usually ``(H, W, M)`` or one tile of it).
    bits : {8, 16}
    scale, bias : ndarray, (M,), optional
        The plane mapping ``value = q * scale + bias``; tiles of one painting must share them
        (from :func:`scale_bias_from_variances` or :func:`scale_bias_from_sample`). If omitted,
        they are computed from ``coeffs`` itself by :func:`scale_bias_from_sample` with
        ``clip_quantile`` (default: the error-minimising range).

    Returns
    -------
    QuantizedPlanes
        ``q`` uint8 or uint16 with the shape of ``coeffs``; values outside the range are clamped.
    """
    levels = _levels(bits)
    x = np.asarray(coeffs, dtype=np.float32)
    if x.ndim < 1:
        raise InputError("coefficients must have a trailing plane axis")
    M = x.shape[-1]
    if (scale is None) != (bias is None):
        raise InputError("give both scale and bias, or neither")
    if scale is None:
        if x.size == 0:
            scale, bias = np.ones(M, np.float32), np.zeros(M, np.float32)
        else:
            scale, bias = scale_bias_from_sample(x, bits, clip_quantile)
    scale = np.asarray(scale, dtype=np.float32).reshape(-1)
    bias = np.asarray(bias, dtype=np.float32).reshape(-1)
    if scale.shape != (M,) or bias.shape != (M,):
        raise InputError(
            f"scale and bias must have {M} values (one per plane), got {scale.shape} and {bias.shape}"
        )
    if not (np.all(np.isfinite(scale)) and np.all(scale > 0) and np.all(np.isfinite(bias))):
        raise InputError("scale must be finite and positive, bias finite")
    if not np.all(np.isfinite(x)):
        raise InputError("coefficients contain NaN or infinity")
    # in place after the first step: one float temporary of the tile's planes, not three
    q = np.subtract(x, bias, dtype=np.float32)
    q /= scale
    np.rint(q, out=q)
    np.clip(q, 0, levels, out=q)
    return QuantizedPlanes(q.astype(_dtype(bits)), scale, bias)


def dequantize(planes: QuantizedPlanes) -> np.ndarray:
    """Float32 coefficients ``q * scale + bias``."""
    return planes.dequantize()


def per_pixel_bytes(layout) -> int:
    r"""Uncompressed bytes one pixel takes in arrays of shape ``(H, W, *trailing)``.

    :math:`\sum_a \text{itemsize}(a) \cdot \prod \text{trailing}(a)`: the one definition of
    bytes per pixel, which ``catalog.store`` applies to every version at its stored dtypes (the
    figure every record, query and evaluation reports, for every method alike).

    Parameters
    ----------
    layout : iterable of (trailing, dtype)
        One entry per per-pixel array (parameter maps, coefficient planes ``(M,)``).
    """
    return sum(np.dtype(dt).itemsize * int(np.prod(trailing, dtype=np.int64)) for trailing, dt in layout)
