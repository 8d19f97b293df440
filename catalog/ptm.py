r"""Export an asset as an RGB Polynomial Texture Map (PTM 1.2), for RTIViewer, relight and friends.

A PTM (Malzbender, Gelb and Wolters, 2001) stores, per pixel and colour channel, six coefficients
of a biquadratic in the projected light direction :math:`(l_u, l_v)`:

.. math:: I(l_u, l_v) = a_0 l_u^2 + a_1 l_v^2 + a_2 l_u l_v + a_3 l_u + a_4 l_v + a_5

in 8-bit display units (0..255). Our assets carry a richer model (Phong lobe, residual), so the
export is a *refit*: the asset is rendered (``paintlight.render.relight``) at the capture's own
lights, encoded for display like the photographs a PTM fitter would have seen, and the six
coefficients are fitted by least squares against the nominal light directions (the same
pseudo-inverse for every pixel).

File layout (``PTM_FORMAT_RGB``, uncompressed; the HP Labs "PTM File Format 1.2" note)
------------------------------------------------------------------------------------
ASCII header lines, each ending in ``\n``::

    PTM_1.2
    PTM_FORMAT_RGB
    <width>
    <height>
    <scale_0> ... <scale_5>      six floats
    <bias_0> ... <bias_5>        six integers

then binary: three blocks (red, green, blue); each block holds the rows from the *bottom* of the
image to the top, each row the pixels left to right, each pixel six bytes :math:`q_0..q_5`. A
reader recovers :math:`a_i = (q_i - \text{bias}_i) \cdot \text{scale}_i`. Scale and bias are per
coefficient index, shared by the three channels.

``(l_u, l_v)`` are the x (right) and y (up) components of the unit light direction, which is the
PTM convention with its origin at the bottom-left corner (hence rows bottom to top).

Two choices a PTM forces
------------------------
- A PTM has one light direction for the whole image. For captures with light *positions* the
  asset is rendered at each position (per-pixel directions, paper eq. 1) and the fit uses the
  nominal direction from the painting's centre, which is what a PTM viewer will be given.
- On an arc rig every light has ``l_v = c l_u``, so the six coefficients are not determined off the
  arc; the pseudo-inverse gives the minimum-norm fit, exact along the arc, smooth elsewhere.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from paintlight.asset import Asset
from paintlight.basis import ptm_basis
from paintlight.color import encode
from paintlight.errors import InputError

N_COEF = 6
#: pixels rendered per block: the K-light stack of a block is K * BLOCK_PIXELS * C float32
#: (43 lights: 135 MB); larger blocks mean fewer per-light set-ups in paintlight.render
BLOCK_PIXELS = 1 << 18


def _ptm_setup(asset: Asset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # (nominal unit directions (K, 3), pseudo-inverse (6, K), lights in the capture's convention)
    dirs = np.asarray(asset.light_dirs, dtype=np.float64)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    K = dirs.shape[0]
    if K < N_COEF:
        raise InputError(f"a PTM needs at least {N_COEF} lights to fit, the asset has {K}")
    # An arc rig has lv = c * lu for every light, so the biquadratic is not determined off the
    # arc: the pseudo-inverse gives the minimum-norm fit, which still reproduces the arc.
    pinv = np.linalg.pinv(ptm_basis(dirs))  # (6, K)
    if asset.light_kind == "positions" and asset.light_positions_mm is not None:
        lights = np.asarray(asset.light_positions_mm, dtype=np.float64)
    else:
        lights = dirs
    return dirs, pinv, lights


def _fit_rows(asset: Asset, r0: int, r1: int, pinv: np.ndarray, lights: np.ndarray) -> np.ndarray:
    # PTM coefficients (r1 - r0, W, 3, 6) of rows r0:r1: the K renders of the band, then one solve
    from paintlight import render

    stack = None
    for k in range(lights.shape[0]):
        img = render.relight(asset, lights[k], rows=slice(r0, r1))  # (h, W, C) linear
        disp = 255.0 * encode(img, asset.colorspace)
        if stack is None:
            stack = np.empty((lights.shape[0],) + disp.shape, dtype=np.float32)
        stack[k] = disp
    a = np.einsum("ik,khwc->hwci", pinv, stack.astype(np.float64))  # (h, W, C, 6)
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    return a.astype(np.float32)


def _row_blocks(H: int, W: int, block_pixels: int):
    rows_per = max(1, block_pixels // max(W, 1))
    for r0 in range(0, H, rows_per):
        yield r0, min(H, r0 + rows_per)


def fit_ptm(asset: Asset, *, block_pixels: int = BLOCK_PIXELS) -> tuple[np.ndarray, np.ndarray]:
    """Float PTM coefficients of ``asset``: ``(H, W, 3, 6)`` in 0..255 display units, and the lights.

    Returns
    -------
    coef : ndarray float32 (H, W, 3, 6)
        Per pixel and channel (grey assets repeat their one channel), the least-squares
        biquadratic through the asset's display values at the capture's lights.
    dirs : ndarray float64 (K, 3)
        The nominal unit light directions the fit used.
    """
    H, W = asset.shape
    dirs, pinv, lights = _ptm_setup(asset)
    coef = np.empty((H, W, 3, N_COEF), dtype=np.float32)
    for r0, r1 in _row_blocks(H, W, block_pixels):
        coef[r0:r1] = _fit_rows(asset, r0, r1, pinv, lights)
    return coef, dirs


def quantize_ptm(coef: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bytes, scales and integer biases with ``a = (q - bias) * scale`` per coefficient index.

    ``scale_i = (max_i - min_i) / 254`` leaves half a step of slack at both ends, so rounding the
    bias to an integer never clips.
    """
    flat = coef.reshape(-1, N_COEF).astype(np.float64)
    lo, hi = flat.min(axis=0), flat.max(axis=0)
    scale = np.maximum((hi - lo) / 254.0, 1e-6)
    bias = np.rint(-lo / scale).astype(np.int64)
    q = np.clip(np.rint(coef / scale + bias), 0, 255).astype(np.uint8)
    return q, scale.astype(np.float32), bias


