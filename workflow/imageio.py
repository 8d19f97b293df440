"""Reading and writing capture images: JPEG, PNG (8/16 bit), TIFF (8/16 bit, float), OpenEXR (float).

Every reader returns the file's own pixel values in its own dtype (``uint8``, ``uint16`` or
``float32``) as an ``(H, W, C)`` array with ``C`` 1 or 3 (alpha is dropped: a capture is lit
reflectance, not compositing). Pillow is deliberately not used: it silently reads 16-bit RGB PNG
and TIFF as 8-bit. PNG and JPEG go through imagecodecs, TIFF through tifffile,
EXR through OpenEXR 3.

Decompression bombs: :func:`read_header` reads only the header, and :func:`read_image` refuses any
image above ``max_pixels`` (default :data:`DEFAULT_MAX_PIXELS`, or ``$PAINTLIGHT_MAX_PIXELS``)
*before* it decodes anything. :func:`check_complete` is a cheap structural test (end-of-image
markers, strip offsets inside the file) that catches truncated files without decoding them.

Every failure is a :class:`paintlight.errors.InputError` naming the file.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from paintlight.errors import InputError

DEFAULT_MAX_PIXELS = 250_000_000
"""Largest image (width x height) read without an explicit larger limit: 250 megapixels."""

SUFFIX_FORMAT = {
    ".jpg": "jpeg",
    ".jpeg": "jpeg",
    ".png": "png",
    ".tif": "tiff",
    ".tiff": "tiff",
    ".exr": "exr",
}
IMAGE_SUFFIXES = frozenset(SUFFIX_FORMAT)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_EXR_MAGIC = b"\x76\x2f\x31\x01"
# JPEG start-of-frame markers: C0-CF except DHT (C4), JPG (C8) and DAC (CC).
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


@dataclass(frozen=True)
class ImageInfo:
    """What the header says about an image (no pixels decoded).

    Attributes
    ----------
    path : str
    format : str
        ``"jpeg"``, ``"png"``, ``"tiff"`` or ``"exr"``.
    height, width : int
    channels : int
        1 (grey) or 3 (RGB), after dropping any alpha channel.
    dtype : str
        ``"uint8"``, ``"uint16"`` or ``"float32"``: what :func:`read_image` returns.
    """

    path: str
    format: str
    height: int
    width: int
    channels: int
    dtype: str

    @property
    def n_pixels(self) -> int:
        return self.height * self.width

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, self.channels)


def max_pixels_limit(max_pixels: int | None = None) -> int:
    """The decompression-bomb limit: ``max_pixels``, else ``$PAINTLIGHT_MAX_PIXELS``, else 250 MP."""
    if max_pixels is not None:
        value, source = max_pixels, "max_pixels"
    elif os.environ.get("PAINTLIGHT_MAX_PIXELS"):
        value, source = os.environ["PAINTLIGHT_MAX_PIXELS"], "PAINTLIGHT_MAX_PIXELS"
    else:
        return DEFAULT_MAX_PIXELS
    try:
        n = int(float(value))
    except ValueError:
        raise InputError(f"{source} must be a whole number of pixels, got {value!r}") from None
    if n <= 0:
        raise InputError(f"{source} must be positive, got {value!r}")
    return n


def image_format(path: str | os.PathLike) -> str:
    """The format implied by the file name's suffix; InputError for anything else."""
    fmt = SUFFIX_FORMAT.get(Path(path).suffix.lower())
    if fmt is None:
        raise InputError(
            f"unsupported image type {Path(path).suffix!r} (use JPEG, PNG, TIFF or EXR)", path=str(path)
        )
    return fmt


def _read_prefix(path: Path, n: int) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except FileNotFoundError:
        raise InputError("image file not found", path=str(path)) from None
    except IsADirectoryError:
        raise InputError("is a folder, not an image file", path=str(path)) from None
    except OSError as exc:
        raise InputError(f"cannot read image: {exc.strerror or exc}", path=str(path)) from None


def _png_header(path: Path) -> ImageInfo:
    head = _read_prefix(path, 33)
    if len(head) < 33 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise InputError("not a PNG file (bad signature or IHDR); the file is corrupt", path=str(path))
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    channels = {0: 1, 2: 3, 3: 3, 4: 1, 6: 3}.get(colour)
    if channels is None or width == 0 or height == 0:
        raise InputError(f"corrupt PNG header (colour type {colour}, {width} x {height})", path=str(path))
    dtype = "uint16" if depth == 16 else "uint8"
    return ImageInfo(str(path), "png", height, width, channels, dtype)


