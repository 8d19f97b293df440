"""Captures on disk: the ``.lp`` light file, ``capture.toml``, validation, and the ingested store.

A collection is a folder; each subfolder holding one ``.lp`` file is a capture whose folder name is
its id (README.md, "A collection"). :func:`validate_capture` checks everything that can be checked
without decoding pixels (the light file, the metadata, every image header, sizes, pixel limit,
truncation) and returns a :class:`CaptureSpec`; :func:`open_capture` opens what ``workflow ingest`` wrote.

Every problem is a :class:`paintlight.errors.InputError` naming the file (and the line, for
``.lp`` and ``capture.toml``) and the value that is wrong.
"""

from __future__ import annotations

import functools
import math
import os
import posixpath
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from paintlight.errors import InputError
from workflow.imageio import IMAGE_SUFFIXES, ImageInfo, check_complete, check_size, read_header

MIN_LIGHTS = 6
"""Fewest lights a capture may have: the paper's model has six colour unknowns per pixel before
orientation and shininess, so fewer photographs cannot determine it."""

STORE_SCHEMA_VERSION = 1

LIGHT_KINDS = ("directions", "positions")
COLORSPACES = ("srgb", "linear")
#: the clip level of each file dtype, the default ``saturation``
DTYPE_MAX = {"uint8": 255.0, "uint16": 65535.0, "float32": 1.0}


# ----------------------------------------------------------------------------------------- .lp files


@dataclass(frozen=True)
class LpEntry:
    """One light of a ``.lp`` file: the image it lit, its ``(x, y, z)``, and its 1-based line."""

    name: str
    xyz: tuple[float, float, float]
    line: int


_AXES = ("x", "y", "z")


def parse_lp_text(text: str, path: str = "<lp>") -> list[LpEntry]:
    """Parse the RTIBuilder / Relight light-file convention.

    The first non-blank line is the number of lights N; then N lines ``<image file> x y z``. The
    file name may contain spaces (the three numbers are the last three fields). Blank lines are
    ignored. Only syntax is checked here: see :func:`check_lights` for the geometry.

    Parameters
    ----------
    text : str
        The file's content.
    path : str
        Used in error messages.

    Returns
    -------
    list of LpEntry
        In file order (which is light order).

    Raises
    ------
    InputError
        Missing or non-integer count, a line without a name and three numbers, a non-numeric value,
        or a count that disagrees with the number of light lines; with the line number.
    """
    lines = text.lstrip("\ufeff").splitlines()
    count = None
    count_line = 0
    entries: list[LpEntry] = []
    for i, raw in enumerate(lines, start=1):
        s = raw.strip()
        if not s:
            continue
        if count is None:
            try:
                count = int(s.split()[0]) if len(s.split()) == 1 else None
            except ValueError:
                count = None
            if count is None or count < 0:
                raise InputError(
                    f"first line must be the number of lights, got {s[:40]!r}", path=path, line=i
                )
            count_line = i
            continue
        fields = s.rsplit(None, 3)
        if len(fields) != 4:
            raise InputError(f"expected '<image file> x y z', got {s[:60]!r}", path=path, line=i)
        name, values = fields[0], fields[1:]
        xyz = []
        for axis, v in zip(_AXES, values, strict=True):
            try:
                xyz.append(float(v))
            except ValueError:
                raise InputError(f"light {axis} = {v!r} is not a number", path=path, line=i) from None
        entries.append(LpEntry(name, (xyz[0], xyz[1], xyz[2]), i))
    if count is None:
        raise InputError("empty light file (the first line must be the number of lights)", path=path, line=1)
    if count != len(entries):
        raise InputError(
            f"the count line says {count} lights but the file lists {len(entries)}",
            path=path,
            line=count_line,
        )
    return entries


