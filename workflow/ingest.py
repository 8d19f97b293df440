"""Ingest: validate every capture of a collection, then tile each into a zarr store, atomically.

A capture becomes ``$PAINTLIGHT_HOME/captures/<id>.zarr``: an ``images`` array ``(H, W, K, C)`` in
the files' own dtype, chunked ``(T, T, K, C)`` so that one chunk is one spatial tile with every
light (what a fitting worker reads), plus the geometry, metadata and input hashes as attributes
(docs/architecture.md, "Capture store").

Memory. Images are decoded a few at a time, side by side in threads (TIFF band by band, other
formats whole: their codecs cannot stream), into a raw staging area ``(K, H, W, C)``; then each
band of T rows is read back from it, cut into tile stacks and written. The staging area is memory
when the capture's raw size is within :func:`staging_memory_bytes` (at most 2 GiB and a quarter of
the available memory; ``PAINTLIGHT_INGEST_MEMORY`` overrides it), else a temporary file. A larger
capture is never held whole: peak memory is then a few decoded images (bounded by
``DECODE_BYTES``) in the first pass and one band of every image (bounded by ``BAND_BYTES``) plus
a few tile stacks in the second, independent of the image size beyond one image, and the staging
file costs the capture's raw size in temporary disk space. (Measured at 4 MP, 43 JPEGs: 1.6 s in
memory against 2.8-6.6 s through the file, whose time follows how fast the shared disk takes back
the page cache.)

Atomicity. Everything is written under ``captures/.staging/<id>.<pid>.<token>/``; the
``complete`` attribute is set last; the finished store is then renamed into place. An interrupted
run leaves at most a staging folder, never a ``captures/<id>.zarr`` that looks whole; a later run
removes staging folders whose process is gone.

Revisions. ``revision`` is the SHA-256 over the sorted input hashes and the parsed metadata.
Re-ingesting unchanged input (same revision, same tile size) does nothing; changed input replaces
the store with the new revision.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import secrets
import shutil
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from catalog import integrity
from catalog.store import pid_alive
from paintlight.errors import InputError
from workflow.capture import (
    STORE_SCHEMA_VERSION,
    CaptureSpec,
    capture_store_path,
    captures_dir,
    discover_collection,
    open_capture,
    validate_capture,
)
from workflow.imageio import iter_bands, read_image_into

DEFAULT_TILE = 256
MIN_TILE, MAX_TILE = 16, 8192
#: bytes of images read back per block of ingest's second pass (a band of T rows, or part of one)
BAND_BYTES = 256 << 20
#: bytes of decoded images held at once in the first pass (fewer decoding threads for huge images)
DECODE_BYTES = 640 << 20
#: the largest raw capture staged in memory rather than in a temporary file (see staging_memory_bytes)
MEMORY_STAGING_BYTES = 2 << 30


@dataclass
class IngestResult:
    """What happened to one capture.

    ``status`` is ``"written"`` (new), ``"replaced"`` (new revision), ``"unchanged"`` (no-op),
    ``"repaired"`` (same input, but the store was damaged or had no checksums: rewritten),
    ``"retiled"`` (same revision, new tile size), or ``"error"`` (nothing written; see ``error``).
    """

    id: str
    status: str
    message: str
    revision: str | None = None
    error: InputError | None = None
    path: Path | None = None

    @property
    def ok(self) -> bool:
        return self.status != "error"


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    """SHA-256 of a file, streamed in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def capture_revision(spec: CaptureSpec, inputs: dict[str, str]) -> str:
    """SHA-256 over the sorted input hashes and the parsed capture description.

    The parsed part matters when defaults change (e.g. a colour space default): the same bytes
    then describe a different capture, and the pipeline must refit it.
    """
    doc = {
        "schema_version": STORE_SCHEMA_VERSION,
        "inputs": sorted(inputs.items()),
        "image_files": spec.image_files,
        "lights": spec.lights.tolist(),
        "light_kind": spec.light_kind,
        "width_mm": spec.width_mm,
        "height_mm": spec.height_mm,
        "camera_mm": spec.camera_mm,
        "colorspace": spec.colorspace,
        "saturation": spec.saturation,
        "metadata": spec.metadata,
    }
    # Only when present, so that the revisions of captures with a plain .lp stay what they were.
    if spec.lights_source != "lp":
        doc["lights_source"] = spec.lights_source
    if spec.mask:
        doc["mask"] = spec.mask
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def store_attrs(spec: CaptureSpec, inputs: dict[str, str], revision: str, tile: int) -> dict:
    """The group attributes of a capture store (``complete`` is added last, separately)."""
    return {
        "schema_version": STORE_SCHEMA_VERSION,
        "id": spec.id,
        "revision": revision,
        "inputs": dict(sorted(inputs.items())),
        "image_files": list(spec.image_files),
        "light_kind": spec.light_kind,
        "lights": spec.lights.tolist(),
        "width_mm": spec.width_mm,
        "height_mm": spec.height_mm,
        "camera_mm": spec.camera_mm,
        "colorspace": spec.colorspace,
        "saturation": spec.saturation,
        "dtype": spec.dtype,
        "height": spec.height,
        "width": spec.width,
        "channels": spec.channels,
        "tile": tile,
        "metadata": spec.metadata,
        "dropped_lights": list(spec.dropped_lights),
        "lights_source": spec.lights_source,
        "calibration": spec.calibration,
        "mask": {"circles": [list(c) for c in spec.mask]},
        "complete": False,
    }


