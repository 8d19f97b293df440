"""OpenEXR files: parameter maps as named float channels, relit images as linear float RGB.

Uses the OpenEXR 3 Python API (``OpenEXR.File``); see the project's STACK-NOTES for its traps:
the constructor replaces the arrays of the dict it is given (we pass fresh copies), and channels
named ``X.R``/``X.G``/``X.B`` come back merged unless read with ``separate_channels=True``.

Channel names of an exported asset (:func:`param_channels`)
----------------------------------------------------------
=====================  ==================================================================
map trailing shape     channels
=====================  ==================================================================
``()``                 ``<name>`` (``shininess``, ``lobe``: 1 = specular lobe kept, 0 = diffuse)
``(3,)`` ``normal``    ``normal.X``, ``normal.Y``, ``normal.Z`` (unit vector, x right, y up, z to camera)
``(3,)`` colour        ``<name>.R``, ``<name>.G``, ``<name>.B`` (``kd``, ``ks``: linear)
``(1,)`` colour        ``<name>.Y``
``(n, C)``             ``<name>.<i>.R`` ... (PTM/HSH coefficients: ``coef.0.R`` ...)
=====================  ==================================================================
Header attributes (strings): ``paintlight_model``, ``paintlight_colorspace``, ``paintlight_asset``,
``paintlight_version``.
"""

from __future__ import annotations

import os
import uuid as uuidlib
from pathlib import Path

import numpy as np

from paintlight.errors import CatalogError, InputError

_COLOUR_SUFFIXES = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


def _suffixes(name: str, n: int) -> tuple[str, ...]:
    if name == "normal" and n == 3:
        return ("X", "Y", "Z")
    return _COLOUR_SUFFIXES.get(n, tuple(str(i) for i in range(n)))


def param_channels(params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flatten ``(H, W, *trailing)`` maps into named ``(H, W)`` float32 channels (module table)."""
    out: dict[str, np.ndarray] = {}
    for name, value in params.items():
        value = np.asarray(value)
        H, W = value.shape[:2]
        trailing = value.shape[2:]
        v = value.astype(np.float32)
        if not trailing:
            out[name] = np.ascontiguousarray(v)
        elif len(trailing) == 1:
            for i, s in enumerate(_suffixes(name, trailing[0])):
                out[f"{name}.{s}"] = np.ascontiguousarray(v[..., i])
        else:
            flat = v.reshape(H, W, trailing[0], -1)
            for i in range(trailing[0]):
                for j, s in enumerate(_suffixes(name, flat.shape[3])):
                    out[f"{name}.{i}.{s}"] = np.ascontiguousarray(flat[:, :, i, j])
    return out


def image_channels(image: np.ndarray) -> dict[str, np.ndarray]:
    """``(H, W, C)`` linear image -> ``R, G, B`` (C = 3) or ``Y`` (C = 1) float32 channels."""
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[..., None]
    names = _COLOUR_SUFFIXES.get(image.shape[2])
    if names is None:
        raise CatalogError(f"cannot write a {image.shape[2]}-channel image as EXR")
    return {n: np.ascontiguousarray(image[..., i]) for i, n in enumerate(names)}


def temp_sibling(path: Path) -> Path:
    """A hidden temporary name next to ``path`` (same filesystem, so ``os.replace`` is atomic)."""
    return path.with_name(f".{path.name}.tmp-{uuidlib.uuid4().hex[:12]}{path.suffix}")


def write_exr(
    path: str | Path, channels: dict[str, np.ndarray], attributes: dict[str, str] | None = None
) -> Path:
    """Write float32 channels (all the same ``(H, W)``) to ``path`` atomically, ZIP-compressed.

    The file appears complete or not at all: it is written under a temporary name and renamed.
    """
    import OpenEXR

    path = Path(path)
    if not channels:
        raise CatalogError("no channels to write")
    shapes = {np.shape(v) for v in channels.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise CatalogError(f"EXR channels must share one (H, W) shape, got {sorted(shapes)}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for key, value in (attributes or {}).items():
        header[str(key)] = str(value)
    # fresh contiguous copies: the constructor takes ownership of what it is given
    data = {name: np.array(v, dtype=np.float32, copy=True, order="C") for name, v in channels.items()}
    tmp = temp_sibling(path)
    try:
        with OpenEXR.File(header, data) as f:
            f.write(str(tmp))
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return path


def read_exr(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Every channel of ``path`` as separate ``(H, W)`` arrays, and the header."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError("no such EXR file", path=str(path))
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = {name: np.array(ch.pixels) for name, ch in f.channels().items()}
            header = dict(f.header())
    except Exception as exc:  # OpenEXR raises RuntimeError/ValueError for damaged files
        raise InputError(f"not a readable OpenEXR file ({exc})", path=str(path)) from None
    return channels, header