def check_lights(entries: list[LpEntry], light_kind: str, path: str) -> np.ndarray:
    """Check every light is finite, non-zero and above the painting (z > 0); return ``(K, 3)``.

    For ``directions`` the vectors need not be unit length (they are normalised later); for
    ``positions`` they are millimetres from the painting's centre, so z > 0 means in front of it.
    """
    what = "direction" if light_kind == "directions" else "position"
    for e in entries:
        x, y, z = e.xyz
        if not all(math.isfinite(v) for v in e.xyz):
            raise InputError(f"light {what} ({x}, {y}, {z}) is not finite", path=path, line=e.line)
        if x == 0 and y == 0 and z == 0:
            raise InputError(f"light {what} is zero (0, 0, 0)", path=path, line=e.line)
        if z <= 0:
            raise InputError(
                f"light {what} ({x:g}, {y:g}, {z:g}) is at or below the horizon (z <= 0); "
                "z points toward the camera",
                path=path,
                line=e.line,
            )
    return np.array([e.xyz for e in entries], dtype=np.float64).reshape(-1, 3)


def _is_absolute(name: str) -> bool:
    return name.startswith("/") or bool(re.match(r"^[A-Za-z]:", name))


def resolve_image_path(folder: Path, name: str, lp_path: str, line: int) -> tuple[str, Path]:
    """The normalised relative name and the path of an image named in a ``.lp``.

    Refuses absolute paths, ``..`` components and symlinks that resolve outside ``folder``, so a
    light file can never make ingest read (and copy into the store) a file from elsewhere.
    """
    unix = name.replace("\\", "/")
    if _is_absolute(unix):
        raise InputError(
            f"image {name!r} is an absolute path; name files relative to the capture folder",
            path=lp_path,
            line=line,
        )
    parts = [p for p in unix.split("/") if p not in ("", ".")]
    if ".." in parts or not parts:
        raise InputError(f"image {name!r} points outside the capture folder", path=lp_path, line=line)
    rel = posixpath.join(*parts)
    p = folder.joinpath(*parts)
    try:
        real = p.resolve()
    except (OSError, RuntimeError):  # symlink loops
        raise InputError(
            f"image {name!r} cannot be resolved (symlink loop?)", path=lp_path, line=line
        ) from None
    if not real.is_relative_to(folder.resolve()):
        raise InputError(
            f"image {name!r} is a symlink that points outside the capture folder (to {real})",
            path=lp_path,
            line=line,
        )
    return rel, p


# ------------------------------------------------------------------------------------- capture.toml


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_TOML_KEYS: dict[str, tuple[str, object]] = {
    # key: (what it must be, in words; check)
    "title": ("a string", lambda v: isinstance(v, str)),
    "artist": ("a string", lambda v: isinstance(v, str)),
    "year": (
        "an integer or a string",
        lambda v: isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool)),
    ),
    "medium": ("a string", lambda v: isinstance(v, str)),
    "width_mm": ("a positive number", lambda v: _number(v) and math.isfinite(v) and v > 0),
    "height_mm": ("a positive number", lambda v: _number(v) and math.isfinite(v) and v > 0),
    "lights": ('"directions" or "positions"', lambda v: v in LIGHT_KINDS),
    "camera_mm": (
        "a list of three numbers [x, y, z] with z > 0",
        lambda v: (
            isinstance(v, list)
            and len(v) == 3
            and all(_number(c) and math.isfinite(c) for c in v)
            and v[2] > 0
        ),
    ),
    "colorspace": ('"srgb" or "linear"', lambda v: v in COLORSPACES),
    "saturation": ("a positive number", lambda v: _number(v) and math.isfinite(v) and v > 0),
    # sphere calibration (workflow/calibrate.py)
    "calibrate": ('"sphere" (light directions from a sphere in the frame)', lambda v: v == "sphere"),
    "spheres": ("a list of [x, y, r] circles in pixels", lambda v: _circles(v)),
    "exclude": (
        "a list of photograph file names",
        lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
    ),
    "calibration": ("a table written by 'workflow calibrate'", lambda v: _calibration_record(v)),
}