#: an 8-bit capture is stored zstd-compressed only if a sample tile compresses at least this much
MIN_ZSTD_RATIO = 1.5


def _compressors(dtype: str, sample: np.ndarray | None = None):
    """The capture store's codecs: for 8-bit samples zstd at level 1 or none, then the crc32c.

    8-bit samples go to zstd whole (its window spans a whole tile stack) if ``sample`` (a tile
    stack of the capture) compresses by at least :data:`MIN_ZSTD_RATIO`; otherwise they are
    stored as they are. Photographs hardly compress: measured on a 256 x 256 tile of 49 real
    JPEG lights, zstd-1 kept 1/1.26 of the bytes at 31 ms to write and 13.5 ms to read the 9.6 MB
    (the run reads every tile twice), while smooth synthetic captures compress 12x at 10 ms.
    16-bit and float samples first go through a byte shuffle (Blosc), which puts the high
    bytes of neighbouring samples together, in large blocks so that zstd still sees long runs.
    Level 1: the store is written once and read twice per run, and higher levels cost several
    times the encode time for a few per cent of size on photographs.
    """
    from zarr.codecs import BloscCodec, ZstdCodec

    if np.dtype(dtype).itemsize == 1:
        codecs = [ZstdCodec(level=1, checksum=False)]
        if sample is not None and _zstd_ratio(sample) < MIN_ZSTD_RATIO:
            codecs = []
    else:
        codecs = [BloscCodec(cname="zstd", clevel=1, shuffle="shuffle", blocksize=1 << 20)]
    # the store's chunks end with a crc32c (catalog.integrity): damage is found, never fitted
    return list(integrity.with_checksum(codecs))


def _zstd_ratio(sample: np.ndarray) -> float:
    """How much zstd level 1 compresses ``sample``'s bytes (raw size over compressed size)."""
    import numcodecs

    data = np.ascontiguousarray(sample).tobytes()
    return len(data) / max(1, len(numcodecs.Zstd(level=1).encode(data)))


