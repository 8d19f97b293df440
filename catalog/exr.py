"""OpenEXR files: parameter maps as named float channels, relit images as linear float RGB.

Uses the OpenEXR 3 Python API (``OpenEXR.File``), which has two traps:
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
import struct
import uuid as uuidlib
import zlib
from pathlib import Path

import numpy as np

from catalog.tiled import StripWriter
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
    """``(H, W, C)`` linear image -> ``R, G, B`` (C = 3) or ``Y`` (C = 1) channels.

    float16 stays float16 (a half-float EXR); anything else becomes float32.
    """
    image = np.asarray(image)
    image = image.astype(np.float16 if image.dtype == np.float16 else np.float32, copy=False)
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
    """Write float channels (all the same ``(H, W)``) to ``path`` atomically, ZIP-compressed.

    float16 channels are written as half floats, every other dtype as float32. The file appears
    complete or not at all: it is written under a temporary name and renamed.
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
    data = {
        name: np.array(v, dtype=np.float16 if np.asarray(v).dtype == np.float16 else np.float32, copy=True,
                       order="C")
        for name, v in channels.items()
    }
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
        raise InputError(f"corrupt or unreadable OpenEXR file ({exc})", path=str(path)) from None
    return channels, header


# ---------------------------------------------------------------------------- streaming writer
#: scanlines per ZIP-compressed block (fixed by the format for ZIP_COMPRESSION)
ZIP_LINES = 16
_MAGIC = 20000630
_ZIP_COMPRESSION = 3  # the compression attribute's code for ZIP (16-line blocks)
_FLOAT = 2  # pixel type code of 32-bit float channels
_LONG_NAMES = 0x400  # version flag: attribute or channel names longer than 31 bytes


def _attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def zip_block(raw: bytes) -> bytes:
    """One block's pixel bytes as OpenEXR's ZIP compression stores them.

    The bytes are split into the even- and odd-indexed halves (the high and low bytes of
    neighbouring values fall together), then delta-coded, :math:`d_i = (t_i - t_{i-1} + 128)
    \\bmod 256`, then deflated (zlib). A block that does not shrink is stored raw, which a reader
    recognises by its size.
    """
    b = np.frombuffer(raw, dtype=np.uint8)
    t = np.concatenate([b[0::2], b[1::2]]).astype(np.int16)
    if t.size:
        t[1:] = (t[1:] - t[:-1] + 128) & 0xFF
    # level 1: float maps deflate little better at higher levels, and several times slower
    packed = zlib.compress(t.astype(np.uint8).tobytes(), 1)
    return packed if len(packed) < len(raw) else raw


_ZIP_POOL = None


def _zip_pool():
    """The threads that deflate EXR blocks (one per CPU, made on first use)."""
    global _ZIP_POOL
    if _ZIP_POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _ZIP_POOL = ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1)),
                                       thread_name_prefix="exr-zip")
    return _ZIP_POOL