def _circles(v) -> bool:
    return isinstance(v, list) and all(
        isinstance(c, list) and len(c) == 3 and all(_number(x) and math.isfinite(x) for x in c) and c[2] > 0
        for c in v
    )


_CALIBRATION_KEYS = {"source", "spheres", "image_size", "excluded", "lights_used", "lp", "from"}


def _calibration_record(v) -> bool:
    return (
        isinstance(v, dict)
        and set(v) <= _CALIBRATION_KEYS
        and v.get("source") in ("sphere", "reused")
        and _circles(v.get("spheres", []))
    )
TOML_KEYS = tuple(_TOML_KEYS)


def _key_line(text: str, key: str) -> int | None:
    k = re.escape(key)
    # ``key = ...``, ``"key" = ...``, ``key.sub = ...`` or a ``[key]`` table header.
    m = re.search(
        rf"^[ \t]*(?:[\"']?{k}[\"']?[ \t]*[=.]|\[+[ \t]*[\"']?{k}[\"']?[ \t]*[\].])", text, flags=re.MULTILINE
    )
    return text.count("\n", 0, m.start()) + 1 if m else None


def toml_value(v) -> str:
    """``v`` (a string, bool, number or list of them) written as a TOML value (``capture.toml``).

    Floats are written by ``repr`` (round-trips exactly); other numbers, numpy scalars included,
    by ``str``.
    """
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def parse_capture_toml(text: str, path: str = "capture.toml") -> dict:
    """Parse and type-check ``capture.toml`` (all keys optional; README.md, "A collection").

    Raises
    ------
    InputError
        TOML syntax error, a table where a value belongs, an unknown key, or a value of the wrong
        type or range; naming the key and its line.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise InputError(f"not valid TOML: {exc}", path=path, line=int(m.group(1)) if m else None) from None
    for key, value in data.items():
        line = _key_line(text, key)
        if key not in _TOML_KEYS:
            raise InputError(f"unknown key {key!r} (known: {', '.join(TOML_KEYS)})", path=path, line=line)
        what, ok = _TOML_KEYS[key]
        if not ok(value):
            raise InputError(f"{key} must be {what}, got {value!r}", path=path, line=line)
    return data


# ----------------------------------------------------------------------------------------- captures


@dataclass
class CaptureSpec:
    """A validated capture: everything needed to ingest it, nothing decoded yet.

    Attributes
    ----------
    id : str
        The folder name.
    folder : Path
    lp_path : Path or None
        None when the lights come from a sphere calibration at ingest (``calibrate = "sphere"``).
    toml_path : Path or None
    image_files : list of str
        Names relative to ``folder`` (POSIX separators), in light order.
    image_paths : list of Path
    lights : ndarray, float64, (K, 3)
        As in the ``.lp``: directions or millimetre positions (``light_kind``).
    light_kind, colorspace : str
    width_mm, height_mm : float or None
    camera_mm : list of float or None
    saturation : float
        The raw clip level (default the dtype's maximum: 255, 65535, or 1.0 for float).
    height, width, channels : int
    dtype : str
    metadata : dict
        The parsed ``capture.toml`` (empty when there is none).
    headers : list of ImageInfo
    dropped_lights : list of str
        Lights left out by ``drop_below_horizon`` ("name (line N, z = ...)").
    lights_source : str
        ``"lp"`` (the ``.lp`` as given), ``"sphere"`` (calibrated from a sphere at ingest) or
        ``"sphere-lp"`` (a ``.lp`` that ``workflow calibrate`` wrote, per ``[calibration]``).
    calibration : dict or None
        The calibration record (spheres, excluded photographs; per-photograph highlights when
        calibrated at ingest).
    mask : list of [x, y, r]
        Circles (pixels) over the spheres: left out of the fit.
    """

    id: str
    folder: Path
    lp_path: Path
    toml_path: Path | None
    image_files: list[str]
    image_paths: list[Path]
    lights: np.ndarray
    light_kind: str
    width_mm: float | None
    height_mm: float | None
    camera_mm: list[float] | None
    colorspace: str
    saturation: float
    height: int
    width: int
    channels: int
    dtype: str
    metadata: dict = field(default_factory=dict)
    headers: list[ImageInfo] = field(default_factory=list)
    dropped_lights: list[str] = field(default_factory=list)
    lights_source: str = "lp"
    calibration: dict | None = None
    mask: list = field(default_factory=list)

    @property
    def n_lights(self) -> int:
        return len(self.image_files)

    def input_files(self) -> dict[str, Path]:
        """Every file the capture is made of, by name relative to the folder (what gets hashed)."""
        files = {} if self.lp_path is None else {self.lp_path.name: self.lp_path}
        if self.toml_path is not None:
            files[self.toml_path.name] = self.toml_path
        files.update(zip(self.image_files, self.image_paths, strict=True))
        return files

    def describe(self) -> str:
        """One line for progress output."""
        dropped = ", ".join(self.dropped_lights)
        lp_name = self.lp_path.name if self.lp_path else "-"
        return (
            f"{self.n_lights} images {self.width} x {self.height} x {self.channels} {self.dtype}, "
            f"lights as {self.light_kind}, {self.colorspace}"
            + {
                "lp": f", lights from {lp_name}",
                "sphere": ", lights calibrated from the sphere now",
                "sphere-lp": f", lights from {lp_name} (sphere calibration)",
            }[self.lights_source]
            + (f"; left out below the horizon: {dropped}" if dropped else "")
        )


def find_lp(folder: Path) -> list[Path]:
    """The ``.lp`` files directly in ``folder`` (any case of the suffix), sorted."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() == ".lp")


def _has_images(folder: Path) -> bool:
    return any(p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES for p in folder.iterdir())


def wants_sphere(folder: Path) -> bool:
    """Whether ``capture.toml`` asks for sphere calibration (``calibrate = "sphere"``).

    A ``capture.toml`` that does not parse counts as asking (its error is reported by
    :func:`validate_capture`, naming its line, rather than hidden behind "no .lp").
    """
    p = folder / "capture.toml"
    if not p.is_file():
        return False
    try:
        return tomllib.loads(p.read_text(encoding="utf-8")).get("calibrate") == "sphere"
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return True


def discover_collection(root: str | Path, *, calibrate: bool = False) -> tuple[list[Path], list[InputError]]:
    """The capture folders of a collection, and the folders that look like captures but are not.

    Every direct subfolder holding a ``.lp`` is a capture (hidden folders are skipped), and so is
    one with images and ``calibrate = "sphere"`` in its ``capture.toml`` (or any folder with
    images, with ``calibrate``). Another subfolder with images but no ``.lp`` is reported as a
    problem rather than silently skipped. A folder that itself is a capture is taken as a
    collection of that one capture.

    Raises
    ------
    InputError
        The collection is missing, not a folder, or holds no capture at all.
    """
    root = Path(root)
    if not root.exists():
        raise InputError("collection folder not found", path=str(root))
    if not root.is_dir():
        raise InputError("collection must be a folder of capture folders", path=str(root))
    def is_capture(folder: Path) -> bool:
        return bool(find_lp(folder)) or (_has_images(folder) and (calibrate or wants_sphere(folder)))

    if is_capture(root):
        return [root], []
    captures: list[Path] = []
    problems: list[InputError] = []
    for child in sorted(root.iterdir()):
        if child.name.startswith(".") or not child.is_dir():
            continue
        if is_capture(child):
            captures.append(child)
        elif _has_images(child):
            problems.append(
                InputError(
                    "folder has images but no .lp light file, so it is not a capture (for lights from "
                    "a sphere in the frame: workflow calibrate, or calibrate = \"sphere\" in capture.toml)",
                    path=str(child),
                )
            )
    if not captures and not problems:
        raise InputError(
            "no captures found (a capture is a subfolder holding a .lp light file and its images)",
            path=str(root),
        )
    return captures, problems


def drop_lights_below_horizon(entries: list[LpEntry]) -> tuple[list[LpEntry], list[LpEntry]]:
    """Split ``.lp`` entries into those above the horizon (z > 0) and those at or below it.

    Real domes have a ring at the horizon whose calibration can land a hair below it (RealRTI
    item7 has z = -0.0012): by default that is an error, and ``workflow ingest
    --drop-below-horizon`` instead leaves those lights out, saying which.
    """
    kept = [e for e in entries if not (math.isfinite(e.xyz[2]) and e.xyz[2] <= 0)]
    dropped = [e for e in entries if e not in kept]
    return kept, dropped


def check_image_headers(paths: list[Path], max_pixels: int | None) -> list[ImageInfo]:
    """Headers of every image of a capture, refused (naming the file) unless all match in size,
    channels and dtype, and each is within ``max_pixels`` and complete."""
    headers: list[ImageInfo] = []
    for p in paths:
        info = read_header(p)
        check_size(info, max_pixels)
        check_complete(info)
        if headers:
            first = headers[0]
            if (info.height, info.width) != (first.height, first.width):
                raise InputError(
                    f"image is {info.width} x {info.height} but {Path(first.path).name} is "
                    f"{first.width} x {first.height}; all images of a capture must be the same size",
                    path=str(p),
                )
            if (info.channels, info.dtype) != (first.channels, first.dtype):
                raise InputError(
                    f"image has {info.channels} channel(s) of {info.dtype} but {Path(first.path).name} has "
                    f"{first.channels} of {first.dtype}; all images of a capture must match",
                    path=str(p),
                )
        headers.append(info)
    return headers


def validate_capture(
    folder: str | Path,
    max_pixels: int | None = None,
    *,
    drop_below_horizon: bool = False,
    calibrate: bool = False,
) -> CaptureSpec:
    """Check one capture folder completely without decoding its pixels; return its spec.

    With ``drop_below_horizon``, lights at or below the horizon are left out (listed in
    ``CaptureSpec.dropped_lights``) instead of being an error.

    A folder without a ``.lp`` whose ``capture.toml`` says ``calibrate = "sphere"`` (or any
    folder without one, with ``calibrate``) is calibrated from its sphere first
    (:func:`workflow.calibrate.calibrate_capture`, which decodes the windows around the
    spheres): see :func:`_sphere_spec`.

    Checks, in order: exactly one ``.lp``; ``capture.toml`` keys and types; the ``.lp`` syntax and
    count; every light finite, non-zero, with z > 0; at least :data:`MIN_LIGHTS` lights; every
    image name inside the folder, listed once, existing; every image header readable, within the
    pixel limit, not truncated; all images the same size, channels and dtype.

    Raises
    ------
    InputError
        The first problem found, naming the file (and line) and the value.
    """
    folder = Path(folder)
    lps = find_lp(folder)
    if not lps and _has_images(folder) and (calibrate or wants_sphere(folder)):
        return _sphere_spec(folder, max_pixels)
    if len(lps) != 1:
        raise InputError(
            "no .lp light file"
            if not lps
            else f"{len(lps)} .lp files ({', '.join(p.name for p in lps)}); a capture has exactly one",
            path=str(folder),
        )
    lp_path = lps[0]

    toml_path = folder / "capture.toml"
    meta: dict = {}
    if toml_path.exists():
        try:
            text = toml_path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"cannot read: {exc}", path=str(toml_path)) from None
        meta = parse_capture_toml(text, str(toml_path))
    else:
        toml_path = None
    light_kind = meta.get("lights", "directions")
    record = meta.get("calibration")
    from_sphere = isinstance(record, dict) and record.get("lp") == lp_path.name
    if meta.get("calibrate") == "sphere" and not from_sphere:
        raise InputError(
            f'capture.toml says calibrate = "sphere" but the folder also has the light file {lp_path.name}, '
            "which workflow calibrate did not write; remove one of them",
            path=str(toml_path),
            line=_key_line(toml_path.read_text(encoding="utf-8"), "calibrate"),
        )

    try:
        lp_text = lp_path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError("not a text file (expected UTF-8 or ASCII)", path=str(lp_path)) from None
    entries = parse_lp_text(lp_text, str(lp_path))
    dropped: list[LpEntry] = []
    if drop_below_horizon:
        entries, dropped = drop_lights_below_horizon(entries)
    lights = check_lights(entries, light_kind, str(lp_path))
    if len(entries) < MIN_LIGHTS:
        raise InputError(
            f"only {len(entries)} lights; a capture needs at least {MIN_LIGHTS}", path=str(lp_path), line=1
        )

    names: list[str] = []
    paths: list[Path] = []
    seen: dict[str, int] = {}
    for e in entries:
        rel, p = resolve_image_path(folder, e.name, str(lp_path), e.line)
        if rel in seen:
            raise InputError(
                f"image {e.name!r} is listed twice (lines {seen[rel]} and {e.line})",
                path=str(lp_path),
                line=e.line,
            )
        seen[rel] = e.line
        if not p.is_file():
            raise InputError(f"image {e.name!r} listed here does not exist", path=str(lp_path), line=e.line)
        names.append(rel)
        paths.append(p)

    headers = check_image_headers(paths, max_pixels)
    first = headers[0]
    fields = _image_fields(meta, first)
    saturation, dtype_max = fields["saturation"], DTYPE_MAX[first.dtype]
    if first.dtype != "float32" and saturation > dtype_max:
        raise InputError(
            f"saturation = {saturation:g} is above the {first.dtype} maximum {dtype_max:g}",
            path=str(toml_path),
            line=_key_line(toml_path.read_text(encoding="utf-8"), "saturation") if toml_path else None,
        )
    if light_kind == "positions" and fields["width_mm"] is None:
        raise InputError(
            'lights = "positions" needs width_mm (and height_mm): the painted area the image covers',
            path=str(toml_path),
        )
    return CaptureSpec(
        id=Path(os.path.abspath(folder)).name,
        folder=folder,
        lp_path=lp_path,
        toml_path=toml_path,
        image_files=names,
        image_paths=paths,
        lights=lights,
        light_kind=light_kind,
        **fields,
        metadata=dict(meta),
        headers=headers,
        dropped_lights=[f"{e.name} (line {e.line}, z = {e.xyz[2]:g})" for e in dropped],
        lights_source="sphere-lp" if from_sphere else "lp",
        calibration=dict(record) if from_sphere else None,
        mask=_mask_from_record(record) if from_sphere else [],
    )


