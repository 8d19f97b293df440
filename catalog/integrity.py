r"""Chunk integrity of zarr stores: checksums, the sealed chunk list, verification, checked reads.

Every array of a capture store (``captures/<id>.zarr``) and of an asset version
(``assets/<id>/v<N>.zarr``) ends its codec chain with the zarr v3 ``crc32c`` codec: each chunk file
is the compressed bytes :math:`b` followed by :math:`\mathrm{crc32c}(b)` as 4 little-endian bytes.
A checksum alone cannot see a chunk that is *gone* (zarr reads a missing chunk as its fill value),
so when a store is sealed its root ``zarr.json`` also records the chunk list:

``attrs["integrity"]``
    ``{"schema": 1, "checksum": "crc32c", "arrays": {<array path>: {<chunk key>: [size, crc]}}}``,
    every chunk file present at sealing time with its byte size and its stored crc32c (zarr does
    not write chunks that hold only the fill value, so the list is what was written, not the grid).

A chunk is then *whole* when its file exists, has the recorded size, and
:math:`\mathrm{crc32c}(b)` equals both its own trailer and the recorded crc. Since the chunk list
sits in ``zarr.json``, a sha256 over the store's ``zarr.json`` files (:func:`content_hash`) binds
every byte of the store: the catalog records it at publish time.

Stores written before checksums existed have no ``integrity`` attr: they still read (unchecked),
and :func:`verify_store` reports them as having no checksums.

Reading: :class:`CheckedArray` wraps a zarr array; before every read it checks that the chunks the
selection touches are present with their recorded sizes, and a checksum failure during decoding is
traced to the chunk and raised as :class:`DamagedError` naming the store, the array and the chunk.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from paintlight.errors import CatalogError, InputError

INTEGRITY_ATTR = "integrity"
INTEGRITY_SCHEMA = 1
CHECKSUM = "crc32c"


# ---------------------------------------------------------------------------- codecs and sealing
def checksum_codec():
    """The zarr v3 ``crc32c`` bytes-to-bytes codec (appended after the compressor)."""
    from zarr.codecs import Crc32cCodec

    return Crc32cCodec()


def with_checksum(compressors=None) -> tuple:
    """``compressors`` (default: zstd level 1) followed by the crc32c codec.

    Level 1, not zstd's default level 3 (zarr's default): on a 256 x 256 tile of a paper-model
    asset (float16 maps, 8-bit coefficient planes) it wrote 0.595 of the bytes in 3.1 ms where
    level 3 wrote 0.606 in 10.0 ms, and 8-bit light-basis planes come out the same size either way.
    """
    if compressors is None:
        from zarr.codecs import ZstdCodec

        compressors = [ZstdCodec(level=1, checksum=False)]
    return (*compressors, checksum_codec())


def crc32c(data) -> int:
    """crc32c of a bytes-like object, as an int (hardware-accelerated by google-crc32c)."""
    import google_crc32c

    return int(google_crc32c.value(bytes(data) if not isinstance(data, bytes | memoryview) else data))


def _read_json(path: Path) -> dict:
    with open(path, "rb") as fh:
        return json.loads(fh.read())


def _arrays(root: Path) -> Iterator[tuple[str, dict]]:
    """``(array path, its zarr.json)`` for every array under ``root`` (sorted, chunk folders skipped)."""
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root).as_posix()
        if "zarr.json" in filenames:
            meta = _read_json(Path(dirpath) / "zarr.json")
            if meta.get("node_type") == "array":
                dirnames[:] = []  # below an array are only chunk files
                yield ("" if rel == "." else rel), meta
                continue
        dirnames.sort()


def _has_checksum(meta: dict) -> bool:
    return any(c.get("name") == CHECKSUM for c in meta.get("codecs", []))


def _chunk_files(root: Path, array: str) -> Iterator[tuple[str, Path]]:
    """``(chunk key, file)`` for every chunk file of an array (keys as zarr writes them, ``c/0/1``)."""
    base = root / array
    for dirpath, _dirnames, filenames in os.walk(base):
        for f in filenames:
            if f == "zarr.json":
                continue
            p = Path(dirpath) / f
            yield p.relative_to(base).as_posix(), p


def _trailer_crc(path: Path) -> int:
    with open(path, "rb") as fh:
        fh.seek(-4, os.SEEK_END)
        return int.from_bytes(fh.read(4), "little")


def build_manifest(root: str | Path) -> dict:
    """The ``integrity`` attr of a store about to be sealed: every chunk file, its size and crc."""
    root = Path(root)
    arrays = {}
    for name, meta in _arrays(root):
        if not _has_checksum(meta):
            raise CatalogError(f"array {name!r} was written without the crc32c codec", path=str(root))
        arrays[name] = {
            key: [p.stat().st_size, _trailer_crc(p)] for key, p in sorted(_chunk_files(root, name))
        }
    return {"schema": INTEGRITY_SCHEMA, "checksum": CHECKSUM, "arrays": arrays}


def content_hash(root: str | Path) -> str:
    """sha256 over the store's ``zarr.json`` files (relative path and bytes, in path order).

    The root one carries the chunk list with every chunk's crc32c, so this binds the whole store.
    """
    root = Path(root)
    h = hashlib.sha256()
    files = sorted(p.relative_to(root).as_posix() for p in root.rglob("zarr.json"))
    for rel in files:
        data = (root / rel).read_bytes()
        h.update(rel.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


# ---------------------------------------------------------------------------- verification
@dataclass(frozen=True)
class Problem:
    """One damaged, missing or unexpected piece of a store."""

    array: str  # "" for the store itself
    chunk: str | None  # chunk key (``c/0/1/0``) or None
    kind: str  # missing | truncated | size | checksum | unexpected | metadata
    detail: str

    def chunk_index(self) -> list[int] | None:
        if not self.chunk or not self.chunk.startswith("c/"):
            return None
        try:
            return [int(x) for x in self.chunk[2:].split("/")]
        except ValueError:
            return None

    def describe(self) -> str:
        where = f"array {self.array}" if self.array else "the store"
        if self.chunk:
            idx = self.chunk_index()
            where += f" chunk {tuple(idx) if idx is not None else self.chunk}"
        return f"{where}: {self.detail}"

    def to_dict(self) -> dict:
        return {
            "array": self.array,
            "chunk": self.chunk_index(),
            "key": self.chunk,
            "kind": self.kind,
            "detail": self.detail,
        }


@dataclass
class StoreReport:
    """What :func:`verify_store` found in one store."""

    path: Path
    checksummed: bool
    problems: list[Problem] = field(default_factory=list)
    chunks: int = 0
    bytes_read: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def check_chunk(path: Path, size: int, crc: int, *, read: bool = True) -> tuple[str, str] | None:
    """``None`` if the chunk file is whole, else ``(kind, detail)``; ``read=False`` checks only its size."""
    try:
        actual = path.stat().st_size
    except FileNotFoundError:
        return "missing", "the chunk file is missing"
    if actual < size:
        return "truncated", f"the chunk file is truncated ({actual} of {size} bytes)"
    if actual != size:
        return "size", f"the chunk file has {actual} bytes, {size} were sealed"
    if not read:
        return None
    with open(path, "rb") as fh:
        return checksum_problem(fh.read(), crc)


def checksum_problem(data, crc: int) -> tuple[str, str] | None:
    """``None`` if a chunk file's bytes end with their crc32c and that is the sealed ``crc``."""
    if len(data) < 4:
        return "truncated", "the chunk file is too short to hold a checksum"
    view = memoryview(data)
    computed = crc32c(view[:-4])
    if computed != int.from_bytes(view[-4:], "little") or computed != crc:
        return "checksum", f"checksum mismatch (crc32c {computed:08x}, sealed {crc:08x})"
    return None


