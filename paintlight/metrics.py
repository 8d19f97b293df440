"""Accuracy metrics in display grey levels, and the shared held-out split.

Every figure the project reports is computed here, so that the evaluation, the benchmarks and the
catalog records agree: predictions are clipped to [0, 1] (the display cannot show more), both sides
are encoded for the capture's colour space and scaled to 8-bit grey levels.
"""

from __future__ import annotations

import numpy as np

from paintlight.color import encode
from paintlight.errors import InputError


def _grey(v: np.ndarray, colorspace: str) -> np.ndarray:
    return 255.0 * encode(np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0), colorspace).astype(np.float64)


def _check_pair(pred, obs):
    pred = np.asarray(pred)
    obs = np.asarray(obs)
    if pred.shape != obs.shape:
        raise InputError(f"prediction shape {pred.shape} does not match observation shape {obs.shape}")
    if pred.size == 0:
        raise InputError("cannot score an empty array")
    return pred, obs


def rms_grey(pred_lin, obs_lin, colorspace: str = "srgb") -> float:
    """RMS difference in 8-bit grey levels over every element.

    .. math:: \\mathrm{RMS} = \\sqrt{\\operatorname{mean}\\left(255\\,e(\\mathrm{clip}(p, 0, 1))
              - 255\\,e(o)\\right)^2}

    with ``e`` the encoding of ``colorspace`` (``"srgb"`` or ``"linear"``). Inputs are linear,
    any matching shapes.
    """
    pred, obs = _check_pair(pred_lin, obs_lin)
    d = _grey(pred, colorspace) - _grey(obs, colorspace)
    return float(np.sqrt(np.mean(d * d)))


def psnr(pred_lin, obs_lin, colorspace: str = "srgb") -> float:
    """Peak signal-to-noise ratio ``20 log10(255 / RMS)`` in dB (capped at 100 dB for RMS = 0)."""
    r = rms_grey(pred_lin, obs_lin, colorspace)
    return 100.0 if r <= 255.0 * 1e-5 else float(20.0 * np.log10(255.0 / r))


def ssim(pred_lin, obs_lin, colorspace: str = "srgb", sigma: float = 1.5) -> float:
    """Mean structural similarity (Wang et al. 2004) on grey-level images.

    Parameters
    ----------
    pred_lin, obs_lin : ndarray
        Linear images: ``(H, W)``, ``(H, W, C)`` or a stack ``(K, H, W, C)``. SSIM is computed per
        image and channel with a Gaussian window (``sigma`` pixels, truncated at 3.5 sigma, the
        reference implementation's 11 x 11 window) and averaged.

    Notes
    -----
    .. math:: \\mathrm{SSIM} = \\frac{(2\\mu_x\\mu_y + c_1)(2\\sigma_{xy} + c_2)}
              {(\\mu_x^2 + \\mu_y^2 + c_1)(\\sigma_x^2 + \\sigma_y^2 + c_2)},
              \\quad c_1 = (0.01 \\cdot 255)^2, \\; c_2 = (0.03 \\cdot 255)^2.
    """
    from scipy.ndimage import gaussian_filter

    pred, obs = _check_pair(pred_lin, obs_lin)
    if pred.ndim == 2:
        pred, obs = pred[None, :, :, None], obs[None, :, :, None]
    elif pred.ndim == 3:
        pred, obs = pred[None], obs[None]
    elif pred.ndim != 4:
        raise InputError(f"ssim wants (H, W), (H, W, C) or (K, H, W, C) images, got shape {pred.shape}")
    x = _grey(pred, colorspace)
    y = _grey(obs, colorspace)
    sig = (0.0, sigma, sigma, 0.0)

    def blur(a):
        return gaussian_filter(a, sig, mode="reflect", truncate=3.5)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(np.mean(s))


def holdout_split(K: int, every: int = 6, first: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """The shared held-out protocol: test lights ``first, first + every, ...``; train on the rest.

    Returns
    -------
    train_idx, test_idx : int arrays (sorted)

    Examples
    --------
    >>> holdout_split(15)[1].tolist()
    [2, 8, 14]
    """
    if K < 1 or every < 1 or first < 0:
        raise InputError(f"holdout_split needs K >= 1, every >= 1, first >= 0 (got {K}, {every}, {first})")
    k = np.arange(K)
    test = (k >= first) & ((k - first) % every == 0)
    return k[~test], k[test]