def _jpeg_header(path: Path) -> ImageInfo:
    with open(path, "rb") as f:
        if f.read(2) != b"\xff\xd8":
            raise InputError(
                "not a JPEG file (no start-of-image marker); the file is corrupt", path=str(path)
            )
        # Walk the marker segments up to the first start-of-frame: only the header is read.
        while True:
            b = f.read(1)
            while b and b != b"\xff":
                b = f.read(1)
            while b == b"\xff":
                b = f.read(1)
            if not b:
                raise InputError("truncated JPEG: no frame header found", path=str(path))
            marker = b[0]
            if marker in (0x01,) or 0xD0 <= marker <= 0xD9:
                continue  # markers without a length
            seg = f.read(2)
            if len(seg) < 2:
                raise InputError("truncated JPEG header", path=str(path))
            (length,) = struct.unpack(">H", seg)
            if marker in _JPEG_SOF:
                body = f.read(6)
                if len(body) < 6:
                    raise InputError("truncated JPEG frame header", path=str(path))
                precision, height, width, ncomp = struct.unpack(">BHHB", body)
                if precision != 8:
                    raise InputError(f"{precision}-bit JPEG is not supported (8-bit only)", path=str(path))
                if ncomp not in (1, 3) or width == 0 or height == 0:
                    raise InputError(
                        f"unsupported JPEG ({ncomp} components, {width} x {height})", path=str(path)
                    )
                return ImageInfo(str(path), "jpeg", height, width, 1 if ncomp == 1 else 3, "uint8")
            f.seek(length - 2, os.SEEK_CUR)


def _tiff_header(path: Path) -> ImageInfo:
    import tifffile

    try:
        with tifffile.TiffFile(path) as tf:
            page = tf.pages[0]
            height, width = int(page.imagelength), int(page.imagewidth)
            spp, dtype = int(page.samplesperpixel), np.dtype(page.dtype) if page.dtype is not None else None
    except InputError:
        raise
    except Exception as exc:  # tifffile raises many types on corrupt headers
        raise InputError(f"corrupt TIFF ({type(exc).__name__}: {exc})", path=str(path)) from None
    if dtype is None or dtype.name not in ("uint8", "uint16", "float32", "float16"):
        raise InputError(f"unsupported TIFF sample type {dtype} (uint8, uint16 or float32)", path=str(path))
    extra = {1: 1, 2: 1, 3: 3, 4: 3}.get(spp)
    if extra is None:
        raise InputError(f"unsupported TIFF with {spp} samples per pixel", path=str(path))
    name = "float32" if dtype.kind == "f" else dtype.name
    return ImageInfo(str(path), "tiff", height, width, extra, name)


def _exr_header(path: Path) -> ImageInfo:
    import OpenEXR

    if _read_prefix(path, 4) != _EXR_MAGIC:
        raise InputError("not an OpenEXR file (bad magic number); the file is corrupt", path=str(path))
    try:
        header = OpenEXR.File(str(path), header_only=True).header()
    except Exception as exc:
        raise InputError(f"corrupt OpenEXR header ({exc})", path=str(path)) from None
    (x0, y0), (x1, y1) = (tuple(int(v) for v in a) for a in header["dataWindow"])
    names = {c.name for c in header.get("channels", [])}
    channels = 3 if {"R", "G", "B"} <= names else 1 if names else 0
    if channels == 0:
        raise InputError("OpenEXR file has no channels", path=str(path))
    return ImageInfo(str(path), "exr", y1 - y0 + 1, x1 - x0 + 1, channels, "float32")


def read_header(path: str | os.PathLike) -> ImageInfo:
    """Size, channels and dtype of an image from its header only (nothing is decoded).

    Raises
    ------
    InputError
        Unknown suffix, missing file, or a header that does not parse (naming the file).
    """
    path = Path(path)
    fmt = image_format(path)
    _read_prefix(path, 1)  # missing / unreadable files fail here with a clear message
    try:
        return {"png": _png_header, "jpeg": _jpeg_header, "tiff": _tiff_header, "exr": _exr_header}[fmt](path)
    except InputError:
        raise
    except (OSError, struct.error, ValueError) as exc:
        raise InputError(f"corrupt {fmt.upper()} header ({exc})", path=str(path)) from None


def check_size(info: ImageInfo, max_pixels: int | None = None) -> None:
    """Refuse an image whose header claims more than the pixel limit (decompression bombs)."""
    limit = max_pixels_limit(max_pixels)
    if info.n_pixels > limit:
        raise InputError(
            f"image is {info.width} x {info.height} = {info.n_pixels:,} pixels, above the limit of "
            f"{limit:,} (raise it with --max-pixels or PAINTLIGHT_MAX_PIXELS if the file is genuine)",
            path=info.path,
        )