def store_size(root: str | Path) -> int:
    """Bytes of chunk data a verification will read (the chunk list's sizes; files if unchecked)."""
    root = Path(root)
    try:
        manifest = _read_json(root / "zarr.json").get("attributes", {}).get(INTEGRITY_ATTR)
    except (OSError, ValueError):
        return 0
    if manifest:
        return sum(s for chunks in manifest["arrays"].values() for s, _ in chunks.values())
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and p.name != "zarr.json")


def verify_store(root: str | Path, progress: Callable[[int], None] | None = None) -> StoreReport:
    """Check every chunk of a store against its chunk list and checksums.

    Parameters
    ----------
    root : path-like
        A capture store or an asset version folder.
    progress : callable ``(bytes)``, optional
        Called with the byte size of each chunk once it is checked.

    Returns
    -------
    StoreReport
        ``checksummed`` False for a store sealed before checksums existed (its chunks cannot be
        checked: only that its metadata parses).
    """
    root = Path(root)
    report = StoreReport(root, checksummed=False)
    try:
        attrs = _read_json(root / "zarr.json").get("attributes", {})
    except FileNotFoundError:
        report.problems.append(Problem("", None, "missing", "zarr.json is missing"))
        return report
    except (OSError, ValueError) as exc:
        report.problems.append(Problem("", None, "metadata", f"zarr.json is unreadable ({exc})"))
        return report
    manifest = attrs.get(INTEGRITY_ATTR)
    try:
        arrays = dict(_arrays(root))
    except (OSError, ValueError) as exc:
        report.problems.append(Problem("", None, "metadata", f"an array's zarr.json is unreadable ({exc})"))
        return report
    if not manifest:
        return report
    report.checksummed = True
    for name, chunks in manifest["arrays"].items():
        if name not in arrays:
            report.problems.append(Problem(name, None, "missing", "the array (its zarr.json) is missing"))
        for key, (size, crc) in chunks.items():
            bad = check_chunk(root / name / key, size, crc)
            report.chunks += 1
            if bad is None:
                report.bytes_read += size
            else:
                report.problems.append(Problem(name, key, *bad))
            if progress is not None:
                progress(size)
    for name in arrays:
        sealed = manifest["arrays"].get(name, {})
        if name not in manifest["arrays"]:
            report.problems.append(Problem(name, None, "unexpected", "an array that was not sealed"))
        for key, _p in _chunk_files(root, name):
            if key not in sealed:
                report.problems.append(
                    Problem(
                        name, key, "unexpected", "a chunk file that was not there when the store was sealed"
                    )
                )
    return report