def _image_fields(meta: dict, first) -> dict:
    """The :class:`CaptureSpec` fields that follow from ``capture.toml`` and the first photograph's header.

    When one side of the painted area is given, the other follows from the (square-pixel) image
    aspect ratio; saturation defaults to the dtype's maximum, the colour space to ``linear`` for
    float files and ``srgb`` otherwise.
    """
    width_mm, height_mm = meta.get("width_mm"), meta.get("height_mm")
    if width_mm is not None and height_mm is None:
        height_mm = width_mm * first.height / first.width
    elif height_mm is not None and width_mm is None:
        width_mm = height_mm * first.width / first.height
    camera = meta.get("camera_mm")
    return {
        "width_mm": None if width_mm is None else float(width_mm),
        "height_mm": None if height_mm is None else float(height_mm),
        "camera_mm": None if camera is None else [float(c) for c in camera],
        "colorspace": meta.get("colorspace", "linear" if first.dtype == "float32" else "srgb"),
        "saturation": float(meta.get("saturation", DTYPE_MAX[first.dtype])),
        "height": first.height,
        "width": first.width,
        "channels": first.channels,
        "dtype": first.dtype,
    }


def _mask_from_record(record: dict) -> list:
    from workflow.calibrate import MASK_MARGIN

    return [[x, y, round(r * (1 + MASK_MARGIN) + 2.0, 3)] for x, y, r in record.get("spheres", [])]