def _sample_stack(staged, T: int) -> np.ndarray:
    """The tile stack of the capture's centre tile (what :func:`_compressors` tries zstd on)."""
    K, H, W, C = staged.K, staged.H, staged.W, staged.C
    r0, c0 = (H // 2 // T) * T, (W // 2 // T) * T
    r1, c1 = min(r0 + T, H), min(c0 + T, W)
    block = staged.read_block(r0, r1, c0, c1, np.empty(K * (r1 - r0) * (c1 - c0) * C, staged.dtype))
    return _tile_stack(block, 0, c1 - c0)


def ingest_threads() -> int:
    """Threads that decode images and encode tiles: the CPUs this process may use (at most 8).

    ``PAINTLIGHT_INGEST_THREADS`` overrides it (1 gives a fully serial ingest).
    """
    env = os.environ.get("PAINTLIGHT_INGEST_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise InputError(f"PAINTLIGHT_INGEST_THREADS must be an integer, got {env!r}") from None
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        n = os.cpu_count() or 1
    return max(1, min(8, n))


def _available_memory() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes (None where there is no such file)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def staging_memory_bytes() -> int:
    """The largest raw capture (bytes) that ingest stages in memory instead of a temporary file.

    ``PAINTLIGHT_INGEST_MEMORY`` (bytes; 0 stages every capture on disk) overrides the default:
    :data:`MEMORY_STAGING_BYTES` and at most a quarter of the memory available now.
    """
    env = os.environ.get("PAINTLIGHT_INGEST_MEMORY")
    if env:
        try:
            value = int(env)
        except ValueError:
            value = -1
        if value < 0:
            raise InputError(f"PAINTLIGHT_INGEST_MEMORY must be a number of bytes (>= 0), got {env!r}")
        return value
    available = _available_memory()
    return MEMORY_STAGING_BYTES if available is None else min(MEMORY_STAGING_BYTES, available // 4)


class _MemoryImages:
    """The decoded images as one raw ``(K, H, W, C)`` array: :class:`_StagedImages` without the file.

    Blocks are views of the array (no copy); :func:`_tile_stack` reads them as they are.
    """

    def __init__(self, shape: tuple[int, int, int, int], dtype: np.dtype):
        self.K, self.H, self.W, self.C = shape
        self.dtype = np.dtype(dtype)
        # pages are taken as the images are written, not here. The memory is an anonymous map
        # rather than np.empty: numpy asks for transparent huge pages on every array of 4 MB or
        # more, and where the kernel compacts memory for such requests on the first touch (THP
        # "defrag" set to madvise, the common default) that touch stalled. Measured on a 2-core VM:
        # 4 MP ingest 1.8-3.2 s wall (0.5-2.4 s system) with 4 KB pages, 3.4-4.5 s (2.8-4.8 s) with
        # huge pages; the 516 MB staging area alone 0.26 s against up to 3.4 s.
        count = int(np.prod(shape))
        self._memory = mmap.mmap(-1, max(1, count * self.dtype.itemsize))
        self.array = np.frombuffer(self._memory, dtype=self.dtype, count=count).reshape(shape)

    def write(self, k: int, r0: int, band: np.ndarray) -> None:
        self.array[k, r0 : r0 + band.shape[0]] = band

    def image(self, k: int) -> np.ndarray:
        """Image ``k`` ``(H, W, C)``, writable: a decoder can fill it in place."""
        return self.array[k]

    def read_block(self, r0: int, r1: int, c0: int, c1: int, out=None, pool=None) -> np.ndarray:
        """Rows ``r0:r1``, columns ``c0:c1`` of every image: a ``(K, h, w, C)`` view (``out`` unused)."""
        return self.array[:, r0:r1, c0:c1]

    def close(self) -> None:
        # the map is unmapped when the last view of it goes (tiles may still be being written)
        self.array = None
        self._memory = None


class _StagedImages:
    """The decoded images as one raw ``(K, H, W, C)`` file: written image by image, read band by band.

    Written with ``pwrite`` and read with ``preadv`` rather than memory-mapped, so that the pages
    stay in the kernel's page cache and out of this process's resident set: memory is one band
    buffer, whatever the capture's size. Costs the raw size of the capture in temporary disk space.
    """

    def __init__(self, path: Path, shape: tuple[int, int, int, int], dtype: np.dtype):
        self.path = path
        self.K, self.H, self.W, self.C = shape
        self.dtype = np.dtype(dtype)
        self.row_bytes = self.W * self.C * self.dtype.itemsize
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        os.ftruncate(self.fd, self.K * self.H * self.row_bytes)

    def _offset(self, k: int, r0: int) -> int:
        return (k * self.H + r0) * self.row_bytes

    def write(self, k: int, r0: int, band: np.ndarray) -> None:
        view = memoryview(np.ascontiguousarray(band, dtype=self.dtype)).cast("B")
        offset = self._offset(k, r0)
        while len(view):  # pwrite may write less than asked (large buffers)
            n = os.pwrite(self.fd, view, offset)
            view, offset = view[n:], offset + n

    def read_block(self, r0: int, r1: int, c0: int, c1: int, out: np.ndarray, pool=None) -> np.ndarray:
        """Rows ``r0:r1``, columns ``c0:c1`` of every image into ``out``; returns the ``(K, h, w, C)`` view.

        ``out`` is a buffer of at least ``K * h * w * C`` samples. Whole rows are one read per image;
        a column range is one read per row. With a thread ``pool``, the images are read side by
        side (the reads release the GIL: the copies out of the page cache then share the cores).
        """
        h, w = r1 - r0, c1 - c0
        block = out.reshape(-1)[: self.K * h * w * self.C].reshape(self.K, h, w, self.C)
        item = self.dtype.itemsize

        def read(k: int) -> None:
            if w == self.W:
                self._read_into(block[k], self._offset(k, r0))
            else:
                for i in range(h):
                    self._read_into(block[k, i], self._offset(k, r0 + i) + c0 * self.C * item)

        if pool is None:
            for k in range(self.K):
                read(k)
        else:
            for fut in [pool.submit(read, k) for k in range(self.K)]:
                fut.result()
        return block

    def _read_into(self, dest: np.ndarray, offset: int) -> None:
        view = memoryview(dest).cast("B")
        while len(view):
            n = os.preadv(self.fd, [view], offset)
            if n <= 0:
                raise OSError(f"short read from {self.path}")
            view, offset = view[n:], offset + n

    def close(self) -> None:
        os.close(self.fd)
        self.path.unlink(missing_ok=True)


def _tile_stack(band: np.ndarray, c0: int, c1: int, out: np.ndarray | None = None) -> np.ndarray:
    """``(K, h, w, C)`` block -> the ``(h, c1 - c0, K, C)`` stack of its columns ``c0:c1``, contiguous.

    The C samples of a pixel move as one opaque element: the copy then moves a few bytes per
    element instead of one, which is what makes this transposition cheap. It needs only the C
    samples of a pixel to be adjacent (a block read from either staging area). ``out``: a flat
    buffer of at least the stack's samples to write it into (reused from tile to tile).
    """
    K, h, _, C = band.shape
    cols = band[:, :, c0:c1]
    pix = np.dtype((np.void, C * band.dtype.itemsize))
    packed = cols.view(pix)[..., 0] if band.strides[-1] == band.dtype.itemsize else None
    if packed is None:  # (never for a block read from a staging area)
        return np.ascontiguousarray(np.moveaxis(cols, 0, 2))
    n = h * (c1 - c0) * K * C
    flat = np.empty(n, band.dtype) if out is None else out.reshape(-1)[:n]
    stack = flat.view(pix).reshape(h, c1 - c0, K)
    np.copyto(stack, packed.transpose(1, 2, 0))
    return flat.reshape(h, c1 - c0, K, C)


def _release_memory() -> None:
    """Return freed heap to the OS (glibc only; a no-op elsewhere).

    Measured: streaming 20 decoded 4096 x 4096 images through zarr grew the resident set by
    ~15 MB per image although nothing was retained (glibc keeps freed blocks in fragmented
    per-thread arenas); trimming after each image keeps the peak at one image, whatever K is.
    """
    global _malloc_trim
    if _malloc_trim is None:
        try:
            import ctypes

            _malloc_trim = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim = None


def _clean_stale_staging(staging_root: Path, capture_id: str) -> None:
    """Remove staging folders for this capture left by processes that no longer exist."""
    if not staging_root.is_dir():
        return
    for p in staging_root.iterdir():
        head, _, rest = p.name.rpartition(".")  # <id>.<pid>.<token>
        cid, _, pid = head.rpartition(".")
        if cid == capture_id and pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)


def write_store(
    spec: CaptureSpec,
    dest: Path,
    attrs: dict,
    tile: int,
    max_pixels: int | None = None,
    on_image: Callable[[int, int], None] | None = None,
    threads: int | None = None,
) -> None:
    """Write a complete capture store at ``dest`` (which must not exist), in two passes.

    1. The images are decoded (``threads`` at a time) into a raw staging area, each as it comes:
       memory (:class:`_MemoryImages`) if the capture's raw size is within
       :func:`staging_memory_bytes`, else a file next to ``dest`` (:class:`_StagedImages`).
    2. For each band of T rows, the band of every image is read back and cut into the ``(T, T, K, C)``
       tile stacks, which are compressed and written ``threads`` at a time.

    Memory, staged in a file: ``threads`` decoded images (TIFF: bands) in pass 1; one band of
    every image (``K * T * W * C`` samples) plus ``threads`` tile stacks in pass 2; staged in
    memory, the raw capture as well. ``attrs["complete"] = True`` is written last.
    """
    import zarr
    from zarr.storage import LocalStore

    H, W, C, K = spec.height, spec.width, spec.channels, spec.n_lights
    T = tile
    dtype = np.dtype(spec.dtype)
    threads = threads or ingest_threads()
    raw_bytes = K * H * W * C * dtype.itemsize
    if raw_bytes <= staging_memory_bytes():
        staged = _MemoryImages((K, H, W, C), dtype)
    else:
        staged = _StagedImages(dest.parent / "images.raw", (K, H, W, C), dtype)
    try:
        _stage_images(spec, staged, T, max_pixels, on_image, threads)
        group = zarr.create_group(store=LocalStore(str(dest)), attributes=attrs)
        images = group.create_array(
            "images",
            shape=(H, W, K, C),
            dtype=dtype,
            chunks=(min(T, H), min(T, W), K, C),
            compressors=_compressors(spec.dtype, _sample_stack(staged, T)),
            fill_value=0,
            dimension_names=("y", "x", "light", "channel"),
            # every chunk is written and listed (a tile of zeros included), and zarr skips its
            # scan of each chunk for "all fill value"
            config={"write_empty_chunks": True},
        )
        _write_tiles(staged, images, T, threads)
    finally:
        staged.close()
    # the chunk list (sizes and crc32c of every chunk), so that a lost chunk is found, not zero-filled
    group.attrs[integrity.INTEGRITY_ATTR] = integrity.build_manifest(dest)
    group.attrs["complete"] = True  # last: a store without it is never read


def _stage_images(spec: CaptureSpec, staged, T: int, max_pixels, on_image, threads) -> None:
    """Pass 1 of :func:`write_store`: decode every image into the staging file (first error raised)."""
    from concurrent.futures import ThreadPoolExecutor

    H, W, C, dtype = spec.height, spec.width, spec.channels, np.dtype(spec.dtype)
    # TIFF bands of ~64 MB (other formats decode whole and yield views)
    step = T * max(1, (64 << 20) // max(1, T * W * C * dtype.itemsize))
    # each thread holds one whole decoded image (TIFF: one band)
    tiff = all(p.suffix.lower() in (".tif", ".tiff") for p in spec.image_paths)
    held = min(step, H) * W * C * dtype.itemsize if tiff else H * W * C * dtype.itemsize
    threads = max(1, min(threads, DECODE_BYTES // max(1, held)))

    def decode(k: int, path: Path) -> None:
        # a JPEG is decoded straight into a memory staging area (no decoded copy to make and free)
        if isinstance(staged, _MemoryImages) and read_image_into(path, staged.image(k), max_pixels):
            return
        for r0, band in iter_bands(path, step, max_pixels):
            if band.shape[1:] != (W, C) or band.dtype != dtype or r0 + band.shape[0] > H:
                raise InputError(
                    f"decoded image rows are {band.shape} {band.dtype}, expected {H} x {W} x {C} {dtype}",
                    path=str(path),
                )
            staged.write(k, r0, band)
            del band

    # the codecs release the GIL while decoding: threads decode images side by side
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="ingest-decode") as pool:
        futures = [pool.submit(decode, k, p) for k, p in enumerate(spec.image_paths)]
        try:
            for done, fut in enumerate(futures, start=1):
                fut.result()
                _release_memory()
                if on_image is not None:
                    on_image(done, len(futures))
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def _write_tiles(staged, images, T: int, threads: int) -> None:
    """Pass 2 of :func:`write_store`: every band of T rows cut into tile stacks and written.

    A band is read whole when it is at most :data:`BAND_BYTES`, else in groups of tile columns.
    """
    from concurrent.futures import ThreadPoolExecutor

    K, H, W, C = staged.K, staged.H, staged.W, staged.C
    h_max = min(T, H)
    stack_bytes = K * h_max * min(T, W) * C * staged.dtype.itemsize
    span = min(W, T * max(1, BAND_BYTES // max(1, stack_bytes)))
    # a file is read into this buffer; memory gives views
    buf = np.empty(K * h_max * span * C, dtype=staged.dtype) if isinstance(staged, _StagedImages) else None

    # one tile stack buffer per thread, reused: zarr has encoded and written a stack when its
    # assignment returns
    local = threading.local()

    def write(r0: int, g0: int, block: np.ndarray, c0: int) -> None:
        c1 = min(c0 + T, g0 + block.shape[2])
        if getattr(local, "stack", None) is None:
            local.stack = np.empty(K * h_max * min(T, W) * C, dtype=staged.dtype)
        images[r0 : r0 + block.shape[1], c0:c1] = _tile_stack(block, c0 - g0, c1 - g0, out=local.stack)

    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="ingest-tiles") as pool:
        for r0 in range(0, H, T):
            for g0 in range(0, W, span):
                block = staged.read_block(r0, min(r0 + T, H), g0, min(g0 + span, W), buf, pool)
                # the buffer is reused: every tile of this block is written before the next is read
                columns = range(g0, g0 + block.shape[2], T)
                for fut in [pool.submit(write, r0, g0, block, c0) for c0 in columns]:
                    fut.result()
    _release_memory()


def _existing(path: Path):
    try:
        return open_capture(path)
    except InputError:
        return None


class _Dirs:
    """Create the home folders only when a store is written, and remove what we created if
    nothing was (so that a run over bad input leaves the home exactly as it was)."""

    def __init__(self, home: Path):
        self.home = home
        self.created: list[Path] = []

    def ensure(self, path: Path) -> None:
        missing = []
        p = path
        while not p.exists():
            missing.append(p)
            p = p.parent
        for m in reversed(missing):
            m.mkdir()
            self.created.append(m)

    def tidy(self) -> None:
        staging = captures_dir(self.home) / ".staging"
        for p in [staging, *reversed(self.created)]:
            try:
                p.rmdir()  # only if empty
            except OSError:
                pass


def ingest_capture(
    spec: CaptureSpec,
    home: Path,
    *,
    tile: int = DEFAULT_TILE,
    max_pixels: int | None = None,
    dirs: _Dirs | None = None,
) -> IngestResult:
    """Hash, compare with the existing store, and (re)write one validated capture atomically."""
    dirs = dirs or _Dirs(home)
    inputs = {name: sha256_file(p) for name, p in spec.input_files().items()}
    revision = capture_revision(spec, inputs)
    final = capture_store_path(home, spec.id)
    old = _existing(final) if final.exists() else None
    damage = None
    if old is not None and old.attrs.get("revision") == revision and old.attrs.get("tile") == tile:
        # same input: keep the store only if every chunk is whole (re-ingesting is the repair)
        check = integrity.verify_store(final)
        if check.ok and check.checksummed:
            msg = f"unchanged (revision {revision[:12]}), nothing to do"
            return IngestResult(spec.id, "unchanged", msg, revision, path=final)
        damage = (
            f"{len(check.problems)} damaged chunk(s), first {check.problems[0].describe()}"
            if check.problems
            else "it had no checksums"
        )
    if damage is not None:
        status = "repaired"
    elif old is not None and old.attrs.get("revision") == revision:
        status = "retiled"
    else:
        status = "replaced" if final.exists() else "written"

    staging_root = captures_dir(home) / ".staging"
    dirs.ensure(staging_root)
    _clean_stale_staging(staging_root, spec.id)
    stage = staging_root / f"{spec.id}.{os.getpid()}.{secrets.token_hex(4)}"
    stage.mkdir(parents=True)  # parents: another run's tidy-up may just have removed .staging
    try:
        dest = stage / "store.zarr"
        write_store(spec, dest, store_attrs(spec, inputs, revision, tile), tile, max_pixels)
        if final.exists():
            # Two renames: the old store moves aside, the new one moves in; a reader in between
            # finds no store (never a mixed one). rename(2) cannot replace a non-empty folder.
            aside = stage / "previous.zarr"
            os.rename(final, aside)
            try:
                os.rename(dest, final)
            except BaseException:
                os.rename(aside, final)
                raise
        else:
            os.rename(dest, final)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    n_tiles = -(-spec.height // tile) * -(-spec.width // tile)
    verb = {
        "written": "written",
        "replaced": "new revision",
        "retiled": "re-tiled",
        "repaired": f"rewritten ({damage})",
    }[status]
    return IngestResult(
        spec.id,
        status,
        f"{verb}: revision {revision[:12]}, {spec.n_lights} lights, {n_tiles} tiles of {tile} -> {final}",
        revision,
        path=final,
    )


def check_tile(tile: int) -> int:
    if not isinstance(tile, int) or not MIN_TILE <= tile <= MAX_TILE:
        raise InputError(f"tile size must be an integer from {MIN_TILE} to {MAX_TILE}, got {tile!r}")
    return tile


def ingest_collection(
    collection: str | Path,
    home: str | Path,
    *,
    tile: int = DEFAULT_TILE,
    max_pixels: int | None = None,
    report: Callable[[IngestResult], None] | None = None,
    drop_below_horizon: bool = False,
    calibrate: bool = False,
) -> list[IngestResult]:
    """Validate every capture of a collection, then ingest the valid ones.

    Parameters
    ----------
    collection : path
        Folder of capture folders (or one capture folder).
    home : path
        ``$PAINTLIGHT_HOME``; stores go to ``home/captures/<id>.zarr``.
    tile : int
        Tile edge T in pixels: chunks are ``(T, T, K, C)``.
    max_pixels : int, optional
        Decompression-bomb limit per image.
    drop_below_horizon : bool
        Leave out lights with z <= 0 instead of refusing the capture.
    calibrate : bool
        Calibrate every capture folder without a ``.lp`` from the sphere in its photographs
        (as ``calibrate = "sphere"`` in its ``capture.toml`` does for one capture).
    report : callable, optional
        Called with each :class:`IngestResult` as it happens: first one ``"valid"`` or ``"error"``
        result per capture, then one per ingested capture.

    Returns
    -------
    list of IngestResult
        The final result per capture (``error`` for every capture that got no store).
    """
    check_tile(tile)
    home = Path(home)
    emit = report or (lambda r: None)
    folders, problems = discover_collection(collection, calibrate=calibrate)
    results: dict[str, IngestResult] = {}
    for exc in problems:
        r = IngestResult(Path(exc.path).name, "error", exc.one_line(), error=exc)
        results[r.id] = r
        emit(r)
    specs: list[CaptureSpec] = []
    for folder in folders:
        cid = Path(os.path.abspath(folder)).name
        try:
            spec = validate_capture(
                folder, max_pixels, drop_below_horizon=drop_below_horizon, calibrate=calibrate
            )
        except InputError as exc:
            r = IngestResult(cid, "error", exc.one_line(), error=exc)
            results[cid] = r
            emit(r)
            continue
        specs.append(spec)
        emit(IngestResult(cid, "valid", f"valid: {spec.describe()}"))

    dirs = _Dirs(home)
    try:
        for spec in specs:
            try:
                r = ingest_capture(spec, home, tile=tile, max_pixels=max_pixels, dirs=dirs)
            except InputError as exc:  # e.g. corrupt pixel data found only when decoding
                r = IngestResult(spec.id, "error", exc.one_line(), error=exc)
            results[spec.id] = r
            emit(r)
    finally:
        dirs.tidy()
    return [results[k] for k in sorted(results)]
