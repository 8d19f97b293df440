"""The static web bundle: an asset's planes as tiled PNG pyramids plus a manifest and the viewer.

``catalog publish`` writes one folder per asset that any web server, or a file opened from disk,
can show (``catalog/web/viewer.js`` relights it with WebGL 2). Layout::

    DIR/index.html            the viewer page (copied from catalog/web/)
    DIR/viewer.js             the viewer (no third-party code, no network access outside DIR)
    DIR/manifest.json         the bundle description below, for tools and servers
    DIR/manifest.js           the same object as ``window.PAINTLIGHT_MANIFEST = {...};``
    DIR/tiles/<level>/<row>_<col>.js
                              ``paintlightTile("<level>/<row>_<col>", "data:image/png;base64,...");``

Why JavaScript wrappers and not plain PNG or JSON files: a page opened from ``file://`` may load
scripts from its own folder but Chromium refuses to upload ``file://`` images into WebGL
(cross-origin) and refuses ``fetch`` of ``file://`` URLs; a ``data:`` image decoded from a script is
same-origin everywhere. The same files serve over HTTP, so there is one code path.

Planes
------
Every per-pixel value the shader needs is a *scalar channel*: a parameter map component
(``kd[0]``, ``normal[1]``, ``coef[3,2]``, ...) or a residual coefficient. A channel is stored as one
byte (``bits = 8``) or two (``bits = 16``, high byte then low byte) of a plane, and decoded as

.. math:: t = q / (2^{bits} - 1), \\qquad v = \\mathrm{bias} + \\mathrm{scale} \\cdot T^{-1}(t)

where ``T`` is the identity (``transfer = "linear"``) or the sRGB encoding (``"srgb"``: spends the
8 bits where a display needs them, on dark diffuse colours); or, for ``transfer = "log"``,
:math:`v = \\mathrm{bias} \\cdot (e^{\\mathrm{scale} \\cdot t} - 1)` (``bias`` is the knee below
which steps are absolute): specular colours of fitted assets are heavy-tailed (a sharp lobe with a
large exponent is fitted with a colour of 1e5 whose peak is never seen), and a linear scale set
by such an outlier would erase every ordinary value. Bytes are packed three to a layer
(RGB, no alpha: browsers may premultiply alpha and lose the colour bytes); the layers of one tile
are stacked vertically into one PNG, which the viewer uploads as a ``TEXTURE_2D_ARRAY``.

Residual coefficients keep their stored quantisation exactly (``q * scale + bias`` with the
asset's own integers), so the browser sees the same numbers ``paintlight.render`` does.

Light-basis assets
------------------
An asset of the light-basis family (``asset.light_model`` is set: ``lightpca``, ``rbf`` and the
classic ``ptm``, ``hsh2``, ``hsh3`` of :mod:`paintlight.lightbasis`) is published as family
``"light"``: its channels are the M coefficient planes ``q[m]`` of ``params["planes"]``, stored
with the asset's own integers and dequantisation (:math:`q_m = \\mathrm{planes}_m s_m + b_m`, with
``scale = s_m (2^{bits} - 1)`` and ``bias = b_m`` in the channel's terms, so level 0 holds the
stored integers byte for byte), and the manifest's ``light`` object carries what the viewer needs
to evaluate :math:`y(l) = b(l)^T (c_0 + V q)` at any light: the representation ``family``, the
``basis`` (``LightBasis.to_dict``), ``ridge``, ``mean`` :math:`c_0` (n_b x C, row-major),
``components`` :math:`V` (M x n_b x C, row-major) and the planes' ``scale`` :math:`s_m` and
``bias`` :math:`b_m`.

Pyramid
-------
Level 0 is the full image; level ``l + 1`` halves level ``l`` (2 x 2 box mean, the last row or
column repeated for odd sizes; normals renormalised, the lobe flag rounded) until one tile holds
the whole image. Means are taken of the decoded values, so a light-basis level averages the
dequantised coefficients :math:`q` and re-quantises them with the same scale and bias: the
relit display value is linear in :math:`q`, so the box mean of the coefficients relights to the box
mean of the full-resolution display values (before clipping). Tiles are ``tile x tile`` pixels
(the last row and column of tiles are smaller). The viewer loads only the tiles of the level that
matches the zoom and that are on screen.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from paintlight.asset import Asset, QuantizedPlanes
from paintlight.color import linear_to_srgb
from paintlight.errors import InputError

BUNDLE_FORMAT = "paintlight-bundle"
BUNDLE_VERSION = 1
DEFAULT_TILE = 512
WEB_DIR = Path(__file__).parent / "web"
#: files copied from catalog/web into every bundle
VIEWER_FILES = ("index.html", "viewer.js")

PAPER_FAMILY = ("paper", "diffuse", "auto")
#: knee of the "log" transfer: below it steps are absolute (1e-4 linear is 0.3 grey levels at
#: black); above it relative (16 bits over 1e-4 .. 1e6 give 3.5e-4 relative steps)
LOG_KNEE = 1e-4
#: a diffuse colour above this goes to the log transfer too (a display never needs more)
LOG_ABOVE = 4.0


def asset_family(asset: Asset) -> str:
    """Which shader evaluates ``asset``: ``"light"`` for the light-basis family (whatever its
    ``model`` name, ``ptm`` included), else :func:`model_family` of its model."""
    if asset.light_model is not None:
        return "light"
    return model_family(asset.model)


def model_family(model: str) -> str:
    """``"paper"`` (paper, diffuse, auto), ``"ptm"`` or ``"hsh"``: which shader evaluates a
    reflectance model's maps (light-basis assets: :func:`asset_family`)."""
    if model in PAPER_FAMILY:
        return "paper"
    if model == "ptm":
        return "ptm"
    if model in ("hsh2", "hsh3"):
        return "hsh"
    raise InputError(f"the web viewer cannot show model {model!r} (paper, diffuse, auto, ptm, hsh2, hsh3)")