def _sphere_spec(folder: Path, max_pixels: int | None) -> CaptureSpec:
    """The spec of a capture without a ``.lp``: its lights calibrated from the sphere(s) now.

    Photographs listed in ``capture.toml``'s ``exclude`` are left out; a photograph whose
    highlight is flagged, or fewer than :data:`MIN_LIGHTS` usable ones, is an error.
    """
    from workflow.calibrate import calibrate_capture, check_calibration, read_toml

    meta = read_toml(folder)
    toml_path = folder / "capture.toml"
    cal = calibrate_capture(folder, exclude=list(meta.get("exclude", [])), meta=meta, max_pixels=max_pixels)
    check_calibration(cal, how_to_exclude="exclude = [...] in capture.toml")
    used = {p.name for p in cal.used}
    headers = [h for h, n in zip(cal.headers, cal.image_files, strict=True) if n in used]
    record = cal.record(None)
    record["photographs"] = [p.to_dict() for p in cal.photos]
    return CaptureSpec(
        id=Path(os.path.abspath(folder)).name,
        folder=folder,
        lp_path=None,
        toml_path=toml_path if toml_path.is_file() else None,
        image_files=[p.name for p in cal.used],
        image_paths=[folder / p.name for p in cal.used],
        lights=cal.lights(),
        light_kind=cal.light_kind,
        **_image_fields(meta, headers[0]),
        metadata=dict(meta),
        headers=headers,
        lights_source="sphere",
        calibration=record,
        mask=cal.mask_circles(),
    )


