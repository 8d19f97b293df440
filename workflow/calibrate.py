"""Sphere calibration: light directions (or positions) for a capture that has no ``.lp`` file.

``workflow calibrate CAPTURE`` and ``workflow ingest`` of a folder with ``calibrate = "sphere"``
both come here. The science is in :mod:`paintlight.sphere`; this module reads the photographs
(as little of each as its format allows), runs it, and writes the results: a standard ``.lp``
and a ``[calibration]`` table in ``capture.toml`` saying where the lights came from.

Reading. Detection needs only a coarse picture: up to :data:`DETECT_IMAGES` photographs spread
through the capture, reduced so that the long side is about :data:`DETECT_SIDE` pixels (JPEG
decodes reduced directly, by DCT scaling; other formats are block-averaged). The sub-pixel work
needs full resolution, but only a window around each sphere: TIFF reads just the strips or tiles
that window touches; JPEG, PNG and EXR decode whole (their codecs cannot decode a region), on two
threads.

Every problem is an :class:`paintlight.errors.InputError` naming the file; nothing is written
unless the whole calibration succeeds.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from paintlight import sphere as sph
from paintlight.color import decode, encode
from paintlight.errors import InputError
from workflow.capture import (
    DTYPE_MAX,
    MIN_LIGHTS,
    check_image_headers,
    parse_capture_toml,
    parse_lp_text,
    toml_value,
)
from workflow.imageio import IMAGE_SUFFIXES, ImageInfo, read_header, read_image

DETECT_IMAGES = 9
"""Photographs whose median is searched for spheres (see :data:`BRIGHT`)."""
BRIGHT = 75
"""Percentile over the photographs of the picture the spheres are found and outlined in. A black
sphere is dark in nearly every photograph (its highlight is a small spot that moves), dark paint
is not: lit from some side it brightens. The upper quartile keeps the sphere dark and lifts the
paint, better than the median; a highlight lands on a given point of the sphere in only a few
photographs, so it is left out, unlike in the maximum."""
DETECT_SIDE = 800
"""Long side, in pixels, of the reduced images searched for spheres."""
MIN_SPHERE_DIAMETER = 40
"""Smallest sphere found without ``--sphere`` (full-resolution pixels across)."""
WORK_RADIUS = 75
"""Sphere radius (pixels) below which a JPEG is not decoded reduced for the sub-pixel work: the
accuracy target is met from 150 px across, so a sphere 300 px or more across works at half size
(and so on, to an eighth)."""
WINDOW = 1.25
"""Half-side of the window read around a sphere, in radii (room for the silhouette's outside)."""
MAX_SPREAD = 0.05
"""Largest share of a disc its highlight may cover for the disc to count as a mirror sphere."""
MASK_MARGIN = 0.04
"""The mask over a sphere's pixels is its circle grown by this fraction of the radius plus 2 px."""

_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


@dataclass
class PhotoResult:
    """One photograph's calibration: its highlight on every sphere and the light it gives."""

    name: str
    highlights: list[sph.Highlight]
    light: tuple[float, float, float] | None
    status: str
    detail: str = ""
    miss_mm: float | None = None

    @property
    def confidence(self) -> float:
        return float(min(h.confidence for h in self.highlights)) if self.highlights else 0.0

    def to_dict(self) -> dict:
        return {
            "image": self.name,
            "status": self.status,
            "detail": self.detail,
            "confidence": round(self.confidence, 4),
            "light": None if self.light is None else [round(v, 6) for v in self.light],
            "highlights": [
                {
                    "x": round(h.x, 3),
                    "y": round(h.y, 3),
                    "confidence": round(h.confidence, 4),
                    "status": h.status,
                }
                for h in self.highlights
            ],
            **({"ray_miss_mm": round(self.miss_mm, 3)} if self.miss_mm is not None else {}),
        }


@dataclass
class Calibration:
    """The outcome of a sphere calibration (or of reusing another capture's ``.lp``).

    Attributes
    ----------
    folder : Path
    image_files : list of str
        Every photograph of the folder, sorted.
    photos : list of PhotoResult
        One per photograph, in ``image_files`` order (excluded ones have status ``"excluded"``).
    spheres : list of Circle
        Sub-pixel silhouettes, full-resolution pixels.
    light_kind : str
    width, height : int
    source : str
        ``"sphere"`` or ``"reused"``.
    reused_from : str or None
    """

    folder: Path
    image_files: list[str]
    photos: list[PhotoResult]
    spheres: list[sph.Circle]
    light_kind: str
    width: int
    height: int
    source: str = "sphere"
    reused_from: str | None = None
    headers: list[ImageInfo] = field(default_factory=list)

    @property
    def used(self) -> list[PhotoResult]:
        return [p for p in self.photos if p.status == "ok"]

    @property
    def excluded(self) -> list[str]:
        return [p.name for p in self.photos if p.status == "excluded"]

    @property
    def flagged(self) -> list[PhotoResult]:
        return [p for p in self.photos if p.status not in ("ok", "excluded")]

    def lights(self) -> np.ndarray:
        return np.array([p.light for p in self.used], np.float64).reshape(-1, 3)

    def mask_circles(self) -> list[list[float]]:
        """Circles (x, y, r) covering the spheres' pixels, to leave out of the fit."""
        return [sph.Circle(c.x, c.y, c.r * (1 + MASK_MARGIN) + 2.0).as_list() for c in self.spheres]

    def lp_text(self) -> str:
        lines = [str(len(self.used))]
        for p in self.used:
            x, y, z = p.light
            lines.append(f"{p.name} {x:.6f} {y:.6f} {z:.6f}")
        return "\n".join(lines) + "\n"

    def record(self, lp_name: str | None) -> dict:
        """The ``[calibration]`` table: where the lights came from (and the mask)."""
        rec = {
            "source": self.source,
            "spheres": [c.as_list() for c in self.spheres],
            "image_size": [self.width, self.height],
            "excluded": list(self.excluded),
            "lights_used": len(self.used),
        }
        if lp_name is not None:
            rec["lp"] = lp_name
        if self.reused_from is not None:
            rec["from"] = self.reused_from
        return rec


# ------------------------------------------------------------------------------------------ reading


def capture_images(folder: Path) -> list[Path]:
    """The photographs of a capture folder without a ``.lp``: every image file in it, by name."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _luminance(raw: np.ndarray, saturation: float, colorspace: str) -> np.ndarray:
    """Linear luminance in [0, 1] (1 = clip level) of ``(h, w, C)`` raw values.

    8- and 16-bit values are linearised by table (one decode per possible value, not per pixel).
    """
    if raw.dtype in (np.uint8, np.uint16):
        levels = np.arange(np.iinfo(raw.dtype).max + 1, dtype=np.float32)
        lin = decode(np.clip(levels / np.float32(saturation), 0.0, 1.0), colorspace).astype(np.float32)[raw]
    else:
        lin = decode(np.clip(raw.astype(np.float32) / np.float32(saturation), 0.0, 1.0), colorspace)
    return lin[..., 0] if lin.shape[-1] == 1 else lin @ _LUMA


def _read_reduced(info: ImageInfo, scale: int, max_pixels: int | None) -> np.ndarray:
    """``(ceil(H / s), ceil(W / s), C)`` raw values averaged over ``s x s`` blocks."""
    path = Path(info.path)
    if info.format == "jpeg" and scale > 1:
        from PIL import Image

        try:
            with warnings.catch_warnings():
                # the pixel limit was checked on the header (check_size); Pillow's own, lower
                # bomb warning would only repeat it
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                with Image.open(path) as im:
                    im.draft(im.mode, (-(-info.width // scale), -(-info.height // scale)))
                    arr = np.asarray(im.convert("L" if info.channels == 1 else "RGB"))
        except Exception as exc:
            raise InputError(
                f"corrupt JPEG image data ({type(exc).__name__}: {exc})", path=str(path)
            ) from None
        return arr[..., None] if arr.ndim == 2 else arr
    arr, _ = read_image(path, max_pixels)
    if scale == 1:
        return arr
    h, w = -(-info.height // scale) * scale, -(-info.width // scale) * scale
    pad = np.pad(arr.astype(np.float32), ((0, h - arr.shape[0]), (0, w - arr.shape[1]), (0, 0)), mode="edge")
    return pad.reshape(h // scale, scale, w // scale, scale, -1).mean(axis=(1, 3))


def _read_window(info: ImageInfo, rows: slice, cols: slice, max_pixels: int | None) -> np.ndarray:
    """The raw pixels ``[rows, cols]`` of a photograph; TIFF reads only the strips it needs."""
    path = Path(info.path)
    if info.format == "tiff":
        import tifffile
        import zarr

        try:
            with tifffile.TiffFile(path) as tf:
                page = tf.pages[0]
                separate = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE and page.samplesperpixel > 1
                store = page.aszarr()
                try:
                    z = zarr.open(store, mode="r")
                    arr = np.moveaxis(z[:, rows, cols], 0, -1) if separate else z[rows, cols]
                finally:
                    store.close()
        except Exception as exc:
            raise InputError(
                f"corrupt TIFF image data ({type(exc).__name__}: {exc})", path=str(path)
            ) from None
        arr = np.asarray(arr)
        arr = arr[..., None] if arr.ndim == 2 else arr[..., : info.channels]
        return arr.astype(np.float32) if arr.dtype.kind == "f" else arr
    arr, _ = read_image(path, max_pixels)
    return arr[rows, cols]


def _full_scale(h: sph.Highlight, s: int) -> sph.Highlight:
    """A highlight found at reduced scale ``s``, in full-resolution pixel coordinates."""
    if s == 1:
        return h
    return replace(h, x=(h.x + 0.5) * s - 0.5, y=(h.y + 0.5) * s - 0.5)


def _workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


# -------------------------------------------------------------------------------------- calibration


def _detect(headers, saturation, colorspace, max_pixels, folder: Path) -> list[sph.Circle]:
    info = headers[0]
    long_side = max(info.width, info.height)
    scale = 1
    while scale < 8 and long_side / (2 * scale) >= DETECT_SIDE:
        scale *= 2
    pick = np.unique(np.linspace(0, len(headers) - 1, min(DETECT_IMAGES, len(headers))).round().astype(int))
    with ThreadPoolExecutor(_workers()) as pool:
        small = list(pool.map(lambda i: _read_reduced(headers[i], scale, max_pixels), pick))
    lums = [_luminance(a, saturation, colorspace) for a in small]
    lum = np.percentile(np.stack(lums), BRIGHT, axis=0)
    # thresholds spread evenly in a perceptual scale separate a black sphere from dark paint
    # better than in linear light, where every dark value crowds near zero
    found = sph.find_dark_discs(encode(lum, "srgb"), min_radius=max(4.0, MIN_SPHERE_DIAMETER / 2 / scale))
    # a whole outline, or (to say so rather than "no sphere") one cut by the frame edge
    good = [
        c
        for c in found
        if (c.inliers >= 0.7 and c.arc_deg >= 300)
        or (c.touches_edge and c.inliers >= 0.8 and c.arc_deg >= 240)
    ]
    # a dark round patch of paint (gold leaf seen away from the mirror angle) is not a sphere:
    # a mirror shows a small highlight in most photographs, a flat patch a broad sheen or none
    good = [c for c in good if _mirror_like(c.circle, lums)]
    if not good:
        raise InputError(
            "no sphere found: no dark round region of at least "
            f"{MIN_SPHERE_DIAMETER} px across in the upper quartile of {len(pick)} photographs "
            "(give it with --sphere X,Y,R)",
            path=str(folder),
        )
    for c in good:
        if c.touches_edge:
            full = c.circle.scaled(scale)
            raise InputError(
                f"the sphere at x = {full.x:.0f}, y = {full.y:.0f} (radius {full.r:.0f} px) touches the "
                "frame edge: its outline, needed to find its centre, is cut off",
                path=str(folder),
            )
    return [c.circle.scaled(scale) for c in good]


def _mirror_like(circle: sph.Circle, lums: list[np.ndarray]) -> bool:
    """Whether a disc behaves as a mirror sphere in the detection photographs.

    A mirror shows a compact highlight (under :data:`MAX_SPREAD` of the disc) in at least half of
    them, and the highlight moves with the light (its positions scatter over more than a tenth of
    the radius); a flat patch shows a broad sheen or none, and a bright fleck of paint on a dark
    patch stays put. Too small to tell (under 6 px radius at the detection scale): taken on its
    shape alone.
    """
    if circle.r < 6:
        return True
    spots = []
    H, W = lums[0].shape
    r0, c0 = max(int(circle.y - circle.r) - 1, 0), max(int(circle.x - circle.r) - 1, 0)
    r1, c1 = min(int(circle.y + circle.r) + 2, H), min(int(circle.x + circle.r) + 2, W)
    for lum in lums:
        h = sph.locate_highlight(lum[r0:r1, c0:c1], circle, (r0, c0))
        if h.status in ("ok", "saturated") and h.spread < MAX_SPREAD:
            spots.append((h.x, h.y))
    if len(spots) < max(2, len(lums) / 2):
        return False
    xy = np.array(spots)
    return float(np.sqrt(np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1)))) > 0.1 * circle.r


def _check_given(circle: sph.Circle, W: int, H: int, folder: Path) -> None:
    if circle.r <= 2:
        raise InputError(f"--sphere radius {circle.r:g} is too small", path=str(folder))
    if (
        circle.x - circle.r < 1
        or circle.y - circle.r < 1
        or circle.x + circle.r > W - 2
        or circle.y + circle.r > H - 2
    ):
        raise InputError(
            f"the sphere at x = {circle.x:g}, y = {circle.y:g} (radius {circle.r:g} px) touches or crosses "
            f"the frame edge of the {W} x {H} photographs",
            path=str(folder),
        )


def calibrate_capture(
    folder: str | Path,
    *,
    spheres: list[tuple[float, float, float]] | None = None,
    exclude: list[str] | tuple = (),
    meta: dict | None = None,
    max_pixels: int | None = None,
    sphere_z_mm: float | None = None,
) -> Calibration:
    """Calibrate the lights of a capture folder from the sphere(s) in its photographs.

    Parameters
    ----------
    folder : path
        A capture folder; every image file in it is one photograph (sorted by name).
    spheres : list of (x, y, r), optional
        Circles to use instead of detection (pixels, x = column, pixel centres on integers);
        they are still refined to a fraction of a pixel.
    exclude : list of str
        Photographs to leave out (their file names).
    meta : dict, optional
        The parsed ``capture.toml`` (default: read from the folder). Its ``lights``,
        ``colorspace``, ``saturation``, ``width_mm`` and ``height_mm`` are honoured.
    sphere_z_mm : float, optional
        Height of the spheres' centres above the painting plane for near lights (default:
        their radius, spheres resting on the plane).

    Returns
    -------
    Calibration
        Flagged photographs (missing, doubled or saturated highlight) are listed, not dropped;
        :func:`check_calibration` refuses them.

    Raises
    ------
    InputError
        No photographs, photographs of different sizes, an unknown ``exclude`` name, no sphere
        found, a sphere touching the frame edge, near lights with fewer than two spheres.
    """
    folder = Path(folder)
    if meta is None:
        meta = read_toml(folder)
    paths = capture_images(folder)
    if not paths:
        raise InputError("no photographs (JPEG, PNG, TIFF or EXR) in the capture folder", path=str(folder))
    names = [p.name for p in paths]
    for e in exclude:
        if e not in names:
            raise InputError(f"--exclude {e!r}: no such photograph in the capture", path=str(folder))
    headers = check_image_headers(paths, max_pixels)
    info = headers[0]
    H, W = info.height, info.width
    saturation = float(meta.get("saturation", DTYPE_MAX[info.dtype]))
    colorspace = meta.get("colorspace", "linear" if info.dtype == "float32" else "srgb")
    light_kind = meta.get("lights", "directions")

    if spheres:
        circles = [sph.Circle(*map(float, s)) for s in spheres]
        for c in circles:
            _check_given(c, W, H, folder)
    else:
        given = meta.get("spheres")
        if given:
            circles = [sph.Circle(*map(float, s)) for s in given]
            for c in circles:
                _check_given(c, W, H, folder)
        else:
            circles = _detect(headers, saturation, colorspace, max_pixels, folder)
    if light_kind == "positions" and len(circles) < 2:
        raise InputError(
            f'lights = "positions" needs two spheres to place a near light, found {len(circles)}',
            path=str(folder),
        )

    # JPEG cannot decode a region, but it decodes reduced (DCT scaling) several times faster:
    # spheres much larger than needed are worked on at a reduced scale ``ws`` that keeps their
    # radius at least WORK_RADIUS pixels (the accuracy is relative to the radius).
    ws = 1
    if info.format == "jpeg":
        while ws < 8 and min(c.r for c in circles) / (2 * ws) >= WORK_RADIUS:
            ws *= 2
    work = [sph.Circle((c.x + 0.5) / ws - 0.5, (c.y + 0.5) / ws - 0.5, c.r / ws) for c in circles]
    Hw, Ww = -(-H // ws), -(-W // ws)
    # one window per sphere, read from every photograph that is not excluded
    wins = []
    for c in work:
        r0, r1 = max(int(c.y - WINDOW * c.r), 0), min(int(c.y + WINDOW * c.r) + 2, Hw)
        c0, c1 = max(int(c.x - WINDOW * c.r), 0), min(int(c.x + WINDOW * c.r) + 2, Ww)
        wins.append((slice(r0, r1), slice(c0, c1)))
    keep = [i for i, n in enumerate(names) if n not in set(exclude)]

    def windows(i):
        if headers[i].format == "tiff":
            return [
                _luminance(_read_window(headers[i], rs, cs, max_pixels), saturation, colorspace)
                for rs, cs in wins
            ]
        full = _read_reduced(headers[i], ws, max_pixels) if ws > 1 else read_image(paths[i], max_pixels)[0]
        return [_luminance(full[rs, cs], saturation, colorspace) for rs, cs in wins]

    with ThreadPoolExecutor(_workers()) as pool:
        crops = list(pool.map(windows, keep))

    refined = []
    for s, (c, (rs, cs)) in enumerate(zip(work, wins, strict=True)):
        med = np.percentile(np.stack([cr[s] for cr in crops]), BRIGHT, axis=0)
        local = sph.refine_circle(med, c.shifted(-cs.start, -rs.start))
        if (
            abs(local.r - c.r) > 0.2 * c.r
            or math.hypot(local.x + cs.start - c.x, local.y + rs.start - c.y) > 0.2 * c.r
        ):
            local = c.shifted(-cs.start, -rs.start)  # the edge was not found: keep the coarse circle
        refined.append(local.shifted(cs.start, rs.start))

    full_circles = [c.scaled(ws) for c in refined]
    photos: list[PhotoResult] = []
    crop_of = dict(zip(keep, crops, strict=True))
    for i, name in enumerate(names):
        if i not in crop_of:
            photos.append(PhotoResult(name, [], None, "excluded"))
            continue
        hls = [
            _full_scale(sph.locate_highlight(crop_of[i][s], c, (rs.start, cs.start), saturation=1.0), ws)
            for s, (c, (rs, cs)) in enumerate(zip(refined, wins, strict=True))
        ]
        bad = [h for h in hls if not h.ok]
        if bad:
            photos.append(PhotoResult(name, hls, None, bad[0].status, bad[0].detail))
            continue
        if light_kind == "positions":
            width_mm = meta.get("width_mm") or (meta["height_mm"] * W / H if meta.get("height_mm") else None)
            if width_mm is None:
                raise InputError('lights = "positions" needs width_mm in capture.toml', path=str(folder))
            height_mm = meta.get("height_mm") or width_mm * H / W
            pts = np.stack(
                [
                    sph.highlight_point_mm(c, h.normal, H, W, width_mm, height_mm, sphere_z_mm)
                    for c, h in zip(full_circles, hls, strict=True)
                ]
            )[:, None]
            dirs = np.array([h.direction for h in hls])[:, None]
            try:
                X, miss = sph.triangulate_lights(pts, dirs)
            except ValueError as exc:
                photos.append(PhotoResult(name, hls, None, "missing", str(exc)))
                continue
            if X[0, 2] <= 0:
                photos.append(
                    PhotoResult(
                        name, hls, None, "missing", "the rays from the spheres meet behind the painting"
                    )
                )
                continue
            photos.append(PhotoResult(name, hls, tuple(float(v) for v in X[0]), "ok", miss_mm=float(miss[0])))
        else:
            w = np.array([max(h.confidence, 1e-3) for h in hls])
            d = np.einsum("s,sc->c", w, np.array([h.direction for h in hls]))
            d /= np.linalg.norm(d)
            photos.append(PhotoResult(name, hls, tuple(float(v) for v in d), "ok"))
    return Calibration(folder, names, photos, full_circles, light_kind, W, H, headers=headers)


def check_calibration(cal: Calibration, how_to_exclude: str = "--exclude NAME") -> None:
    """Refuse flagged photographs (unless excluded) and fewer than :data:`MIN_LIGHTS` usable ones."""
    flagged = cal.flagged
    if flagged:
        first = flagged[0]
        more = f"; also flagged: {', '.join(p.name for p in flagged[1:])}" if len(flagged) > 1 else ""
        raise InputError(
            f"highlight {first.status}: {first.detail}{more}; check the photograph(s), then drop them "
            f"with {how_to_exclude}",
            path=str(cal.folder / first.name),
        )
    if len(cal.used) < MIN_LIGHTS:
        raise InputError(
            f"a highlight was found in only {len(cal.used)} photograph(s); "
            f"a capture needs at least {MIN_LIGHTS}",
            path=str(cal.folder),
        )
    lights = cal.lights()
    below = np.nonzero(lights[:, 2] <= 0)[0]
    if below.size:
        raise InputError(
            f"the sphere puts the light at or below the horizon (z = {lights[below[0], 2]:.4f})",
            path=str(cal.folder / cal.used[below[0]].name),
        )


# ----------------------------------------------------------------------------------------- reusing


def reuse_lp(
    folder: str | Path, other_lp: str | Path, *, exclude=(), max_pixels: int | None = None
) -> Calibration:
    """Give a capture the lights of another capture taken with the same rig.

    The other ``.lp``'s lights are assigned in order to this folder's photographs (sorted by name,
    less ``exclude``). The counts must agree, and so must the image size: the other capture's
    size is read from its ``capture.toml`` ``[calibration]`` record or, failing that, from the
    header of the first photograph its ``.lp`` names.
    """
    folder = Path(folder)
    other = Path(other_lp)
    try:
        text = other.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("light file not found", path=str(other)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read light file: {exc}", path=str(other)) from None
    entries = parse_lp_text(text, str(other))
    paths = capture_images(folder)
    names = [p.name for p in paths]
    for e in exclude:
        if e not in names:
            raise InputError(f"--exclude {e!r}: no such photograph in the capture", path=str(folder))
    headers = check_image_headers(paths, max_pixels) if paths else []
    if not paths:
        raise InputError("no photographs (JPEG, PNG, TIFF or EXR) in the capture folder", path=str(folder))
    used = [n for n in names if n not in set(exclude)]
    if len(used) != len(entries):
        raise InputError(
            f"{other.name} has {len(entries)} lights but the capture has {len(used)} photographs"
            + (f" ({len(exclude)} excluded)" if exclude else ""),
            path=str(other),
            line=1,
        )
    size = _other_size(other, entries)
    if size is None:
        raise InputError(
            "cannot check the image size this light file was calibrated for: no [calibration] "
            "image_size in its capture.toml and none of its photographs beside it",
            path=str(other),
        )
    W, H = headers[0].width, headers[0].height
    if tuple(size) != (W, H):
        raise InputError(
            f"{other.name} was calibrated on {size[0]} x {size[1]} photographs "
            f"but this capture's are {W} x {H}",
            path=str(other),
        )
    meta = read_toml(folder)
    photos = []
    it = iter(entries)
    for n in names:
        if n in set(exclude):
            photos.append(PhotoResult(n, [], None, "excluded"))
        else:
            e = next(it)
            photos.append(PhotoResult(n, [], tuple(float(v) for v in e.xyz), "ok"))
    other_meta = _read_toml_quiet(other.parent)
    spheres = [sph.Circle(*s) for s in (other_meta.get("calibration", {}).get("spheres") or [])]
    return Calibration(
        folder,
        names,
        photos,
        spheres,
        meta.get("lights", "directions"),
        W,
        H,
        source="reused",
        reused_from=str(other.resolve()),
        headers=headers,
    )


def _read_toml_quiet(folder: Path) -> dict:
    p = folder / "capture.toml"
    try:
        return tomllib.loads(p.read_text(encoding="utf-8")) if p.is_file() else {}
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return {}


def _other_size(other: Path, entries) -> tuple[int, int] | None:
    rec = _read_toml_quiet(other.parent).get("calibration", {})
    size = rec.get("image_size") if isinstance(rec, dict) else None
    if isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) for v in size):
        return size[0], size[1]
    for e in entries:
        p = other.parent / e.name
        if p.is_file():
            info = read_header(p)
            return info.width, info.height
    return None


# ---------------------------------------------------------------------------------------- writing


def read_toml(folder: Path) -> dict:
    p = folder / "capture.toml"
    if not p.is_file():
        return {}
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", path=str(p)) from None
    return parse_capture_toml(text, str(p))


def toml_with_record(text: str, record: dict) -> str:
    """``capture.toml`` text with its ``[calibration]`` table replaced by (or added as) ``record``.

    The rest of the file is kept byte for byte: the table is cut from its header to the next
    table header (or the end) and the new one appended at the end, where top-level keys cannot
    fall into it.
    """
    m = re.search(r"^[ \t]*\[[ \t]*calibration[ \t]*\][^\n]*\n?", text, flags=re.MULTILINE)
    if m:
        nxt = re.search(r"^[ \t]*\[", text[m.end() :], flags=re.MULTILINE)
        end = m.end() + nxt.start() if nxt else len(text)
        text = text[: m.start()] + text[end:]
    if text and not text.endswith("\n"):
        text += "\n"
    body = "".join(f"{k} = {toml_value(v)}\n" for k, v in record.items())
    return text + ("\n" if text.strip() else "") + "[calibration]\n" + body


def _atomic_write(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    return tmp


def write_calibration(cal: Calibration, lp_path: str | Path | None = None) -> tuple[Path, Path | None]:
    """Write the ``.lp`` and record the calibration in the capture's ``capture.toml``.

    The default ``.lp`` is the one the last calibration recorded, else
    ``<folder>/<folder name>.lp``. A capture has exactly one ``.lp``, so a different ``.lp``
    already in the folder is an error (name it with ``-o`` to replace it). The record goes into
    ``capture.toml`` only when the ``.lp`` is the capture's own (in its folder).
    Both files are written to temporaries first and renamed into place.
    """
    folder = cal.folder
    if lp_path is None:
        # calibrating again: the light file the last calibration wrote, else <folder name>.lp
        recorded = _read_toml_quiet(folder).get("calibration", {})
        name = recorded.get("lp") if isinstance(recorded, dict) else None
        lp_path = folder / (
            name if isinstance(name, str) and "/" not in name else f"{Path(os.path.abspath(folder)).name}.lp"
        )
    lp = Path(lp_path)
    inside = lp.resolve().parent == folder.resolve()
    if inside:
        others = [
            p
            for p in folder.iterdir()
            if p.is_file() and p.suffix.lower() == ".lp" and p.resolve() != lp.resolve()
        ]
        if others:
            raise InputError(
                f"the capture already has a light file {others[0].name}; remove it, or pass "
                f"-o {others[0].name} to replace it",
                path=str(folder),
            )
    if not lp.parent.is_dir():
        raise InputError("folder for the light file does not exist", path=str(lp))
    toml_path = folder / "capture.toml"
    toml_tmp = None
    if inside:
        old = toml_path.read_text(encoding="utf-8") if toml_path.is_file() else ""
        new = toml_with_record(old, cal.record(lp.name))
        parse_capture_toml(new, str(toml_path))  # what is written must read back
        toml_tmp = _atomic_write(toml_path, new)
    lp_tmp = _atomic_write(lp, cal.lp_text())
    os.replace(lp_tmp, lp)
    if toml_tmp is not None:
        os.replace(toml_tmp, toml_path)
    return lp, (toml_path if inside else None)