def write_ptm(path, q: np.ndarray, scale: np.ndarray, bias: np.ndarray) -> None:
    """Write ``q (H, W, 3, 6)`` uint8 with its scales and biases as a PTM_FORMAT_RGB file."""
    H, W = q.shape[:2]
    header = "PTM_1.2\nPTM_FORMAT_RGB\n{w}\n{h}\n{s}\n{b}\n".format(
        w=W, h=H,
        s=" ".join(f"{float(x):.6g}" for x in scale),
        b=" ".join(str(int(x)) for x in bias),
    )
    # (H, W, 3, 6) -> (3, H, W, 6), rows bottom to top
    body = np.ascontiguousarray(q.transpose(2, 0, 1, 3)[:, ::-1])
    with open(Path(path), "wb") as f:
        f.write(header.encode("ascii"))
        f.write(body.tobytes())


def _header(W: int, H: int, scale, bias) -> bytes:
    return "PTM_1.2\nPTM_FORMAT_RGB\n{w}\n{h}\n{s}\n{b}\n".format(
        w=W, h=H,
        s=" ".join(f"{float(x):.6g}" for x in scale),
        b=" ".join(str(int(x)) for x in bias),
    ).encode("ascii")


def export_ptm(asset: Asset, path, *, progress=None, block_pixels: int = BLOCK_PIXELS) -> dict:
    """Refit ``asset`` as an RGB PTM 1.2 and write it to ``path``, in bounded memory.

    The scale written to the header is the float32 value printed with 6 significant digits; the
    bytes are quantised against exactly that printed value, so a reader decodes what was meant.

    Two passes over bands of rows: the first fits each band and keeps only the range of every
    coefficient index (the scales and biases need the whole painting's range); the second fits
    the band again, quantises it and writes its bytes at their place in each channel's block
    (rows bottom to top), so neither the float coefficients nor the bytes of the whole painting
    are ever held. The result is the file :func:`quantize_ptm` and :func:`write_ptm` give for
    :func:`fit_ptm`'s coefficients.

    Parameters
    ----------
    progress : callable, optional
        ``progress(stage, done_rows, total_rows)``.

    Returns
    -------
    dict
        ``width``, ``height`` and ``quantisation_rms``: grey levels between the float biquadratic
        and the written 8-bit coefficients, at the capture's lights.
    """
    H, W = asset.shape
    dirs, pinv, lights = _ptm_setup(asset)
    blocks = list(_row_blocks(H, W, block_pixels))
    lo = np.full(N_COEF, np.inf)
    hi = np.full(N_COEF, -np.inf)
    for r0, r1 in blocks:
        flat = _fit_rows(asset, r0, r1, pinv, lights).reshape(-1, N_COEF).astype(np.float64)
        lo, hi = np.minimum(lo, flat.min(axis=0)), np.maximum(hi, flat.max(axis=0))
        if progress is not None:
            progress("ptm ranges", r1, H)
    scale = np.maximum((hi - lo) / 254.0, 1e-6)
    bias = np.rint(-lo / scale).astype(np.int64)
    scale = np.array([float(f"{float(x):.6g}") for x in scale.astype(np.float32)])
    header = _header(W, H, scale, bias)
    A = ptm_basis(dirs)
    sq = 0.0
    row_bytes = W * N_COEF
    with open(Path(path), "wb") as f:
        f.write(header)
        f.truncate(len(header) + 3 * H * row_bytes)
        for r0, r1 in blocks:
            coef = _fit_rows(asset, r0, r1, pinv, lights)
            q = np.clip(np.rint(coef / scale + bias), 0, 255).astype(np.uint8)  # (h, W, 3, 6)
            for c in range(3):
                # file rows run bottom to top: rows r0..r1-1 are file rows H-r1..H-1-r0, reversed
                f.seek(len(header) + c * H * row_bytes + (H - r1) * row_bytes)
                f.write(np.ascontiguousarray(q[::-1, :, c, :]).tobytes())
            deq = (q.astype(np.float64) - bias) * scale
            diff = np.einsum("ki,hwci->hwck", A, deq - coef)
            sq += float(np.sum(diff * diff))
            if progress is not None:
                progress("ptm", r1, H)
    n = H * W * 3 * A.shape[0]
    return {"width": int(W), "height": int(H), "quantisation_rms": float(np.sqrt(sq / n))}