# ------------------------------------------------------------------------------------ capture store


def captures_dir(home: str | Path) -> Path:
    """``$PAINTLIGHT_HOME/captures``."""
    return Path(home) / "captures"


def capture_store_path(home: str | Path, capture_id: str) -> Path:
    """Where ``workflow ingest`` publishes a capture: ``$PAINTLIGHT_HOME/captures/<id>.zarr``."""
    return captures_dir(home) / f"{capture_id}.zarr"


def nominal_directions(lights, light_kind: str) -> np.ndarray:
    """Unit directions ``(K, 3)`` from the painting's centre: normalised directions, or positions
    normalised as ``(p - 0) / |p|`` (the centre is the origin)."""
    L = np.asarray(lights, dtype=np.float64).reshape(-1, 3)
    n = np.linalg.norm(L, axis=1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(L)):
        raise InputError(f"zero or non-finite light {light_kind[:-1]}")
    return (L / n).astype(np.float32)


def capture_label(capture_id: str):
    """How damage in a capture store is named, and how to repair it (re-ingest)."""
    from catalog.integrity import DamagedCaptureError, StoreLabel

    return StoreLabel(
        what=f"capture {capture_id}",
        repair=(
            f"nothing is fitted from it: re-ingest the capture (`workflow ingest COLLECTION` with the "
            f"collection holding {capture_id}/) to rewrite its store"
        ),
        error=DamagedCaptureError,
    )