@dataclass
class Channel:
    """One scalar per-pixel value and how it is stored (see the module docstring)."""

    name: str  # "kd[0]", "normal[1]", "coef[3,2]", "res[4]"
    param: str  # parameter map name, or "res" for residual coefficients
    index: tuple  # index into the parameter's trailing axes
    bits: int
    transfer: str = "linear"
    scale: float = 1.0
    bias: float = 0.0
    kind: str = "mean"  # how the pyramid reduces it: "mean", "normal", "round"
    bytes: tuple = ()  # byte positions within the tile's byte planes (hi first)

    def __post_init__(self):
        # the manifest carries float32 values; encode with exactly the numbers the shader decodes with
        self.scale = _f32(self.scale)
        self.bias = _f32(self.bias)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "param": self.param,
            "index": list(self.index),
            "bits": self.bits,
            "transfer": self.transfer,
            "scale": _f32(self.scale),
            "bias": _f32(self.bias),
            "bytes": list(self.bytes),
        }


def _f32(x) -> float:
    """The shortest decimal that reads back as the same float32 (JS ``Math.fround`` agrees)."""
    return float(str(np.float32(x)))


def _f32list(a) -> list:
    return [_f32(x) for x in np.asarray(a, dtype=np.float32).ravel()]


# ---------------------------------------------------------------------------------------------
# Channel plan: which values, how many bits, which transfer


