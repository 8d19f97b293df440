r"""One chunk file of a zarr v3 array, read and written without zarr's machinery, for the plain layouts.

The pipeline reads a capture's tiles (uncompressed, checksummed) twice a run and writes one
chunk per tile of every map it publishes, each a whole chunk of a local store. Through zarr each
such call is a round trip into its event loop and its codec threads: 5.4 ms to read a 256 x 256
capture tile whose file read and checksum take 1.1 ms, and about 11 ms to write a tile of 16
8-bit planes whose compression takes 2-3 ms. On a cluster the hand-offs also wake threads that
wait for a core the other worker is using.

Only the layouts zarr writes for this project are handled here (:class:`ChunkLayout` says which);
anything else (sharding, transposition, other codecs, a remote store, a selection that is not
one chunk) goes through zarr, which reads and writes the very same files.

A chunk file is, by the zarr v3 specification of the codecs involved:

.. math:: f = z(b) \,\|\, \mathrm{crc32c}(z(b))_{\text{4 bytes, little-endian}}

where :math:`b` are the chunk's values in C order, little-endian (``bytes`` codec), at the full
chunk shape (an edge chunk is padded with the fill value), and :math:`z` is zstd (numcodecs'
``Zstd``, which zarr's ``ZstdCodec`` calls) or the identity.
"""

from __future__ import annotations

import os
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: zarr v3 data types this module reads and writes (their numpy names are the same)
_PLAIN_TYPES = frozenset({"bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                          "float16", "float32", "float64"})


@dataclass(frozen=True)
class ChunkLayout:
    """Where and how one array's chunks are stored, when this module can read and write them.

    Attributes
    ----------
    shape, chunks : tuple of int
        The array's and a chunk's shape.
    dtype : numpy.dtype
    fill_value : int or float
        What pads an edge chunk.
    zstd_level : int or None
        The zstd level of the chain ``bytes, zstd, crc32c``; ``None`` for ``bytes, crc32c``.
    separator : str
        Of the default chunk key encoding (``c/0/1/0``).
    """

    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: np.dtype
    fill_value: int | float
    zstd_level: int | None
    separator: str

    @classmethod
    def from_metadata(cls, meta: dict) -> ChunkLayout | None:
        """The layout of an array's ``zarr.json`` document, or ``None`` if zarr must handle it."""
        try:
            if (meta.get("zarr_format") != 3 or meta.get("node_type") != "array"
                    or meta.get("storage_transformers")):
                return None
            grid, keys = meta["chunk_grid"], meta["chunk_key_encoding"]
            if grid.get("name") != "regular" or keys.get("name") != "default":
                return None
            dtype_name = meta["data_type"]
            if not isinstance(dtype_name, str) or dtype_name not in _PLAIN_TYPES or sys.byteorder != "little":
                return None
            dtype = np.dtype(dtype_name)
            fill = meta.get("fill_value")
            if isinstance(fill, bool) or not isinstance(fill, int | float):
                return None
            names = [c.get("name") for c in meta["codecs"]]
            configs = [c.get("configuration") or {} for c in meta["codecs"]]
            if names not in (["bytes", "crc32c"], ["bytes", "zstd", "crc32c"]):
                return None
            if configs[0].get("endian", "little") not in ("little", None) and dtype.itemsize > 1:
                return None
            level = None
            if names[1] == "zstd":
                if configs[1].get("checksum", False):
                    return None
                level = int(configs[1].get("level", 0))
            return cls(shape=tuple(int(n) for n in meta["shape"]),
                       chunks=tuple(int(c) for c in grid["configuration"]["chunk_shape"]),
                       dtype=dtype, fill_value=fill, zstd_level=level,
                       separator=str((keys.get("configuration") or {}).get("separator", "/")))
        except (KeyError, TypeError, ValueError, AttributeError):
            return None

    def chunk_of(self, region: tuple[slice, ...]) -> tuple[int, ...] | None:
        """The index of the chunk ``region`` (slices of the leading axes, unit steps) is exactly, or None.

        Exactly: it starts on a chunk boundary and ends on the next one or at the array's edge;
        axes it does not cover are whole and one chunk long.
        """
        idx = []
        for axis, (n, c) in enumerate(zip(self.shape, self.chunks, strict=True)):
            s = region[axis] if axis < len(region) else slice(None)
            start, stop, step = s.indices(n)
            if step != 1 or start % c or stop != min(start + c, n):
                return None
            idx.append(start // c)
        return tuple(idx)

    def key(self, idx: tuple[int, ...]) -> str:
        """The chunk's file name under the array's folder (``c/0/1/0``)."""
        return self.separator.join(["c", *(str(i) for i in idx)])

    def encode(self, values: np.ndarray) -> bytes:
        """The chunk file of ``values`` (the chunk's part inside the array; an edge chunk is padded)."""
        from catalog.integrity import crc32c

        values = np.asarray(values, dtype=self.dtype)
        if values.shape != self.chunks:
            full = np.full(self.chunks, self.fill_value, dtype=self.dtype)
            full[tuple(slice(0, n) for n in values.shape)] = values
            values = full
        body = np.ascontiguousarray(values).view(np.uint8).reshape(-1)
        if self.zstd_level is not None:
            body = _zstd(self.zstd_level).encode(body)
        body = bytes(body) if not isinstance(body, bytes) else body
        return body + crc32c(body).to_bytes(4, "little")

    def decode(self, data) -> np.ndarray:
        """The chunk (full chunk shape, writable) of a chunk file's bytes whose checksum was checked.

        ``data`` must be writable for an uncompressed chunk, whose values are a view of it.
        """
        body = memoryview(data)[:-4]
        n = int(np.prod(self.chunks))
        if self.zstd_level is not None:
            try:
                body = _zstd(self.zstd_level).decode(body)
            except (RuntimeError, ValueError) as exc:
                raise ValueError(f"not a zstd frame ({exc})") from None
        values = np.frombuffer(body, dtype=self.dtype) if len(body) % self.dtype.itemsize == 0 else None
        if values is None or values.size != n:
            raise ValueError(f"a chunk file holds {len(body)} bytes of values, "
                             f"the chunk {n * self.dtype.itemsize}")
        # a decompressed frame is read-only bytes: copied, so the chunk is writable as zarr's are
        return (values.copy() if self.zstd_level is not None else values).reshape(self.chunks)


_ZSTD = {}


def _zstd(level: int):
    codec = _ZSTD.get(level)
    if codec is None:
        from numcodecs import Zstd

        codec = _ZSTD[level] = Zstd(level=level, checksum=False)
    return codec


def write_chunk_file(path: Path, data: bytes) -> None:
    """Write a chunk file as zarr's ``LocalStore`` does: a temporary name in its folder, then a rename."""
    tmp = path.with_suffix(f".{uuid.uuid4().hex}.partial")
    try:
        try:
            fh = open(tmp, "wb")
        except FileNotFoundError:  # the chunk's folder (c/<row>/) is made on its first chunk
            path.parent.mkdir(parents=True, exist_ok=True)
            fh = open(tmp, "wb")
        with fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