class CaptureStore:
    """An ingested capture, opened read-only.

    Attributes
    ----------
    path : Path
    attrs : dict
        The group attributes (docs/architecture.md, "Capture store").
    images : catalog.integrity.CheckedArray
        ``(H, W, K, C)`` in the file's own dtype, chunked ``(T, T, K, C)``. Every read checks the
        chunks it touches against the store's chunk list and checksums, and raises
        :class:`catalog.integrity.DamagedCaptureError` (an ``InputError``) naming the capture,
        array and chunk rather than return damaged or filled-in pixels.
    checksummed : bool
        False for a store ingested before checksums existed (read unchecked).
    """

    def __init__(self, path: Path, group):
        from catalog.integrity import INTEGRITY_ATTR, checked

        self.path = path
        self.group = group
        self.attrs = dict(group.attrs)
        self.checksummed = bool(self.attrs.get(INTEGRITY_ATTR))
        self.images = checked(group, path, "images", capture_label(str(self.attrs.get("id", path.stem))))

    @property
    def id(self) -> str:
        return self.attrs["id"]

    @property
    def tile(self) -> int:
        return int(self.attrs["tile"])

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return tuple(self.images.shape)

    def light_dirs_nominal(self) -> np.ndarray:
        """Unit light directions ``(K, 3)`` float32 from the painting's centre."""
        return nominal_directions(self.attrs["lights"], self.attrs["light_kind"])

    def read_tile(self, rows: slice, cols: slice) -> np.ndarray:
        """The raw pixels of one tile, ``(h, w, K, C)`` in the store's dtype (checked chunks only)."""
        return self.images[rows, cols]


