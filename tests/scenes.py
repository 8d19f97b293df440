"""Synthetic scenes rendered from the kernel's own forward model (helpers for the kernel tests).

Kept here (not in ``paintlight.synth``) so the kernel tests depend only on the kernel: truth is
drawn at random, rendered with ``paintlight.models.paper.render``, noised and clipped at 1.
"""

from __future__ import annotations

import numpy as np

from paintlight.models.paper import LOBE_HALF, render


def arc_lights(n=43, half_span_deg=52.5):
    """``n`` unit directions on an arc in the x-z plane, evenly spaced (the paper's rig)."""
    phi = np.radians(np.linspace(-half_span_deg, half_span_deg, n))
    return np.stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)], axis=1).astype(np.float32)


def dome_lights(elevations=(20, 40, 60, 80), per_ring=(12, 12, 10, 6)):
    """Directions on rings of a dome (elevation in degrees above the painting plane)."""
    out = []
    for j, (e, k) in enumerate(zip(elevations, per_ring, strict=True)):
        az = np.radians(np.arange(k) * 360.0 / k + 15.0 * j)
        el = np.radians(e)
        out.append(np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(k, np.sin(el))], 1))
    return np.concatenate(out).astype(np.float32)


def random_truth(
    P,
    C=3,
    rig="arc",
    seed=0,
    max_tilt_deg=25.0,
    ks_range=(0.0, 0.6),
    n_range=(5.0, 150.0),
    kd_range=(0.1, 0.6),
    lobe=LOBE_HALF,
):
    rng = np.random.default_rng(seed)
    tilt = np.radians(rng.uniform(0, max_tilt_deg, P))
    if rig == "arc":
        az = np.where(rng.random(P) < 0.5, 0.0, np.pi)
    else:
        az = rng.uniform(0, 2 * np.pi, P)
    N = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 1).astype(np.float32)
    return {
        "kd": rng.uniform(*kd_range, (P, C)).astype(np.float32),
        "ks": rng.uniform(*ks_range, (P, 1)).astype(np.float32)
        * rng.uniform(0.7, 1.0, (P, C)).astype(np.float32),
        "normal": N,
        "shininess": np.exp(rng.uniform(np.log(n_range[0]), np.log(n_range[1]), P)).astype(np.float32),
        "lobe": np.full(P, lobe, np.uint8),
    }


def render_capture(truth, L, noise=0.005, seed=1, V=None):
    """Render, add Gaussian noise, clip at the sensor's level 1 -> (stack, saturated)."""
    rng = np.random.default_rng(seed)
    clean = render(truth, L, V)
    noisy = clean + rng.normal(0, noise, clean.shape).astype(np.float32)
    sat = noisy >= 1.0
    return np.clip(noisy, 0.0, 1.0).astype(np.float32), sat, clean
