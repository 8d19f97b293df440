"""Compile the numba kernels ahead of use: ``python -m paintlight.warm`` (``make install`` runs it).

The kernels are compiled with ``cache=True`` into the package's ``__pycache__``; a fit of a few
pixels per call signature the pipeline uses (RGB and grey, shared and per-pixel light directions,
distant and per-pixel view directions, every model, the paper family's fused residual, and
the table decoding of 8- and 16-bit tiles) fills that cache, so the first ``workflow run``
after installing does not wait for the compiler.
Without numba this does nothing.
"""

from __future__ import annotations

import numpy as np


def compile_kernels() -> int:
    """Fit tiny stacks through every numba entry point; returns the number of fits run (0 without numba)."""
    from paintlight import _kernel
    from paintlight.models import get_model

    if _kernel.NUMBA is None:
        return 0
    rng = np.random.default_rng(0)
    P, K = 8, 12
    ang = np.radians(np.linspace(-50, 50, K))
    arc = np.stack([np.sin(ang), np.zeros(K), np.cos(ang)], axis=1)
    dome = np.stack([np.sin(ang) * 0.6, np.cos(ang) * 0.6, np.full(K, 0.8)], axis=1)
    dome /= np.linalg.norm(dome, axis=1, keepdims=True)
    runs = 0
    for C in (3, 1):
        stack = rng.uniform(0.05, 0.9, size=(P, K, C)).astype(np.float32)
        for lights in (arc, dome):
            rig = "arc" if lights is arc else "dome"
            per_pixel = np.ascontiguousarray(np.broadcast_to(lights, (P, K, 3)))
            for L in (lights, per_pixel):
                for V in (None, np.array([0.0, 0.1, 0.99]), np.tile([0.0, 0.1, 0.99], (P, 1))):
                    for name in ("auto", "paper", "diffuse"):
                        get_model(name, rig=rig).fit_residual(stack, L, V=V)
                        runs += 1
                for name in ("ptm", "hsh2", "hsh3"):
                    get_model(name).fit(stack, L)
                    runs += 1
    for dtype in (np.uint8, np.uint16):
        raw = np.arange(16, dtype=dtype)
        _kernel.NUMBA.decode_by_table(raw, np.zeros(np.iinfo(dtype).max + 1, np.float32), 255.0,
                                      np.empty(16, np.float32), np.empty(16, bool))
        runs += 1
    return runs


if __name__ == "__main__":
    compile_kernels()