# ---------------------------------------------------------------------------- checked reads
class DamagedError(CatalogError):
    """A chunk of an asset version is damaged or missing: nothing is served from it.

    ``problems`` lists what was found; ``asset_id`` and ``version`` name the version.
    """

    def __init__(self, message, *, path=None, problems=(), asset_id=None, version=None):
        super().__init__(message, path=path)
        self.problems = list(problems)
        self.asset_id = asset_id
        self.version = version


class DamagedCaptureError(InputError):
    """A chunk of a capture store is damaged or missing: re-ingest the capture."""

    def __init__(self, message, *, path=None, problems=()):
        super().__init__(message, path=path)
        self.problems = list(problems)


@dataclass(frozen=True)
class StoreLabel:
    """How errors name a store and say how to repair it."""

    what: str  # "asset oil v2" or "capture oil"
    repair: str  # "re-run `workflow run oil` ..."
    error: type = DamagedError
    extra: dict = field(default_factory=dict)

    def raise_for(self, problem: Problem, path: Path):
        msg = f"{self.what}: {problem.describe()}; {self.repair}"
        if self.error is DamagedError:
            raise DamagedError(msg, path=str(path), problems=[problem], **self.extra)
        raise self.error(msg, path=str(path), problems=[problem])


def _chunk_key(idx: tuple[int, ...], sep: str) -> str:
    return sep.join(["c", *(str(i) for i in idx)])


