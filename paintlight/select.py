"""How much model a pixel needs: information criteria for diffuse-only versus diffuse + lobe.

The Bayesian information criterion of a least-squares fit with Gaussian noise is

.. math:: \\mathrm{BIC} = N \\ln\\left(\\frac{\\mathrm{RSS} + N \\sigma_0^2}{N}\\right) + k \\ln N

with N the number of uncensored samples (lights x channels), k the number of free parameters and
``sigma_0`` a noise floor. The floor keeps the criterion meaningful for nearly noise-free data
(8-bit quantisation alone is about 1e-3 in linear units): without it two exact fits would be told
apart by rounding error. The richer model is kept only when its drop in ``N ln RSS`` exceeds
``(k_full - k_diffuse) ln N``, about 19 for RGB and 43 lights: a lobe fitted to noise alone almost
never pays for its four extra parameters.
"""

from __future__ import annotations

import numpy as np

#: default noise floor sigma_0 of :func:`bic`, linear intensity units
noise_floor_default = 2e-3


def bic(rss, n, k, noise_floor: float = noise_floor_default) -> np.ndarray:
    """Per-pixel BIC (float64) from residual sum of squares ``rss``, sample count ``n``, ``k`` params."""
    rss = np.asarray(rss, dtype=np.float64)
    n = np.maximum(np.asarray(n, dtype=np.float64), 1.0)
    return n * np.log((np.maximum(rss, 0.0) + n * noise_floor**2) / n) + k * np.log(n)


def keep_threshold(rss_diffuse, n, k_diffuse, k_lobe, noise_floor: float = noise_floor_default):
    """The lobe cost below which :func:`choose_lobe` keeps the lobe (float64, per pixel).

    :func:`bic` solved for the lobe's residual sum of squares:

    .. math:: \\mathrm{RSS}_\\ell < (\\mathrm{RSS}_d + N \\sigma_0^2)
              \\exp\\left(-\\frac{(k_\\ell - k_d) \\ln N}{N}\\right) - N \\sigma_0^2

    Negative where no lobe can pay for its parameters. The paper fit's lobe LM aims at it
    (``paintlight._kernel.Search.lobe_goal``).
    """
    n = np.maximum(np.asarray(n, dtype=np.float64), 1.0)
    floor = n * noise_floor**2
    rss = np.maximum(np.asarray(rss_diffuse, dtype=np.float64), 0.0)
    return (rss + floor) * np.exp(-(k_lobe - k_diffuse) * np.log(n) / n) - floor


def choose_lobe(rss_diffuse, rss_lobe, n, k_diffuse, k_lobe, noise_floor: float = noise_floor_default):
    """True where the lobe model's BIC is lower than the diffuse-only model's (keep the lobe)."""
    return bic(rss_lobe, n, k_lobe, noise_floor) < bic(rss_diffuse, n, k_diffuse, noise_floor)
