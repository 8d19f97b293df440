r"""Render and export a painting of any size in bounded memory, band of rows by band of rows.

The commands open a version with ``Catalog.open_asset`` (per-pixel maps stay in zarr and are read
by window) and hand each band to the one renderer, ``paintlight.render.relight(asset, light,
rows=...)``, or to the map flattening of ``catalog.exr``. Output is written as it is produced:
PNG by :class:`PngStripWriter` (rows deflated as they come), OpenEXR by
``catalog.exr.ExrStripWriter`` (16-line ZIP blocks). Peak memory is a band of rows of every map
plus one output band, independent of the painting's height.

Bands
-----
:func:`bands` cuts the rows so that each band is a whole number of the renderer's own blocks
(``paintlight.render.DEFAULT_CHUNK_PIXELS // W`` rows): the render of a band is then bit for bit
the matching rows of the whole-image render (the same blocks, the same arithmetic), so the
tiled commands write exactly the pixels ``relight`` returns for the whole painting.

Progress is reported as ``progress(stage, done, total)`` in rows; :class:`BandProgress` draws it.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from paintlight.errors import CatalogError, InputError

#: pixels per band (default): a band of a paper-model asset with a few components is about
#: 100 MB in float32 maps, intermediates and output together. ``PAINTLIGHT_BAND_PIXELS`` overrides
#: it (smaller for a machine short of memory, larger for fewer, bigger reads).
BAND_PIXELS = 1 << 20

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: bytes of deflated data per IDAT chunk
_IDAT_BYTES = 1 << 20


def _null_progress(stage: str, done: int, total: int) -> None:
    pass


class BandProgress:
    """Progress of a long catalog command on standard error: rows done, rate, time left.

    Nothing is printed for a stage that finishes within ``delay`` seconds (a small painting's
    render stays silent, so its standard error holds only warnings or the error); after that a
    line about every ``every`` seconds and one when the stage ends. ``silent`` prints nothing.

    Call it as ``progress(stage, done, total)``; use it as a context manager.
    """

    def __init__(self, silent: bool = False, stream=None, delay: float = 2.0, every: float = 5.0):
        self.silent, self.stream, self.delay, self.every = silent, stream, delay, every
        self._start: dict[str, float] = {}
        self._last: dict[str, float] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        import sys
        import time

        now = time.perf_counter()
        start = self._start.setdefault(stage, now)
        if self.silent:
            return
        elapsed = now - start
        printed = stage in self._last
        if done < total and (elapsed < self.delay or (printed and now - self._last[stage] < self.every)):
            return
        if done >= total and not printed:
            return  # finished before anything was worth saying
        self._last[stage] = now
        rate = done / elapsed if elapsed > 0 else 0.0
        if done >= total:
            text = f"{stage}: {done}/{total} rows done in {elapsed:.1f} s ({rate:.0f} rows/s)"
        else:
            left = (total - done) / rate if rate > 0 else float("inf")
            share = 100 * done / max(total, 1)
            text = f"{stage}: {done}/{total} rows ({share:.0f}%), about {left:.0f} s left"
        print(text, file=self.stream or sys.stderr, flush=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def default_band_pixels() -> int:
    """Pixels per band: ``PAINTLIGHT_BAND_PIXELS`` if set (a positive integer), else BAND_PIXELS."""
    text = os.environ.get("PAINTLIGHT_BAND_PIXELS")
    if text is None:
        return BAND_PIXELS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise InputError(f"PAINTLIGHT_BAND_PIXELS must be a positive integer, got {text!r}")
    return value


def bands(height: int, width: int, band_pixels: int | None = None) -> Iterator[tuple[int, int]]:
    """Row bands ``(r0, r1)`` covering ``0..height`` (module docstring: aligned to render blocks)."""
    from paintlight.render import DEFAULT_CHUNK_PIXELS

    if band_pixels is None:
        band_pixels = default_band_pixels()
    step = max(1, DEFAULT_CHUNK_PIXELS // max(width, 1))
    rows = step * max(1, band_pixels // (step * max(width, 1)))
    for r0 in range(0, height, rows):
        yield r0, min(height, r0 + rows)


class StripWriter:
    """What the band-by-band writers share: ``self._f`` is the open file, their ``close`` finishes it.

    As a context manager a writer closes the file complete on success (refusing a short image) and
    unfinished when the body raised.
    """

    def abort(self) -> None:
        """Close the file unfinished (the caller removes it)."""
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


class PngStripWriter(StripWriter):
    """Write an 8-bit grey or RGB PNG a band of rows at a time.

    Every row gets the PNG "Up" filter (the difference with the row above, modulo 256, computed for
    a whole band at once), which compresses smooth images about as well as the adaptive filters of
    an encoder that sees the whole image. Deflated data goes out in IDAT chunks as it accumulates,
    so memory is one band, not the image.

    Parameters
    ----------
    path : path-like
    width, height : int
    channels : {1, 3}
    level : int
        zlib compression level.
    """

    def __init__(self, path, width: int, height: int, channels: int, level: int = 6):
        if channels not in (1, 3):
            raise CatalogError(f"a PNG needs 1 or 3 channels, got {channels}")
        if width < 1 or height < 1:
            raise CatalogError(f"PNG size must be positive, got {width} x {height}")
        self.width, self.height, self.channels = int(width), int(height), int(channels)
        self.rows_done = 0
        self._prev = np.zeros((self.width * self.channels,), dtype=np.uint8)
        self._z = zlib.compressobj(level)
        self._buf = bytearray()
        self._f = open(Path(path), "wb")  # noqa: SIM115 (closed by close())
        self._f.write(_PNG_SIGNATURE)
        colour_type = 2 if channels == 3 else 0
        self._chunk(b"IHDR", struct.pack(">IIBBBBB", self.width, self.height, 8, colour_type, 0, 0, 0))

    def _chunk(self, kind: bytes, data: bytes) -> None:
        self._f.write(struct.pack(">I", len(data)) + kind + data)
        self._f.write(struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    def write_rows(self, rows: np.ndarray) -> None:
        """Append ``(h, width)`` or ``(h, width, channels)`` uint8 rows."""
        rows = np.asarray(rows)
        if rows.ndim == 2:
            rows = rows[..., None]
        if rows.dtype != np.uint8 or rows.shape[1:] != (self.width, self.channels):
            raise CatalogError(
                f"PNG rows must be uint8 (h, {self.width}, {self.channels}), got {rows.dtype} {rows.shape}"
            )
        if self.rows_done + rows.shape[0] > self.height:
            raise CatalogError(f"more than the {self.height} rows of this PNG were written")
        if rows.shape[0] == 0:
            return
        flat = rows.reshape(rows.shape[0], -1)
        above = np.concatenate([self._prev[None], flat[:-1]], axis=0)
        filtered = np.empty((flat.shape[0], flat.shape[1] + 1), dtype=np.uint8)
        filtered[:, 0] = 2  # filter type Up
        filtered[:, 1:] = flat - above  # uint8 arithmetic wraps modulo 256, as the filter needs
        self._prev = flat[-1].copy()
        self.rows_done += rows.shape[0]
        self._buf += self._z.compress(filtered.tobytes())
        while len(self._buf) >= _IDAT_BYTES:
            self._chunk(b"IDAT", bytes(self._buf[:_IDAT_BYTES]))
            del self._buf[:_IDAT_BYTES]

    def close(self) -> None:
        """Flush the stream, write IEND and close; refuses a short image."""
        if self._f.closed:
            return
        try:
            if self.rows_done != self.height:
                raise CatalogError(f"PNG closed after {self.rows_done} of {self.height} rows")
            self._buf += self._z.flush()
            for i in range(0, len(self._buf), _IDAT_BYTES):
                self._chunk(b"IDAT", bytes(self._buf[i:i + _IDAT_BYTES]))
            self._chunk(b"IEND", b"")
        finally:
            self._f.close()


def render_file(
    asset,
    light,
    path,
    kind: str,
    *,
    attributes: dict | None = None,
    progress: Callable[[str, int, int], None] = _null_progress,
    band_pixels: int | None = None,
) -> None:
    """Render ``asset`` at ``light`` into ``path`` band by band.

    Parameters
    ----------
    asset : paintlight.asset.Asset
        Typically ``Catalog.open_asset(...)`` (maps read by window); an in-memory asset works too.
    light : array (3,)
        In the capture's convention, as ``paintlight.render.relight`` takes it.
    kind : {"png", "exr"}
        ``png``: 8-bit, encoded for ``asset.colorspace`` (``render_display``); ``exr``: linear float32
        ``R, G, B`` (or ``Y``) channels with ``attributes`` in the header.
    """
    from catalog.exr import ExrStripWriter, image_channels
    from paintlight import render
    from paintlight.color import encode, to_uint8

    H, W = asset.shape

    def band_rows(band: tuple[int, int]):
        img = render.relight(asset, light, rows=slice(*band))  # (h, W, C) linear
        return to_uint8(encode(img, asset.colorspace)) if kind == "png" else image_channels(img)

    def make_writer(rows):
        if kind == "png":
            return PngStripWriter(path, W, H, rows.shape[2])
        return ExrStripWriter(path, list(rows), W, H, attributes)

    write_bands(band_rows, list(bands(H, W, band_pixels)), make_writer, progress, "render")


def write_bands(compute: Callable, band_list: list, make_writer: Callable, progress: Callable, stage: str):
    """Write ``compute(band)`` for every row band through one strip writer; returns the closed writer.

    The writer is made from the first band's output (``make_writer(rows)``), so its channels follow
    what is computed; it is closed complete on success and aborted on any error. The next band is
    computed while one is written (:func:`prefetched`).
    """
    H = band_list[-1][1]
    writer = None
    try:
        for (_, r1), rows in prefetched(compute, band_list):
            if writer is None:
                writer = make_writer(rows)
            writer.write_rows(rows)
            progress(stage, r1, H)
        writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    return writer


def prefetched(fn: Callable, items: list) -> Iterator[tuple]:
    """``(item, fn(item))`` in order, ``fn`` of the next item computed in a thread meanwhile.

    The band after the one being written is computed while this one is compressed and written
    (numpy and zlib release the GIL); memory is two bands.
    """
    from concurrent.futures import ThreadPoolExecutor

    if not items:
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="band") as pool:
        nxt = pool.submit(fn, items[0])
        for i, item in enumerate(items):
            result = nxt.result()
            if i + 1 < len(items):
                nxt = pool.submit(fn, items[i + 1])
            yield item, result


def light_basis_maps(asset, r0: int, r1: int) -> dict[str, np.ndarray]:
    """Float maps of rows ``r0:r1`` of a light-basis asset: what its EXR export holds.

    ``coefficients`` (the planes dequantised, float32), and the ``normal`` and ``albedo`` maps the
    asset implies (Lambertian photometric stereo on its own predictions at the captured lights,
    ``paintlight.lightbasis.surface_maps``; per-pixel light directions for lights given as positions).
    """
    from paintlight import geometry
    from paintlight.lightbasis import surface_maps
    from paintlight.render import model_for

    H, W = asset.shape
    model = model_for(asset)
    planes = np.asarray(asset.params["planes"][r0:r1])
    h = r1 - r0
    q = planes.reshape(h * W, -1)
    L_pixel = None
    if asset.light_kind == "positions":
        xy = geometry.pixel_positions_mm(np.arange(r0, r1)[:, None], np.arange(W)[None, :], H, W,
                                         asset.width_mm, asset.height_mm)
        L_pixel = geometry.light_directions(np.asarray(asset.light_positions_mm), "positions",
                                            xy.reshape(-1, 2))
    normal, albedo = surface_maps(model, q, np.asarray(asset.light_dirs), L_pixel)
    return {
        "coefficients": model.coefficients(q).reshape(h, W, -1),
        "normal": normal.reshape(h, W, 3),
        "albedo": albedo.reshape(h, W, -1),
    }


def export_exr(
    asset,
    path,
    attributes: dict | None = None,
    *,
    progress: Callable[[str, int, int], None] = _null_progress,
    band_pixels: int | None = None,
) -> list[str]:
    """Write every parameter map of ``asset`` as named float32 channels (``catalog.exr`` table),
    band by band; returns the channel names."""
    from catalog.exr import ExrStripWriter, param_channels

    H, W = asset.shape

    def band_channels(band: tuple[int, int]) -> dict[str, np.ndarray]:
        r0, r1 = band
        if asset.light_model is not None:
            return param_channels(light_basis_maps(asset, r0, r1))
        return param_channels({name: arr[r0:r1] for name, arr in asset.params.items()})

    def make_writer(chans):
        return ExrStripWriter(path, list(chans), W, H, attributes)

    writer = write_bands(band_channels, list(bands(H, W, band_pixels)), make_writer, progress, "export exr")
    return writer.names