def check_complete(info: ImageInfo) -> None:
    """Cheap test that a file is not truncated, without decoding its pixels.

    PNG must end with its ``IEND`` chunk and JPEG with its end-of-image marker; every TIFF strip or
    tile of the first page must lie inside the file. EXR files are only checked when decoded.
    """
    path = Path(info.path)
    size = path.stat().st_size
    if info.format in ("png", "jpeg"):
        # Some cameras append data after the JPEG end-of-image marker, hence a search in the
        # tail; the window stays in the last quarter so that the EXIF thumbnail's own marker
        # (near the start) cannot make a truncated file look complete.
        window = 64 if info.format == "png" else max(2, min(65536, size // 4))
        with open(path, "rb") as f:
            f.seek(max(0, size - window))
            tail = f.read()
        if info.format == "png" and b"IEND" not in tail:
            raise InputError("truncated PNG: the file ends before its IEND chunk", path=info.path)
        if info.format == "jpeg" and b"\xff\xd9" not in tail:
            raise InputError(
                "truncated JPEG: no end-of-image marker in the last 64 KB of the file", path=info.path
            )
    elif info.format == "tiff":
        import tifffile

        try:
            with tifffile.TiffFile(path) as tf:
                page = tf.pages[0]
                ends = [int(o) + int(n) for o, n in zip(page.dataoffsets, page.databytecounts, strict=True)]
        except Exception as exc:
            raise InputError(f"corrupt TIFF ({type(exc).__name__}: {exc})", path=info.path) from None
        if not ends or max(ends) > size:
            raise InputError(
                f"truncated TIFF: image data runs to byte {max(ends, default=0):,} but the file has {size:,}",
                path=info.path,
            )


def _to_hwc(arr: np.ndarray, path: Path) -> np.ndarray:
    """(H, W) or (H, W, S) -> (H, W, 1 or 3), alpha dropped."""
    if arr.ndim == 2:
        return arr[:, :, None]
    if arr.ndim == 3 and arr.shape[2] in (1, 2):
        return arr[:, :, :1]
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        return arr[:, :, :3]
    raise InputError(f"unexpected decoded image shape {arr.shape}", path=str(path))


def _decode(path: Path, info: ImageInfo) -> np.ndarray:
    import imagecodecs

    if info.format == "png":
        return imagecodecs.png_decode(path.read_bytes())
    if info.format == "jpeg":
        return imagecodecs.jpeg8_decode(path.read_bytes())
    if info.format == "tiff":
        import tifffile

        with tifffile.TiffFile(path) as tf:
            page = tf.pages[0]
            arr = page.asarray()
            if arr.ndim == 3 and page.planarconfig == tifffile.PLANARCONFIG.SEPARATE:
                arr = np.moveaxis(arr, 0, -1)
            return arr
    from catalog.exr import read_exr

    ch, _ = read_exr(path)
    names = ["R", "G", "B"] if all(n in ch for n in "RGB") else [sorted(ch)[0]]
    return np.stack([ch[n] for n in names], axis=-1)


def read_image(path: str | os.PathLike, max_pixels: int | None = None) -> tuple[np.ndarray, ImageInfo]:
    """Decode an image to ``(H, W, C)`` in its own dtype.

    The header is read and the pixel limit checked before anything is decoded.

    Parameters
    ----------
    path : path-like
    max_pixels : int, optional
        Decompression-bomb limit; default ``$PAINTLIGHT_MAX_PIXELS`` or 250 megapixels.

    Returns
    -------
    image : ndarray, (H, W, C), uint8 / uint16 / float32
    info : ImageInfo

    Raises
    ------
    InputError
        Missing, corrupt or truncated file, or an image above the pixel limit.
    """
    path = Path(path)
    info = read_header(path)
    check_size(info, max_pixels)
    check_complete(info)
    try:
        arr = _decode(path, info)
    except InputError:
        raise
    except Exception as exc:  # decoder errors come in many types; all mean a corrupt file
        raise InputError(
            f"corrupt {info.format.upper()} image data ({type(exc).__name__}: {exc})", path=str(path)
        ) from None
    arr = _to_hwc(np.asarray(arr), path)
    if arr.dtype == np.float16 or (arr.dtype.kind == "f" and arr.dtype != np.float32):
        arr = arr.astype(np.float32)
    if arr.shape[:2] != (info.height, info.width) or arr.dtype.name != info.dtype:
        raise InputError(
            f"decoded image is {arr.shape[1]} x {arr.shape[0]} {arr.dtype}, but its header says "
            f"{info.width} x {info.height} {info.dtype}: the file is corrupt",
            path=str(path),
        )
    return np.ascontiguousarray(arr), info


def read_image_into(path: str | os.PathLike, out: np.ndarray, max_pixels: int | None = None) -> bool:
    """Decode a JPEG straight into ``out`` ``(H, W, C)``; False (nothing decoded) for other formats.

    The same checks as :func:`read_image`; no decoded copy of the image is made (ingest decodes
    into its staging area: at 4 MP and 43 lights, 1.2 GB of buffers and copies fewer).

    Raises
    ------
    InputError
        As :func:`read_image`, or ``out`` is not the image's shape and dtype.
    """
    path = Path(path)
    info = read_header(path)
    if info.format != "jpeg":
        return False
    check_size(info, max_pixels)
    check_complete(info)
    if out.shape != (info.height, info.width, info.channels) or out.dtype.name != info.dtype:
        raise InputError(
            f"image is {info.width} x {info.height} x {info.channels} {info.dtype}, expected "
            f"{out.shape[1]} x {out.shape[0]} x {out.shape[2]} {out.dtype}",
            path=str(path),
        )
    import imagecodecs

    try:
        imagecodecs.jpeg8_decode(path.read_bytes(), out=out[:, :, 0] if info.channels == 1 else out)
    except Exception as exc:  # decoder errors come in many types; all mean a corrupt file
        raise InputError(f"corrupt JPEG image data ({type(exc).__name__}: {exc})", path=str(path)) from None
    return True


def _fix_band(arr: np.ndarray, path: Path, info: ImageInfo) -> np.ndarray:
    arr = _to_hwc(np.asarray(arr), path)
    if arr.dtype.kind == "f" and arr.dtype != np.float32:
        arr = arr.astype(np.float32)
    if arr.shape[1] != info.width or arr.shape[2] != info.channels or arr.dtype.name != info.dtype:
        raise InputError(
            f"decoded rows are {arr.shape[1]} wide x {arr.shape[2]} {arr.dtype}, but the header says "
            f"{info.width} x {info.channels} {info.dtype}: the file is corrupt",
            path=str(path),
        )
    return arr


def iter_bands(path: str | os.PathLike, band_rows: int, max_pixels: int | None = None):
    """Yield ``(r0, rows)`` bands of ``band_rows`` rows, ``(h, W, C)`` in the file's dtype.

    TIFF is read band by band through tifffile's zarr view (only the strips or tiles a band
    needs are decoded), so memory is one band, not one image. Other formats decode the whole
    image once (their codecs cannot stream) and yield views of it. Checks as :func:`read_image`.
    """
    path = Path(path)
    info = read_header(path)
    check_size(info, max_pixels)
    check_complete(info)
    if info.format != "tiff":
        arr, _ = read_image(path, max_pixels)
        for r0 in range(0, info.height, band_rows):
            yield r0, arr[r0 : r0 + band_rows]
        return
    import tifffile
    import zarr

    try:
        tf = tifffile.TiffFile(path)
    except Exception as exc:
        raise InputError(f"corrupt TIFF ({type(exc).__name__}: {exc})", path=str(path)) from None
    with tf:
        page = tf.pages[0]
        separate = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE and page.samplesperpixel > 1
        try:
            store = page.aszarr()
            z = zarr.open(store, mode="r")
        except Exception as exc:
            raise InputError(f"corrupt TIFF ({type(exc).__name__}: {exc})", path=str(path)) from None
        try:
            for r0 in range(0, info.height, band_rows):
                try:
                    band = z[:, r0 : r0 + band_rows] if separate else z[r0 : r0 + band_rows]
                except Exception as exc:
                    raise InputError(
                        f"corrupt TIFF image data ({type(exc).__name__}: {exc})", path=str(path)
                    ) from None
                if separate:
                    band = np.moveaxis(band, 0, -1)
                yield r0, _fix_band(band, path, info)
        finally:
            store.close()


def write_image(path: str | os.PathLike, image: np.ndarray, *, quality: int = 95) -> Path:
    """Write ``(H, W)`` or ``(H, W, C)`` pixels in the format the suffix names.

    PNG: uint8 or uint16. JPEG: uint8 (``quality`` 1-100). TIFF: uint8, uint16 or float32 (zlib).
    EXR: float32 or float16, ZIP compression, channels R, G, B (or Y for one channel).
    """
    path = Path(path)
    fmt = image_format(path)
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    allowed = {
        "png": ("uint8", "uint16"),
        "jpeg": ("uint8",),
        "tiff": ("uint8", "uint16", "float32"),
        "exr": ("float32", "float16"),
    }[fmt]
    if image.dtype.name not in allowed:
        raise InputError(
            f"cannot write {image.dtype} as {fmt} (allowed: {', '.join(allowed)})", path=str(path)
        )
    image = np.ascontiguousarray(image)
    if fmt == "png":
        import imagecodecs

        path.write_bytes(imagecodecs.png_encode(image, level=6))
    elif fmt == "jpeg":
        import imagecodecs

        path.write_bytes(imagecodecs.jpeg8_encode(image, level=int(quality)))
    elif fmt == "tiff":
        import tifffile

        photometric = "rgb" if image.ndim == 3 else "minisblack"
        tifffile.imwrite(path, image, photometric=photometric, compression="zlib")
    else:
        from catalog.exr import image_channels, write_exr

        write_exr(path, image_channels(image))
    return path