class CheckedArray:
    """A read-only zarr array that refuses to return data from a damaged or missing chunk.

    Supports basic indexing (integers, slices with step 1 or any step, ``...``), as the readers use.
    Without a chunk list (a store sealed before checksums) it reads like the plain array.
    """

    def __init__(self, array, root: Path, name: str, chunks: dict | None, label: StoreLabel):
        self.array = array
        self.root = Path(root)
        self.name = name
        self.sealed = chunks
        self.label = label
        meta = array.metadata
        enc = getattr(meta, "chunk_key_encoding", None)
        self._sep = getattr(enc, "separator", "/")
        self._chunks = tuple(int(c) for c in array.chunks)
        self._layout = _local_layout(array) if chunks is not None else None

    shape = property(lambda self: tuple(self.array.shape))
    dtype = property(lambda self: self.array.dtype)
    chunks = property(lambda self: self._chunks)
    ndim = property(lambda self: len(self.array.shape))

    def _ranges(self, selection) -> list[range]:
        """The chunk indices a selection touches, an axis at a time (``[]``: it selects nothing)."""
        if not isinstance(selection, tuple):
            selection = (selection,)
        if any(s is Ellipsis for s in selection):
            i = next(j for j, s in enumerate(selection) if s is Ellipsis)
            fill = (slice(None),) * (self.ndim - len(selection) + 1)
            selection = selection[:i] + fill + selection[i + 1 :]
        selection = selection + (slice(None),) * (self.ndim - len(selection))
        out = []
        for s, n, c in zip(selection, self.shape, self._chunks, strict=False):
            if isinstance(s, slice):
                start, stop, step = s.indices(n)
                idx = range(start, stop, step)
                if len(idx) == 0:
                    return []
                lo, hi = min(idx[0], idx[-1]), max(idx[0], idx[-1])
                out.append(range(lo // c, hi // c + 1))
            else:
                i = int(s) % n if n else 0
                out.append(range(i // c, i // c + 1))
        return out

    def check(self, selection=...) -> None:
        """Raise if a chunk the selection touches is missing, resized, or unexpected."""
        ranges = self._ranges(selection)
        if self.sealed is None or not ranges:  # an empty selection reads no chunk
            return
        for idx in itertools.product(*ranges):
            key = _chunk_key(idx, self._sep)
            path = self.root / self.name / key
            if key in self.sealed:
                size, crc = self.sealed[key]
                bad = check_chunk(path, size, crc, read=False)
                if bad is not None:
                    self.label.raise_for(Problem(self.name, key, *bad), path)
            elif path.exists():
                self.label.raise_for(
                    Problem(self.name, key, "unexpected", "a chunk file that was not there when sealed"), path
                )

    def _chunk_view(self, selection) -> tuple[tuple[int, ...], tuple] | None:
        """``(chunk index, selection within it)`` if ``selection`` reads one chunk with unit steps."""
        if not isinstance(selection, tuple):
            selection = (selection,)
        if any(s is Ellipsis for s in selection) or len(selection) > self.ndim:
            return None
        selection = selection + (slice(None),) * (self.ndim - len(selection))
        idx, local = [], []
        for s, n, c in zip(selection, self.shape, self._chunks, strict=True):
            if isinstance(s, slice):
                start, stop, step = s.indices(n)
                if step != 1 or stop <= start or start // c != (stop - 1) // c:
                    return None
                i = start // c
                local.append(slice(start - i * c, stop - i * c))
            elif isinstance(s, int | np.integer) and -n <= int(s) < n:
                j = int(s) % n
                i = j // c
                local.append(j - i * c)
            else:
                return None
            idx.append(i)
        return tuple(idx), tuple(local)

    def _read_chunk(self, idx: tuple[int, ...], local: tuple) -> np.ndarray:
        """``local`` of one sealed chunk, read and checked here (:mod:`catalog.chunkfile`), not by zarr.

        The file is read into one buffer and its crc32c checked against its trailer and the
        sealed value before it is decoded: the same checks and the same values as zarr's read.
        """
        key = _chunk_key(idx, self._sep)
        path = self.root / self.name / key
        size, crc = self.sealed[key]
        buf = np.empty(size, dtype=np.uint8)
        with open(path, "rb", buffering=0) as fh:
            got = fh.readinto(buf)
        bad = ("truncated", f"the chunk file is truncated ({got} of {size} bytes)") if got != size \
            else checksum_problem(buf, crc)
        if bad is not None:
            self.label.raise_for(Problem(self.name, key, *bad), path)
        try:
            chunk = self._layout.decode(buf)
        except (ValueError, RuntimeError) as exc:  # a whole, checksummed file that does not decode
            self.label.raise_for(Problem(self.name, key, "checksum", f"undecodable chunk ({exc})"), path)
        out = chunk[local]
        # a part of a chunk is copied, so the caller does not keep the whole chunk's buffer (and a
        # single value is a 0-d array, as zarr gives it)
        return out if out.shape == chunk.shape else np.array(out)

    def __getitem__(self, selection) -> np.ndarray:
        self.check(selection)
        if self._layout is not None:
            view = self._chunk_view(selection)
            if view is not None and _chunk_key(view[0], self._sep) in self.sealed:
                return self._read_chunk(*view)
        try:
            return self.array[selection]
        except ValueError as exc:
            if "checksum" not in str(exc).lower():
                raise
            self._raise_checksum(selection, exc)

    def _raise_checksum(self, selection, exc):
        # zarr does not say which chunk failed: find it by checking each one the read touched
        for idx in itertools.product(*self._ranges(selection)):
            key = _chunk_key(idx, self._sep)
            path = self.root / self.name / key
            size, crc = (self.sealed or {}).get(key, (None, None))
            if size is None:
                try:
                    data = path.read_bytes()
                except FileNotFoundError:
                    continue
                if len(data) >= 4 and crc32c(memoryview(data)[:-4]) == int.from_bytes(data[-4:], "little"):
                    continue
                self.label.raise_for(Problem(self.name, key, "checksum", "checksum mismatch"), path)
            bad = check_chunk(path, size, crc)
            if bad is not None:
                self.label.raise_for(Problem(self.name, key, *bad), path)
        self.label.raise_for(Problem(self.name, None, "checksum", f"checksum mismatch ({exc})"), self.root)


def _local_layout(array):
    """The :class:`catalog.chunkfile.ChunkLayout` of a zarr array on a local store, or ``None``."""
    from catalog.chunkfile import ChunkLayout

    if type(array.store).__name__ != "LocalStore":
        return None
    try:
        meta = array.metadata.to_dict()
    except (AttributeError, TypeError, ValueError):
        return None
    return ChunkLayout.from_metadata(meta)


def checked(group, root: Path, name: str, label: StoreLabel) -> CheckedArray:
    """``group[name]`` wrapped in a :class:`CheckedArray` using the root's chunk list.

    An array the chunk list does not know in a checksummed store is itself damage.
    """
    manifest = group.attrs.get(INTEGRITY_ATTR)
    chunks = None
    if manifest:
        chunks = manifest["arrays"].get(name)
        if chunks is None:
            label.raise_for(Problem(name, None, "unexpected", "an array that was not sealed"), Path(root))
    try:
        arr = group[name]
    except KeyError:
        label.raise_for(Problem(name, None, "missing", "the array (its zarr.json) is missing"), Path(root))
    except Exception as exc:  # zarr raises several types for unreadable metadata
        label.raise_for(
            Problem(name, None, "metadata", f"unreadable array metadata ({type(exc).__name__})"), Path(root)
        )
    return CheckedArray(arr, Path(root), name, chunks, label)