def _band_ranges(a) -> tuple[np.ndarray, np.ndarray]:
    """Per-component min and max of a map ``(H, W, *trailing)``, read a band of rows at a time.

    Maps may be lazy (``catalog.store.LazyMap``): the whole map is never in memory. NaN
    propagates, so :func:`_checked_range` still refuses it.
    """
    H, W = np.shape(a)[:2]
    step = max(1, (1 << 20) // max(1, W))
    lo = hi = None
    for r0 in range(0, H, step):
        v = np.asarray(a[r0:r0 + step], dtype=np.float32)
        blo, bhi = v.min(axis=(0, 1)), v.max(axis=(0, 1))
        lo = blo if lo is None else np.minimum(lo, blo)
        hi = bhi if hi is None else np.maximum(hi, bhi)
    return np.asarray(lo, np.float64), np.asarray(hi, np.float64)


def _checked_range(lo: float, hi: float) -> tuple[float, float]:
    lo, hi = float(lo), float(hi)
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InputError("parameter map holds non-finite values; the asset cannot be published")
    if hi - lo < 1e-12:
        hi = lo + 1.0  # constant plane: any positive scale reproduces it exactly (q = 0)
    return lo, hi


def plan_channels(asset: Asset, precision: str = "standard") -> list[Channel]:
    """The scalar channels of ``asset`` and their storage.

    ``precision="standard"``: diffuse and specular colours in 8 bits with the sRGB transfer (for
    sRGB assets) and everything the shading is sensitive to (normals, shininess, PTM/HSH
    coefficients) in 16 bits; ``"high"``: every parameter in 16 bits. Residual coefficients keep
    their own quantisation either way.
    """
    if precision not in ("standard", "high"):
        raise InputError(f"precision must be 'standard' or 'high', got {precision!r}")
    family = asset_family(asset)
    H, W = asset.shape
    chans: list[Channel] = []
    colour_bits = 16 if precision == "high" else 8
    colour_transfer = "srgb" if asset.colorspace == "srgb" else "linear"

    def require(name: str) -> np.ndarray:
        if name not in asset.params:
            raise InputError(f"asset of model {asset.model!r} has no parameter map {name!r}")
        a = asset.params[name]  # not read here: ranges are gathered band by band
        if np.shape(a)[:2] != (H, W):
            raise InputError(f"parameter map {name!r} has shape {np.shape(a)}, expected ({H}, {W}, ...)")
        return a

    if family == "paper":
        for pname in ("kd", "ks"):
            los, his = (r.reshape(-1) for r in _band_ranges(require(pname)))
            for c in range(los.size):
                lo, hi = _checked_range(los[c], his[c])
                if lo < 0.0:
                    chans.append(Channel(f"{pname}[{c}]", pname, (c,), 16, "linear", hi - lo, lo))
                elif pname == "ks" or hi > LOG_ABOVE:
                    chans.append(Channel(f"{pname}[{c}]", pname, (c,), 16, "log",
                                         float(np.log1p(hi / LOG_KNEE)), LOG_KNEE))
                else:
                    # colours are non-negative: bias 0 keeps the sRGB transfer meaningful
                    chans.append(Channel(f"{pname}[{c}]", pname, (c,), colour_bits, colour_transfer, hi, 0.0))
        n = require("normal")
        if np.shape(n)[2:] != (3,):
            raise InputError(f"parameter map 'normal' must be (H, W, 3), got {np.shape(n)}")
        # two components suffice: the viewer rebuilds z = sqrt(1 - x^2 - y^2) (normals face the camera)
        for c in range(2):
            chans.append(Channel(f"normal[{c}]", "normal", (c,), 16, "linear", 2.0, -1.0, "normal"))
        lo, hi = _checked_range(*_band_ranges(require("shininess")))
        chans.append(Channel("shininess", "shininess", (), 16, "linear", hi - lo, lo))
        require("lobe")
        chans.append(Channel("lobe", "lobe", (), 8, "linear", 255.0, 0.0, "round"))
    elif family == "light":
        planes = require("planes")
        scale, bias = _plane_dequantisation(asset)
        if planes.ndim != 3 or planes.shape[2] != scale.shape[0]:
            raise InputError(f"parameter map 'planes' has shape {planes.shape}, expected ({H}, {W}, "
                             f"{scale.shape[0]}) for the light model's {scale.shape[0]} planes")
        if planes.dtype not in (np.uint8, np.uint16):
            raise InputError(f"parameter map 'planes' must be uint8 or uint16, got {planes.dtype}")
        bits = 8 * planes.dtype.itemsize
        full = 2**bits - 1
        for m in range(planes.shape[2]):
            # t = q / full, so value = q * scale + bias = t * (scale * full) + bias: exact
            chans.append(Channel(f"q[{m}]", "planes", (m,), bits, "linear",
                                 float(scale[m]) * full, float(bias[m])))
    else:
        coef = require("coef")
        if np.ndim(coef) != 4:
            raise InputError(f"parameter map 'coef' must be (H, W, J, C), got {np.shape(coef)}")
        los, his = _band_ranges(coef)
        for j in range(np.shape(coef)[2]):
            for c in range(np.shape(coef)[3]):
                lo, hi = _checked_range(los[j, c], his[j, c])
                chans.append(Channel(f"coef[{j},{c}]", "coef", (j, c), 16, "linear", hi - lo, lo))

    M = asset.n_components
    if M:
        if isinstance(asset.coeffs, QuantizedPlanes):
            q = asset.coeffs
            bits = 8 if q.q.dtype == np.uint8 else 16
            full = 2**bits - 1
            for m in range(M):
                # t = q / full, so value = q * scale + bias = t * (scale * full) + bias: exact
                chans.append(
                    Channel(f"res[{m}]", "res", (m,), bits, "linear",
                            float(q.scale[m]) * full, float(q.bias[m]))
                )
        else:
            if asset.coeffs is None:
                raise InputError("asset keeps residual components but no coefficients")
            los, his = _band_ranges(asset.coeffs)
            for m in range(M):
                lo, hi = _checked_range(los[m], his[m])
                chans.append(Channel(f"res[{m}]", "res", (m,), 16, "linear", hi - lo, lo))

    b = 0
    for ch in chans:
        ch.bytes = tuple(range(b, b + ch.bits // 8))
        b += ch.bits // 8
    return chans


def _plane_dequantisation(asset: Asset) -> tuple[np.ndarray, np.ndarray]:
    """A light-basis asset's plane ``scale`` and ``bias`` (M,) float32, as ``LightBasisModel`` reads them."""
    lm = asset.light_model
    try:
        scale = np.asarray(lm["scale"], dtype=np.float32).reshape(-1)
        bias = np.asarray(lm["bias"], dtype=np.float32).reshape(-1)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"light model has no usable plane scale and bias: {exc}") from None
    if scale.shape != bias.shape:
        raise InputError(f"light model scale has {scale.size} values and bias {bias.size}")
    if not (np.all(np.isfinite(scale)) and np.all(np.isfinite(bias)) and np.all(scale > 0)):
        raise InputError("light model scale must be positive and finite, bias finite")
    return scale, bias


# ---------------------------------------------------------------------------------------------
# Level maps and their encoding


def _reduce2(a: np.ndarray) -> np.ndarray:
    """2 x 2 box mean over the first two axes; odd sizes repeat the last row / column."""
    H, W = a.shape[:2]
    if H % 2:
        a = np.concatenate([a, a[-1:]], axis=0)
    if W % 2:
        a = np.concatenate([a, a[:, -1:]], axis=1)
    h2, w2 = a.shape[0] // 2, a.shape[1] // 2
    a = a.reshape(h2, 2, w2, 2, *a.shape[2:])
    return a.mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def _level0_values(asset: Asset, chans: list[Channel], r0: int = 0, r1: int | None = None) -> np.ndarray:
    """Float32 ``(r1 - r0, W, n_channels)`` of the channel values of rows ``r0:r1`` at full resolution.

    Only those rows of each map are read (maps may be lazy arrays, e.g. zarr).
    """
    H, W = asset.shape
    r1 = H if r1 is None else r1
    out = np.empty((r1 - r0, W, len(chans)), dtype=np.float32)
    res = None
    if asset.n_components:
        c = asset.coeffs
        if isinstance(c, QuantizedPlanes):
            res = c.q[r0:r1].astype(np.float32) * c.scale.astype(np.float32) + c.bias.astype(np.float32)
        else:
            res = np.asarray(c[r0:r1], dtype=np.float32)
    rows = {}
    if any(ch.param == "planes" for ch in chans):
        # dequantised exactly as paintlight.lightbasis.LightBasisModel.coefficients does
        scale, bias = _plane_dequantisation(asset)
        rows["planes"] = np.asarray(asset.params["planes"][r0:r1]).astype(np.float32) * scale + bias
    for i, ch in enumerate(chans):
        if ch.param == "res":
            out[..., i] = res[..., ch.index[0]]
        else:
            if ch.param not in rows:
                rows[ch.param] = np.asarray(asset.params[ch.param][r0:r1], dtype=np.float32)
            out[..., i] = rows[ch.param][(slice(None), slice(None), *ch.index)]
    return out


class _LevelWriter:
    """Streams one pyramid level: encodes the rows it is given into a band of byte planes, writes
    each full band of tiles, and feeds row pairs, reduced, to the next level.

    Memory is one band of ``tile`` rows of *encoded bytes* per level (a few bytes per pixel, not
    four per channel), plus the rows of one push: never a map.
    """

    def __init__(self, level: int, info: dict, write_tile, chans, nxt=None):
        self.level, self.info, self.write_tile, self.chans, self.next = level, info, write_tile, chans, nxt
        T = write_tile.tile
        n_bytes = sum(c.bits // 8 for c in chans)
        self.buf = np.zeros((min(T, info["height"]), info["width"], n_bytes), dtype=np.uint8)
        self.fill = 0  # rows of the band buffer holding data
        self.pair = None  # rows waiting to be reduced for the next level (an odd one at most)
        self.band = 0
        self.rows_in = 0

    @staticmethod
    def _cat(a, b):
        return b if a is None or a.shape[0] == 0 else np.concatenate([a, b], axis=0)

    def push(self, v: np.ndarray) -> None:
        assert v.shape[1] == self.info["width"], (v.shape, self.info)
        self.rows_in += v.shape[0]
        T = self.write_tile.tile
        enc = encode_bytes(v, self.chans)
        i = 0
        while i < enc.shape[0]:
            n = min(T - self.fill, enc.shape[0] - i)
            self.buf[self.fill:self.fill + n] = enc[i:i + n]
            self.fill += n
            i += n
            if self.fill == T:
                self._emit(self.buf)
                self.fill = 0
        if self.next is not None:
            self.pair = self._cat(self.pair, v)
            even = self.pair.shape[0] - self.pair.shape[0] % 2
            if even:
                self.next.push(_next_level(self.pair[:even], self.chans))
                self.pair = self.pair[even:]

    def finish(self) -> None:
        if self.fill:
            self._emit(self.buf[:self.fill])
        assert self.rows_in == self.info["height"], (self.rows_in, self.info)
        if self.next is not None:
            if self.pair is not None and self.pair.shape[0]:
                # the odd last row pairs with itself, as _reduce2 does for a whole map
                self.next.push(_next_level(self.pair, self.chans))
            self.next.finish()

    def _emit(self, band: np.ndarray) -> None:
        T = self.write_tile.tile
        for c in range(self.info["cols"]):
            self.write_tile(self.level, self.band, c, band[:, c * T:(c + 1) * T])
        self.band += 1


def _next_level(values: np.ndarray, chans: list[Channel]) -> np.ndarray:
    ni = [i for i, c in enumerate(chans) if c.kind == "normal"]
    if ni:
        # average the full unit 3-vectors (z rebuilt per fine pixel), then renormalise: the box
        # mean of unit normals is shorter than 1
        x, y = values[..., ni[0]], values[..., ni[1]]
        z = np.sqrt(np.maximum(0.0, 1.0 - x * x - y * y))
        values = np.concatenate([values, z[..., None]], axis=-1)
    v = _reduce2(values)
    if ni:
        x, y, z = v[..., ni[0]], v[..., ni[1]], v[..., -1]
        norm = np.maximum(np.sqrt(x * x + y * y + z * z), 1e-12)
        v[..., ni[0]], v[..., ni[1]] = x / norm, y / norm
        v = v[..., :-1]
    for i, c in enumerate(chans):
        if c.kind == "round":
            v[..., i] = np.rint(v[..., i])
    return np.ascontiguousarray(v)


def encode_bytes(values: np.ndarray, chans: list[Channel]) -> np.ndarray:
    """Channel values ``(h, w, n)`` to the byte planes ``(h, w, n_bytes)`` uint8."""
    h, w = values.shape[:2]
    n_bytes = sum(c.bits // 8 for c in chans)
    out = np.zeros((h, w, n_bytes), dtype=np.uint8)
    for i, ch in enumerate(chans):
        if ch.transfer == "log":
            t = np.log1p(np.maximum(values[..., i].astype(np.float64), 0.0) / ch.bias) / ch.scale
        else:
            t = (values[..., i].astype(np.float64) - ch.bias) / ch.scale
        t = np.clip(t, 0.0, 1.0)
        if ch.transfer == "srgb":
            t = linear_to_srgb(t.astype(np.float32)).astype(np.float64)
        full = 2**ch.bits - 1
        q = np.rint(t * full).astype(np.uint32)
        if ch.bits == 8:
            out[..., ch.bytes[0]] = q
        else:
            out[..., ch.bytes[0]] = q >> 8
            out[..., ch.bytes[1]] = q & 255
    return out


def decode_bytes(planes: np.ndarray, chans: list[Channel]) -> np.ndarray:
    """The inverse of :func:`encode_bytes` (what the viewer's shader computes), float32."""
    from paintlight.color import srgb_to_linear

    out = np.empty(planes.shape[:2] + (len(chans),), dtype=np.float32)
    for i, ch in enumerate(chans):
        if ch.bits == 8:
            t = planes[..., ch.bytes[0]].astype(np.float32) / 255.0
        else:
            q = planes[..., ch.bytes[0]].astype(np.float32) * 256.0 + planes[..., ch.bytes[1]]
            t = q / 65535.0
        if ch.transfer == "log":
            out[..., i] = np.float32(ch.bias) * np.expm1(np.float32(ch.scale) * t)
            continue
        if ch.transfer == "srgb":
            t = srgb_to_linear(t)
        out[..., i] = np.float32(ch.bias) + np.float32(ch.scale) * t
    return out


# ---------------------------------------------------------------------------------------------
# Writing


def _png_js(key: str, planes: np.ndarray, n_layers: int, compress_level: int) -> bytes:
    """One tile: its byte planes as layers stacked vertically in an RGB PNG, wrapped in JS."""
    from PIL import Image

    h, w, nb = planes.shape
    padded = np.zeros((h, w, n_layers * 3), dtype=np.uint8)
    padded[..., :nb] = planes
    # (h, w, L, 3) -> (L, h, w, 3) -> (L * h, w, 3): layer l occupies rows l*h .. l*h + h - 1
    stacked = padded.reshape(h, w, n_layers, 3).transpose(2, 0, 1, 3).reshape(n_layers * h, w, 3)
    buf = io.BytesIO()
    img = Image.fromarray(np.ascontiguousarray(stacked), mode="RGB")
    img.save(buf, format="PNG", compress_level=compress_level)
    b64 = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'paintlightTile("{key}","data:image/png;base64,{b64}");\n'.encode("ascii")


def level_shapes(height: int, width: int, tile: int) -> list[tuple[int, int]]:
    """(h, w) of every pyramid level, level 0 first, until one tile covers the image."""
    shapes = [(height, width)]
    while shapes[-1][0] > tile or shapes[-1][1] > tile:
        h, w = shapes[-1]
        shapes.append(((h + 1) // 2, (w + 1) // 2))
    return shapes


def interpolation_data(asset: Asset, fade_deg: float | None = None) -> dict:
    """What the viewer's port of ``paintlight.render.basis_weights`` needs about the captured lights.

    Everything that depends only on the captured lights is computed here, with the same code
    ``render`` uses (arc axis and node angles; the dome's Delaunay triangulation of the lights in
    the azimuthal equidistant projection, whose choice among co-circular points must be Qhull's);
    the browser does only the per-light part.
    """
    from paintlight import render
    from paintlight.geometry import arc_axis

    fade = render.DEFAULT_FADE_DEG if fade_deg is None else float(fade_deg)
    dirs = np.asarray(asset.light_dirs, dtype=np.float64)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    out = {"method": "linear", "fade_deg": fade, "kind": "arc"}
    if asset.rig == "dome" and dirs.shape[0] >= 3:
        from scipy.spatial import Delaunay, QhullError

        try:
            tri = Delaunay(render._equidistant(dirs))
        except QhullError:
            tri = None
        if tri is not None:
            out.update(kind="dome", triangles=tri.simplices.astype(int).tolist(),
                       hull=tri.convex_hull.astype(int).tolist())
            return out
    u = arc_axis(dirs)
    e1 = np.array([u[0], u[1], 0.0])
    theta_k = np.arctan2(dirs @ e1, dirs[:, 2])
    nodes, inverse, counts = np.unique(np.round(theta_k, 9), return_inverse=True, return_counts=True)
    out.update(axis=[float(u[0]), float(u[1])], nodes=[float(x) for x in nodes],
               inverse=[int(i) for i in inverse], counts=[int(c) for c in counts])
    return out


def light_manifest(asset: Asset) -> dict:
    """The manifest's ``light`` object of a light-basis asset (module docstring).

    Checked here with :func:`paintlight.lightbasis.representation_from_meta`, the reader
    ``catalog render`` uses, so a bundle describes only what renders.
    """
    from paintlight.lightbasis import representation_from_meta

    lm = asset.light_model
    if asset.light_mean is None or asset.light_components is None:
        raise InputError("light-basis asset has no mean or components table")
    rep = representation_from_meta(lm, asset.light_mean, asset.light_components)
    nb, C = rep.mean.shape
    M = rep.n_planes
    if rep.components.shape != (M, nb, C) or nb != rep.basis.size:
        raise InputError(f"light model tables have shapes {rep.mean.shape} and {rep.components.shape}, "
                         f"expected ({rep.basis.size}, C) and (M, {rep.basis.size}, C)")
    scale, bias = _plane_dequantisation(asset)
    if scale.shape != (M,):
        raise InputError(f"light model has {scale.size} plane scales for {M} components")
    for name, a in (("mean", rep.mean), ("components", rep.components)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"light model {name} holds non-finite values; the asset cannot be published")
    return {
        "family": rep.family,
        "basis": rep.basis.to_dict(),
        "ridge": float(rep.ridge),
        "n_basis": int(nb),
        "n_planes": int(M),
        "mean": _f32list(rep.mean),
        "components": _f32list(rep.components),
        "scale": _f32list(scale),
        "bias": _f32list(bias),
    }


def build_manifest(
    asset: Asset, chans: list[Channel], tile: int, *, asset_id: str, version, record=None
) -> dict:
    """The bundle's ``manifest.json`` object (see the module docstring and ``viewer.js``)."""
    H, W = asset.shape
    family = asset_family(asset)
    if family == "light":
        C = int(np.asarray(asset.light_mean).shape[-1])
    else:
        C = int(np.shape(asset.params.get("kd", asset.params.get("coef")))[-1])
    n_bytes = sum(c.bits // 8 for c in chans)
    levels = []
    for lvl, (h, w) in enumerate(level_shapes(H, W, tile)):
        levels.append({"level": lvl, "width": w, "height": h,
                       "cols": -(-w // tile), "rows": -(-h // tile)})
    M = asset.n_components
    K = int(np.asarray(asset.light_dirs).shape[0])
    mean = asset.residual_mean if asset.residual_mean is not None and M else np.zeros((K, C), np.float32)
    basis = asset.residual_basis if M else np.zeros((0, K, C), np.float32)
    meta = dict(asset.metadata or {})
    man = {
        "format": BUNDLE_FORMAT,
        "bundle_version": BUNDLE_VERSION,
        "id": asset_id,
        "asset_version": version,
        "title": str(meta.get("title") or asset_id),
        "metadata": json.loads(json.dumps(meta, default=str)),
        "width": W,
        "height": H,
        "channels": C,
        "colorspace": asset.colorspace,
        "model": asset.model,
        "family": family,
        "light_kind": asset.light_kind,
        "light_dirs": _f32list(asset.light_dirs),
        "light_positions_mm": (
            None if asset.light_positions_mm is None else _f32list(asset.light_positions_mm)
        ),
        "rig": asset.rig,
        "width_mm": asset.width_mm,
        "height_mm": asset.height_mm,
        "camera_mm": None if asset.camera_mm is None else _f32list(asset.camera_mm),
        "n_lights": K,
        "n_components": M,
        "residual_mean": _f32list(mean) if M else [],
        "residual_basis": _f32list(basis) if M else [],
        "interp": interpolation_data(asset),
        "planes": [c.to_dict() for c in chans],
        "n_bytes": n_bytes,
        "n_layers": max(1, -(-n_bytes // 3)),
        "tile": tile,
        "levels": levels,
        "tile_path": "tiles/{level}/{row}_{col}.js",
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if family == "hsh":
        man["hsh_order"] = 2 if asset.model == "hsh2" else 3
    if family == "light":
        man["light"] = light_manifest(asset)
    if record:
        metrics = record.get("metrics") if isinstance(record, dict) else None
        if metrics:
            man["metrics"] = json.loads(json.dumps(metrics, default=str))
    return man


def write_bundle(
    asset: Asset,
    out_dir,
    *,
    asset_id: str,
    version=None,
    tile: int = DEFAULT_TILE,
    precision: str = "standard",
    record: dict | None = None,
    compress_level: int = 6,
    progress=None,
) -> dict:
    """Write the static viewer bundle of ``asset`` into ``out_dir``; return the manifest.

    The bundle is written into a staging folder next to ``out_dir`` and renamed into place, so a
    reader never sees half a bundle. An existing ``out_dir`` is replaced only if it is empty or a
    previous bundle (it holds a ``manifest.json`` of this format); anything else is refused.

    Parameters
    ----------
    asset : paintlight.asset.Asset
    out_dir : path
    asset_id : str
        The catalog id, shown by the viewer and ``catalog serve``.
    version : int or None
        The catalog version the bundle was made from (recorded in the manifest).
    tile : int
        Tile edge in pixels (a power of two from 64 to 2048).
    precision : {"standard", "high"}
        See :func:`plan_channels`.
    progress : callable, optional
        ``progress(stage, done_rows, total_rows)`` as level-0 rows go through the pyramid.

    Notes
    -----
    Memory is bounded by a band of ``tile`` rows per level (:class:`_LevelWriter`) and the maps
    are read a band at a time, so a lazily opened asset (``Catalog.open_asset``) is published
    without ever holding a whole map.
    """
    if tile < 16 or tile > 4096 or tile & (tile - 1):
        raise InputError(f"tile must be a power of two between 16 and 4096, got {tile}")
    out = Path(out_dir)
    if out.exists():
        if not out.is_dir():
            raise InputError("output exists and is not a folder", path=str(out))
        if any(out.iterdir()) and not _is_bundle(out):
            raise InputError(
                "output folder is not empty and is not a paintlight bundle; choose another -o", path=str(out)
            )
    chans = plan_channels(asset, precision)
    man = build_manifest(asset, chans, tile, asset_id=asset_id, version=version, record=record)
    n_layers = man["n_layers"]

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.partial-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir()
    try:
        def write_tile(lvl, r, c, planes):  # planes: the tile's encoded bytes
            js = _png_js(f"{lvl}/{r}_{c}", planes, n_layers, compress_level)
            (staging / "tiles" / str(lvl) / f"{r}_{c}.js").write_bytes(js)

        write_tile.tile = tile
        writers = None
        for lvl in reversed(range(len(man["levels"]))):
            (staging / "tiles" / str(lvl)).mkdir(parents=True)
            writers = _LevelWriter(lvl, man["levels"][lvl], write_tile, chans, writers)
        H = man["height"]
        # small pushes: the float values of a push are the largest transient (4 bytes a channel)
        step = max(2, min(tile, (1 << 18) // max(1, man["width"])))
        for r0 in range(0, H, step):
            writers.push(_level0_values(asset, chans, r0, min(H, r0 + step)))
            if progress is not None:
                progress("publish", min(H, r0 + step), H)
        writers.finish()
        text = json.dumps(man, separators=(",", ":"), allow_nan=False)
        (staging / "manifest.json").write_text(text + "\n", encoding="utf-8")
        (staging / "manifest.js").write_text(f"window.PAINTLIGHT_MANIFEST = {text};\n", encoding="utf-8")
        for name in VIEWER_FILES:
            shutil.copyfile(WEB_DIR / name, staging / name)
        old = None
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
        staging.rename(out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return man


def _is_bundle(d: Path) -> bool:
    try:
        m = json.loads((d / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(m, dict) and m.get("format") == BUNDLE_FORMAT


def read_manifest(d) -> dict:
    """The manifest of the bundle in folder ``d`` (InputError if it is not one)."""
    d = Path(d)
    try:
        m = json.loads((d / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"not a paintlight bundle ({exc})", path=str(d)) from None
    if not isinstance(m, dict) or m.get("format") != BUNDLE_FORMAT:
        raise InputError("not a paintlight bundle (manifest format)", path=str(d))
    return m


def bundle_size(d) -> int:
    """Total bytes of the files in bundle folder ``d``."""
    return sum(p.stat().st_size for p in Path(d).rglob("*") if p.is_file())