def open_capture(path: str | Path) -> CaptureStore:
    """Open ``captures/<id>.zarr`` written by ``workflow ingest``.

    Raises
    ------
    InputError
        Missing, not a zarr group, or not marked complete (never a half-written store).
    """
    import zarr

    path = Path(path)
    if not path.exists():
        raise InputError("no ingested capture here (run 'workflow ingest' first)", path=str(path))
    try:
        group = zarr.open_group(store=str(path), mode="r")
    except Exception as exc:
        raise InputError(f"not a capture store ({type(exc).__name__}: {exc})", path=str(path)) from None
    if group.attrs.get("complete") is not True:
        raise InputError(
            "capture store is incomplete (an interrupted ingest?); re-run ingest", path=str(path)
        )
    if group.attrs.get("schema_version") != STORE_SCHEMA_VERSION:
        raise InputError(
            f"capture store schema {group.attrs.get('schema_version')!r} is not {STORE_SCHEMA_VERSION}; "
            "re-ingest the capture",
            path=str(path),
        )
    return CaptureStore(path, group)


@functools.lru_cache(maxsize=16)
def _open_capture_as(path: str, identity: tuple[int, int, int]) -> CaptureStore:
    return open_capture(path)


def open_capture_cached(path: str | Path) -> CaptureStore:
    """:func:`open_capture`, kept in this process for as long as the store on disk is the same one.

    A pipeline stage opens the store for every tile it reads, and opening (the group's metadata
    and chunk list) took about 6 ms, a sixth of the default's work on a 256 x 256 tile. The cache
    key is the path with the inode, modification time and size of the store's ``zarr.json``: a
    re-ingested store is a new folder renamed into place, so it is opened afresh, and a missing or
    incomplete one still raises :func:`open_capture`'s error.
    """
    try:
        st = (Path(path) / "zarr.json").stat()
    except OSError:
        return open_capture(path)
    return _open_capture_as(str(path), (st.st_ino, st.st_mtime_ns, st.st_size))


def list_captures(home: str | Path) -> list[str]:
    """Ids of the complete capture stores in a home, sorted (incomplete ones are not listed)."""
    d = captures_dir(home)
    if not d.is_dir():
        return []
    out = []
    for p in sorted(d.glob("*.zarr")):
        try:
            open_capture(p)
        except InputError:
            continue
        out.append(p.name[: -len(".zarr")])
    return out


def select_ids(known: list[str], ids, *, noun: str, listed: str, path) -> list[str]:
    """The ``known`` ids that are in ``ids`` (all of them when ``ids`` is empty), in ``known``'s order.

    An id not in ``known`` is an InputError naming it and listing what exists:
    ``no <noun> X (<listed>: a, b)``, about ``path``.
    """
    if not ids:
        return list(known)
    missing = sorted(set(ids) - set(known))
    if missing:
        raise InputError(
            f"no {noun} {', '.join(missing)} ({listed}: {', '.join(known) or 'none'})", path=str(path)
        )
    return [k for k in known if k in set(ids)]