class ExrStripWriter(StripWriter):
    """Write a float32 scanline OpenEXR file a band of rows at a time, in bounded memory.

    Rows are given top to bottom with :meth:`write_rows` (any number at a time); they are buffered
    to whole 16-line ZIP blocks, each compressed and written as it fills, and the chunk offset
    table is filled in by :meth:`close`. Memory is one block of every channel, not the image.
    The file is the one :func:`write_exr` would write (same channels, attributes, compression),
    readable by any OpenEXR reader; use it as a context manager on a temporary name and rename
    on success (the commands do).

    Parameters
    ----------
    path : path-like
    channels : list of str
        Channel names (stored sorted, as the format requires).
    width, height : int
    attributes : dict of str to str, optional
        Extra string attributes of the header.
    """

    def __init__(self, path, channels, width: int, height: int, attributes: dict | None = None):
        if not channels:
            raise CatalogError("no channels to write")
        if width < 1 or height < 1:
            raise CatalogError(f"EXR size must be positive, got {width} x {height}")
        self.names = sorted(channels, key=lambda n: n.encode())
        self.width, self.height = int(width), int(height)
        self.rows_done = 0
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_rows = 0
        self._offsets: list[int] = []
        chlist = b"".join(
            n.encode() + b"\0" + struct.pack("<iB3xii", _FLOAT, 0, 1, 1) for n in self.names
        ) + b"\0"
        box = struct.pack("<iiii", 0, 0, self.width - 1, self.height - 1)
        header = [
            _attr("channels", "chlist", chlist),
            _attr("compression", "compression", bytes([_ZIP_COMPRESSION])),
            _attr("dataWindow", "box2i", box),
            _attr("displayWindow", "box2i", box),
            _attr("lineOrder", "lineOrder", b"\0"),
            _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
            _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
            _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        ]
        for key, value in (attributes or {}).items():
            header.append(_attr(str(key), "string", str(value).encode()))
        long_names = any(len(n.encode()) > 31 for n in [*self.names, *(attributes or {})])
        self.n_blocks = -(-self.height // ZIP_LINES)
        self._f = open(Path(path), "wb")  # noqa: SIM115 (closed by close())
        self._f.write(struct.pack("<ii", _MAGIC, 2 | (_LONG_NAMES if long_names else 0)))
        self._f.write(b"".join(header) + b"\0")
        self._table_at = self._f.tell()
        self._f.write(b"\0" * (8 * self.n_blocks))  # the offset table, filled in by close()

    def write_rows(self, channels: dict[str, np.ndarray]) -> None:
        """Append rows: every channel ``(h, width)``, the same h, in row order."""
        if set(channels) != set(self.names):
            raise CatalogError(f"EXR strip has channels {sorted(channels)}, expected {self.names}")
        shapes = {np.shape(v) for v in channels.values()}
        shape = next(iter(shapes))
        if len(shapes) != 1 or len(shape) != 2 or shape[1] != self.width:
            raise CatalogError(
                f"EXR strip channels must share one (h, {self.width}) shape, got {sorted(shapes)}"
            )
        h = shape[0]
        if self.rows_done + self._pending_rows + h > self.height:
            raise CatalogError(f"more than the {self.height} rows of this EXR file were written")
        self._pending.append({n: np.asarray(channels[n], dtype="<f4") for n in self.names})
        self._pending_rows += h
        if self._pending_rows < ZIP_LINES:
            return
        # one array per channel of every pending row, then whole blocks straight out of it
        rows = {n: np.concatenate([p[n] for p in self._pending], axis=0) for n in self.names}
        n_full = self._pending_rows // ZIP_LINES * ZIP_LINES
        self._emit([{n: v[s : s + ZIP_LINES] for n, v in rows.items()} for s in range(0, n_full, ZIP_LINES)])
        self._pending_rows -= n_full
        self._pending = [{n: v[n_full:] for n, v in rows.items()}] if self._pending_rows else []

    def _emit(self, blocks: list[dict[str, np.ndarray]]) -> None:
        """Compress blocks of rows (every channel ``(lines, width)``) side by side, write them in order."""
        # scanline-major, then channel: row y of every channel, then row y + 1
        raws = [np.stack([b[n] for n in self.names], axis=1).tobytes() for b in blocks]
        # zlib releases the GIL: the blocks of one band deflate in parallel
        for block, data in zip(blocks, _zip_pool().map(zip_block, raws), strict=True):
            self._offsets.append(self._f.tell())
            self._f.write(struct.pack("<ii", self.rows_done, len(data)))
            self._f.write(data)
            self.rows_done += len(next(iter(block.values())))

    def close(self) -> None:
        """Write the last block and the offset table, fsync and close; refuses a short image."""
        if self._f.closed:
            return
        try:
            if self._pending_rows:
                self._emit([{n: np.concatenate([p[n] for p in self._pending], axis=0) for n in self.names}])
                self._pending, self._pending_rows = [], 0
            if self.rows_done != self.height:
                raise CatalogError(f"EXR file closed after {self.rows_done} of {self.height} rows")
            self._f.seek(self._table_at)
            self._f.write(struct.pack(f"<{len(self._offsets)}Q", *self._offsets))
            self._f.flush()
            os.fsync(self._f.fileno())
        finally:
            self._f.close()
