"""Ingest: validate every capture of a collection, then tile each into a zarr store, atomically.

A capture becomes ``$PAINTLIGHT_HOME/captures/<id>.zarr``: an ``images`` array ``(H, W, K, C)`` in
the files' own dtype, chunked ``(T, T, K, C)`` so that one chunk is one spatial tile with every
light (what a fitting worker reads), plus the geometry, metadata and input hashes as attributes
(docs/architecture.md, "Capture store").

Memory. A capture is never read whole. Images are decoded one at a time (TIFF band by band,
other formats whole: their codecs cannot stream) and streamed into a temporary array sharded by
(image, band of T rows) with (T x T) inner chunks; then each output tile gathers its K inner
chunks. Peak memory is about one decoded image (one band for TIFF)
plus a few tile stacks (``T * T * K * C`` samples), independent of the number of lights.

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
import os
import secrets
import shutil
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
from workflow.imageio import iter_bands

DEFAULT_TILE = 256
MIN_TILE, MAX_TILE = 16, 8192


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


def _compressors(dtype: str, fast: bool):
    from zarr.codecs import BloscCodec

    # Byte shuffle groups the high and low bytes of 16-bit / float samples, which compress far
    # better apart; lz4 for the temporary array (speed), zstd for the store (size).
    shuffle = "noshuffle" if dtype == "uint8" else "shuffle"
    if fast:
        return [BloscCodec(cname="lz4", clevel=1, shuffle=shuffle)]
    # the store's chunks end with a crc32c (catalog.integrity): damage is found, never fitted
    return list(integrity.with_checksum([BloscCodec(cname="zstd", clevel=3, shuffle=shuffle)]))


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
) -> None:
    """Write a complete capture store at ``dest`` (which must not exist), two-stage.

    Stage 1 streams each image into ``dest/../bands.zarr`` (shards = one image x T rows, inner
    chunks T x T). Stage 2 reads, per output tile, the K inner chunks of that tile and writes one
    ``(T, T, K, C)`` chunk (a few neighbouring tiles per round trip, at most ~64 MB).
    ``attrs["complete"] = True`` is written last.
    """
    import zarr
    from zarr.storage import LocalStore

    H, W, C, K = spec.height, spec.width, spec.channels, spec.n_lights
    T = tile
    dtype = np.dtype(spec.dtype)
    tmp_path = dest.parent / "bands.zarr"
    tmp = zarr.create_group(store=LocalStore(str(tmp_path))).create_array(
        "bands",
        shape=(K, H, W, C),
        dtype=dtype,
        chunks=(1, min(T, H), min(T, W), C),
        shards=(1, min(T, H), -(-W // T) * min(T, W) if W > T else W, C),
        compressors=_compressors(spec.dtype, fast=True),
        fill_value=0,
    )
    # Whole shards per write (never a read-modify-write of a shard), several at once up to
    # ~64 MB: fewer round trips through zarr's event loop, bounded extra memory.
    step = T * max(1, (64 << 20) // max(1, T * W * C * dtype.itemsize))
    for k, p in enumerate(spec.image_paths):
        for r0, band in iter_bands(p, step, max_pixels):
            if band.shape[1:] != (W, C) or band.dtype != dtype or r0 + band.shape[0] > H:
                raise InputError(
                    f"decoded image rows are {band.shape} {band.dtype}, expected {H} x {W} x {C} {dtype}",
                    path=str(p),
                )
            tmp[k, r0 : r0 + band.shape[0]] = band
            del band
        _release_memory()
        if on_image is not None:
            on_image(k + 1, K)

    group = zarr.create_group(store=LocalStore(str(dest)), attributes=attrs)
    images = group.create_array(
        "images",
        shape=(H, W, K, C),
        dtype=dtype,
        chunks=(min(T, H), min(T, W), K, C),
        compressors=_compressors(spec.dtype, fast=False),
        fill_value=0,
        dimension_names=("y", "x", "light", "channel"),
    )
    # A few whole tiles per round trip (up to ~64 MB of tile stacks): memory stays bounded by
    # tiles, not by the image width.
    span = T * max(1, (64 << 20) // max(1, T * T * K * C * dtype.itemsize))
    for r0 in range(0, H, T):
        for c0 in range(0, W, span):
            block = tmp[:, r0 : r0 + T, c0 : c0 + span, :]  # (K, h, w, C): whole inner chunks
            images[r0 : r0 + T, c0 : c0 + span] = np.moveaxis(block, 0, 2)
            del block
        _release_memory()
    shutil.rmtree(tmp_path)
    # the chunk list (sizes and crc32c of every chunk), so that a lost chunk is found, not zero-filled
    group.attrs[integrity.INTEGRITY_ATTR] = integrity.build_manifest(dest)
    group.attrs["complete"] = True  # last: a store without it is never read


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
