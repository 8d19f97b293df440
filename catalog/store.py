r"""Asset versions on disk: one immutable zarr (v3) group per version.

Layout of ``assets/<id>/v<N>.zarr``
----------------------------------
``params/<name>``    per-pixel parameter maps, shape ``(H, W, *trailing)``, chunks ``(T, T, *trailing)``
                     (one chunk = one spatial tile, so pipeline workers write disjoint chunks).
                     Storage dtype per :func:`storage_dtype`.
``coeffs``           residual coefficients ``(H, W, M)``, uint8 or uint16 (``value = q * scale + bias``)
                     or float32 when unquantised; chunks ``(T, T, M)``. Absent when M = 0.
``coeff_scale``,     float32 ``(M,)``: the dequantisation of ``coeffs``.
``coeff_bias``
``residual_mean``    float32 ``(K, C)``; absent when the asset keeps no residual.
``residual_basis``   float32 ``(M, K, C)``.
attrs                ``schema_version``, ``uuid`` (matches the catalog row), ``asset_id``, ``model``,
                     ``shape``, ``channels``, ``n_lights``, ``n_components``, ``coeff_bits``, ``tile``,
                     ``params`` ({name: {"trailing": [...], "dtype": ...}}), ``light_dirs``,
                     ``light_kind``, ``light_positions_mm``, ``rig``, ``width_mm``, ``height_mm``,
                     ``camera_mm``, ``colorspace``, ``metadata``, ``bytes_per_pixel``, and
                     ``complete`` (written last).

A version is written under ``assets/.staging/`` (:func:`create_staging`, then workers write tiles
through :func:`open_staging`), sealed by :func:`finish_staging` (meta, fsync, ``complete``), and only
then renamed into place by ``catalog.api.Catalog.publish``. A staging folder is named
``<asset_id>-<uuid>.<pid>.zarr`` after the process that created it (and publishes it), so the
folders of writers that died can be removed (:func:`clean_dead_stagings`).

Storage dtypes
--------------
``kd``, ``ks`` and ``normal`` are stored as float16: 6 bytes per map instead of 12. Float16 keeps
11 significant bits, a relative error of at most :math:`2^{-11}` after rounding. For a colour in
[0, 1] that is under 0.05 of an 8-bit grey level after sRGB encoding. A unit normal moves by about
:math:`4 \cdot 10^{-4}` rad (renormalised on load), and the Phong lobe :math:`\cos^n\theta`, whose
slope in :math:`\theta` is at most about :math:`\sqrt{n/e}`, amplifies that most for sharp lobes.
``tests/test_catalog_store.py`` bounds the effect (Lambert + Blinn-Phong, n from 5 to 200, ks up
to 0.5): below 0.05 grey levels RMS and under one 8-bit step at the worst pixel, against fit errors
of several grey levels. ``shininess`` and every other float map (PTM/HSH coefficients, which can be
large and are multiplied by large basis values) stay float32; integer and boolean maps (``lobe``)
keep their dtype.

Bytes per pixel
---------------
:func:`bytes_per_pixel` (:func:`paintlight.quantize.per_pixel_bytes` at storage dtypes) is the
*uncompressed* size of the per-pixel arrays at their stored dtypes, divided by the pixel count:
:math:`\sum_{maps} \text{itemsize} \cdot \prod \text{trailing} + M \cdot \text{itemsize(coeffs)}`.
Per-painting arrays (residual basis and mean, lights) are excluded: they do not grow with the image
(a 43-light RGB basis of 13 components is 6.7 kB in total).
The paper model with 8-bit coefficients and M components: 2*(3+3+3) + 4 + 1 + M = 23 + M bytes.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import shutil
import uuid as uuidlib
from pathlib import Path

import numpy as np

from catalog import integrity
from catalog.chunkfile import ChunkLayout, write_chunk_file
from paintlight.asset import ASSET_SCHEMA_VERSION, Asset, QuantizedPlanes
from paintlight.errors import CatalogError
from paintlight.quantize import per_pixel_bytes

FLOAT16_PARAMS = frozenset({"kd", "ks", "normal"})
COEFF_DTYPES = {8: np.uint8, 16: np.uint16, 32: np.float32}
FLOAT16_MAX = float(np.finfo(np.float16).max)
META_KEYS = (
    "model",
    "light_dirs",
    "light_kind",
    "light_positions_mm",
    "rig",
    "width_mm",
    "height_mm",
    "camera_mm",
    "colorspace",
    "residual_mean",
    "residual_basis",
    "coeff_scale",
    "coeff_bias",
    "metadata",
    "light_model",
    "light_mean",
    "light_components",
)


def storage_dtype(name: str, dtype=np.float32) -> np.dtype:
    """The dtype parameter map ``name`` is stored with (see the module docstring)."""
    dtype = np.dtype(dtype)
    if dtype.kind in "biu":
        return dtype
    if name in FLOAT16_PARAMS:
        return np.dtype(np.float16)
    return np.dtype(np.float32)


def as_stored(name: str, values: np.ndarray) -> np.ndarray:
    """Map ``name`` rounded to its storage dtype (:func:`storage_dtype`), as a version holds it."""
    values = np.asarray(values)
    return values.astype(storage_dtype(name, values.dtype), copy=False)


def as_loaded(params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    r"""Stored maps as :func:`load_asset` gives them back: floats as float32, ``normal`` unit length.

    A normal rounded to float16 is off unit length by up to :math:`2^{-11}`; it is renormalised,
    :math:`n / \lVert n \rVert`, where :math:`\lVert n \rVert > 0` (a zero normal stays zero).
    ``as_loaded({n: as_stored(n, v)})`` is what a renderer of the stored asset sees.
    """
    out = {}
    for name, v in params.items():
        v = np.asarray(v)
        if v.dtype.kind == "f":
            v = v.astype(np.float32)
            if name == "normal" and v.shape[-1] == 3:
                norm = np.linalg.norm(v, axis=-1, keepdims=True)
                v = np.where(norm > 0, v / np.where(norm > 0, norm, 1), v).astype(np.float32)
        out[name] = v
    return out


def planned_bytes_per_pixel(
    param_shapes: dict[str, tuple[int, ...]],
    n_components: int,
    coeff_bits: int | None = 8,
    param_dtypes: dict[str, object] | None = None,
) -> float:
    """Bytes per pixel an asset with these maps will take (same definition as :func:`bytes_per_pixel`)."""
    param_dtypes = param_dtypes or {}
    layout = [
        (trailing, storage_dtype(name, param_dtypes.get(name, np.float32)))
        for name, trailing in param_shapes.items()
    ]
    if n_components:
        layout.append(((int(n_components),), COEFF_DTYPES[coeff_bits or 32]))
    return float(per_pixel_bytes(layout))


# ``<asset_id>-<uuid hex>.<pid>.zarr``; folders named before the pid was recorded (``<id>-<uuid>.zarr``)
# do not match, and are never removed as dead
_STAGING_NAME = re.compile(r"(?P<asset_id>.+)-(?P<token>[0-9a-f]{32})\.(?P<pid>[0-9]{1,10})\.zarr")


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (signal 0 probes without signalling)."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    except OverflowError:  # beyond any pid
        return False
    return True


def staging_writer_pid(path: str | Path) -> int | None:
    """The pid recorded in a staging folder's name, or None (not a name :func:`create_staging` gives)."""
    m = _STAGING_NAME.fullmatch(Path(path).name)
    return int(m["pid"]) if m else None


def clean_dead_stagings(staging_root: str | Path) -> list[Path]:
    """Remove the staging folders whose creating process no longer exists; returns them.

    A live writer's folder, and any folder whose name records no pid, is kept. The pid is checked
    on this machine only (a staging root shared by several hosts is not supported).
    """
    root = Path(staging_root)
    if not root.is_dir():
        return []
    removed = []
    for p in root.iterdir():
        pid = staging_writer_pid(p)
        if pid is not None and not pid_alive(pid):
            discard(p)
            removed.append(p)
    return removed


def _open_group(path: Path, mode: str):
    import zarr
    from zarr.storage import LocalStore

    if not (Path(path) / "zarr.json").is_file():
        raise CatalogError("not an asset version folder (no zarr.json)", path=str(path))
    store = LocalStore(str(path), read_only=(mode == "r"))
    try:
        return zarr.open_group(store=store, mode=mode, zarr_format=3)
    except Exception as exc:  # zarr raises several unrelated types for a damaged group
        raise CatalogError(
            f"unreadable asset version ({type(exc).__name__}: {exc})", path=str(path)
        ) from None


def create_staging(
    staging_root: str | Path,
    asset_id: str,
    *,
    shape: tuple[int, int],
    model: str,
    param_shapes: dict[str, tuple[int, ...]],
    channels: int,
    n_lights: int,
    n_components: int = 0,
    coeff_bits: int | None = 8,
    tile: int = 256,
    param_dtypes: dict[str, object] | None = None,
) -> Path:
    """Create an empty version group under ``staging_root``; workers then fill it tile by tile.

    Parameters
    ----------
    staging_root : path-like
        ``$PAINTLIGHT_HOME/assets/.staging`` (same filesystem as the final place, so the publishing
        rename is atomic).
    asset_id : str
        Only used to name the folder and recorded in the attrs.
    shape : (H, W)
    model : str
    param_shapes : dict
        Trailing per-pixel shape of each map, as ``Model.param_shapes(C)`` returns.
    channels, n_lights, n_components : int
        C, K and M.
    coeff_bits : {8, 16, 32, None}
        8/16: quantised uint planes; 32 or None: float32 coefficients.
    tile : int
        T, the chunk edge (the pipeline's tile size).
    param_dtypes : dict, optional
        Dtype each map has in memory (integer maps keep theirs); default float32.

    Returns
    -------
    Path
        The staging folder; pass it to :func:`open_staging`, then to ``Catalog.publish``.
    """
    H, W = (int(shape[0]), int(shape[1]))
    if H < 1 or W < 1:
        raise CatalogError(f"asset shape must be positive, got {shape}")
    if tile < 1:
        raise CatalogError(f"tile must be >= 1, got {tile}")
    if coeff_bits not in COEFF_DTYPES and coeff_bits is not None:
        raise CatalogError(f"coeff_bits must be 8, 16 or 32, got {coeff_bits}")
    import zarr
    from zarr.storage import LocalStore

    staging_root = Path(staging_root)
    staging_root.mkdir(parents=True, exist_ok=True)
    token = uuidlib.uuid4().hex
    path = staging_root / f"{asset_id}-{token}.{os.getpid()}.zarr"
    param_dtypes = param_dtypes or {}
    th, tw = min(tile, H), min(tile, W)
    params_meta = {}
    group = zarr.create_group(store=LocalStore(str(path)), zarr_format=3)
    pg = group.require_group("params")
    for name, trailing in param_shapes.items():
        trailing = tuple(int(t) for t in trailing)
        dt = storage_dtype(name, param_dtypes.get(name, np.float32))
        pg.create_array(
            name,
            shape=(H, W, *trailing),
            dtype=dt,
            chunks=(th, tw, *trailing),
            fill_value=0,
            compressors=integrity.with_checksum(),
            config=_EVERY_CHUNK,
        )
        params_meta[name] = {"trailing": list(trailing), "dtype": dt.name}
    if n_components:
        cdt = np.dtype(COEFF_DTYPES[coeff_bits or 32])
        group.create_array(
            "coeffs",
            shape=(H, W, int(n_components)),
            dtype=cdt,
            chunks=(th, tw, int(n_components)),
            fill_value=0,
            compressors=integrity.with_checksum(),
            config=_EVERY_CHUNK,
        )
    group.update_attributes(
        {
            "schema_version": ASSET_SCHEMA_VERSION,
            "uuid": token,
            "asset_id": asset_id,
            "model": model,
            "shape": [H, W],
            "channels": int(channels),
            "n_lights": int(n_lights),
            "n_components": int(n_components),
            "coeff_bits": int(coeff_bits or 32),
            "tile": int(tile),
            "params": params_meta,
            "bytes_per_pixel": planned_bytes_per_pixel(param_shapes, n_components, coeff_bits, param_dtypes),
            "complete": False,
        }
    )
    return path


#: every chunk is written, a tile of zeros included: zarr then skips its scan of each chunk for
#: "all fill value" (the slowest part of a tile write), and the chunk list holds every tile
_EVERY_CHUNK = {"write_empty_chunks": True}


def open_staging(path: str | Path):
    """The writable zarr group of a staging version (``params/<name>``, ``coeffs``)."""
    group = _open_group(Path(path), "r+")
    if group.attrs.get("complete"):
        raise CatalogError("this version is sealed; it can no longer be written", path=str(path))
    return group


def _as_storage(name: str, dtype: np.dtype, values) -> np.ndarray:
    """``values`` cast to an array's storage dtype, refusing float16 overflow."""
    values = np.asarray(values)
    if dtype == np.float16 and values.size and np.nanmax(np.abs(values)) > FLOAT16_MAX:
        raise CatalogError(f"parameter {name!r} exceeds the float16 range ({FLOAT16_MAX:g})")
    return values.astype(dtype)


def write_param_tile(group, name: str, rows: slice, cols: slice, values: np.ndarray) -> None:
    """Write one tile of map ``name``, casting to its storage dtype (refusing float16 overflow)."""
    arr = group[f"params/{name}"]
    arr[rows, cols] = _as_storage(name, arr.dtype, values)


def write_tile(path: str | Path, rows: slice, cols: slice, maps: dict[str, np.ndarray]) -> None:
    """Write one tile of several maps of a staging version at once.

    ``maps`` is keyed by the array's path in the version: ``"params/<name>"`` or ``"coeffs"``.
    Each map is cast as :func:`write_param_tile` casts it. A tile that is one whole chunk of
    every map (the pipeline's tiles are) is encoded and written here, chunk file by chunk file
    (:mod:`catalog.chunkfile`, the bytes zarr would write): through zarr, opening the group and
    its arrays and each write was a round trip into its event loop of a few milliseconds however
    small the chunk (7.1 ms for a 256 x 256 tile of 16 8-bit planes, against 2.1 ms). Any other
    region is written through zarr, all maps in one call into its loop.
    """
    path = Path(path)
    try:
        attrs = json.loads((path / "zarr.json").read_bytes()).get("attributes", {})
    except FileNotFoundError:
        raise CatalogError("not an asset version folder (no zarr.json)", path=str(path)) from None
    except ValueError:
        raise CatalogError("unreadable version metadata (zarr.json)", path=str(path)) from None
    if attrs.get("complete"):
        raise CatalogError("this version is sealed; it can no longer be written", path=str(path))
    layouts = {key: _array_layout(path / key) for key in maps}
    chunks = {key: lay.chunk_of((rows, cols)) if lay is not None else None for key, lay in layouts.items()}
    if any(idx is None for idx in chunks.values()):
        flush_early(_write_tile_zarr(path, rows, cols, maps))
        return
    stored = {}
    for key, values in maps.items():  # every map is checked before any is written
        lay = layouts[key]
        stored[key] = _as_storage(key.rpartition("/")[2], lay.dtype, values)
        expected = (len(range(*rows.indices(lay.shape[0]))), len(range(*cols.indices(lay.shape[1]))),
                    *lay.shape[2:])
        if stored[key].shape != expected:
            raise CatalogError(f"a tile of {key!r} must have shape {expected}, got {stored[key].shape}",
                               path=str(path))
    files = [path / key / layouts[key].key(chunks[key]) for key in maps]
    for key, file in zip(maps, files, strict=True):
        write_chunk_file(file, layouts[key].encode(stored[key]))
    flush_early(files)


@functools.lru_cache(maxsize=64)
def _layout_of(array_json: str, identity: tuple[int, int, int]):
    try:
        return ChunkLayout.from_metadata(json.loads(Path(array_json).read_bytes()))
    except (OSError, ValueError):
        return None


def _array_layout(array_dir: Path):
    """The chunk layout of the array in ``array_dir`` (``None``: zarr writes it), cached per zarr.json."""
    meta = array_dir / "zarr.json"
    try:
        st = meta.stat()
    except OSError:
        return None
    return _layout_of(str(meta), (st.st_ino, st.st_mtime_ns, st.st_size))


def _write_tile_zarr(path: Path, rows: slice, cols: slice, maps: dict[str, np.ndarray]) -> list[Path]:
    """:func:`write_tile` through zarr: all maps in one call into its event loop; the files written."""
    import asyncio

    import zarr.api.asynchronous as zasync
    from zarr.core.sync import sync
    from zarr.storage import LocalStore

    async def write() -> list[Path]:
        group = await zasync.open_group(store=LocalStore(str(path)), mode="r+", zarr_format=3)
        if group.attrs.get("complete"):
            raise CatalogError("this version is sealed; it can no longer be written", path=str(path))
        arrays = await asyncio.gather(*(group.getitem(key) for key in maps))
        values = [_as_storage(key.rpartition("/")[2], arr.dtype, v)
                  for arr, (key, v) in zip(arrays, maps.items(), strict=True)]
        await asyncio.gather(*(arr.setitem((rows, cols), v) for arr, v in zip(arrays, values, strict=True)))
        return [path / key / chunk for key, arr in zip(maps, arrays, strict=True)
                for chunk in _chunk_keys(arr.metadata, rows, cols)]

    return sync(write())


def _chunk_keys(meta, rows: slice, cols: slice) -> list[str]:
    """The keys of an array's chunks (zarr metadata ``meta``) holding rows x cols, all of any further axis."""
    import itertools

    shape, chunks = meta.shape, meta.chunk_grid.chunk_shape
    spans = [range(rows.start // chunks[0], (rows.stop - 1) // chunks[0] + 1),
             range(cols.start // chunks[1], (cols.stop - 1) // chunks[1] + 1),
             *(range(-(-n // c)) for n, c in zip(shape[2:], chunks[2:], strict=True))]
    return [meta.encode_chunk_key(idx) for idx in itertools.product(*spans)]


#: the background threads of :func:`flush_early` (made on first use, one set a process)
_early_flush = None


def flush_early(files) -> None:
    """Start writing ``files`` to disk in background threads of this process; nothing waits for it.

    A version's files are fsynced once more as it is sealed (:func:`fsync_tree`, which alone
    makes them durable): a file already on disk costs that pass an open and an fsync with
    nothing to write, instead of its write-back while the run waits. A worker's tile chunks are
    flushed as it goes on to its next tile: the seal's flush of a 16 MP version's 273 files then
    took 0.02-0.08 s, not 0.12-0.15 s.
    A file that cannot be flushed here (removed since: a discarded staging) is left to that pass.
    """
    global _early_flush
    if _early_flush is None:
        from concurrent.futures import ThreadPoolExecutor

        _early_flush = ThreadPoolExecutor(max_workers=2, thread_name_prefix="flush-early")
    for f in files:
        _early_flush.submit(_fsync_quietly, Path(f))


def _as_f32(value, name: str, shape: tuple | None = None) -> np.ndarray:
    a = np.asarray(value, dtype=np.float32)
    if shape is not None and a.shape != shape:
        raise CatalogError(f"{name} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise CatalogError(f"{name} holds NaN or infinite values")
    return a


def finish_staging(path: str | Path, meta: dict) -> dict:
    """Write the non-tile fields, fsync every file, and mark the group complete.

    Parameters
    ----------
    path : path-like
        A staging folder from :func:`create_staging` whose tiles are written.
    meta : dict
        Keys of ``META_KEYS``: ``light_dirs`` (K, 3) required; ``residual_mean`` (K, C),
        ``residual_basis`` (M, K, C), ``coeff_scale`` / ``coeff_bias`` (M,) (required for quantised
        coefficients when M > 0); the rest as in :class:`paintlight.asset.Asset`.

    Returns
    -------
    dict
        The group attrs as sealed (includes ``uuid`` and ``bytes_per_pixel``).
    """
    path = Path(path)
    unknown = sorted(set(meta) - set(META_KEYS))
    if unknown:
        raise CatalogError(f"unknown asset meta keys {unknown}; allowed: {', '.join(META_KEYS)}")
    group = open_staging(path)
    attrs = dict(group.attrs)
    K, C, M = attrs["n_lights"], attrs["channels"], attrs["n_components"]
    if meta.get("model", attrs["model"]) != attrs["model"]:
        raise CatalogError(f"meta model {meta['model']!r} differs from the staging model {attrs['model']!r}")
    light_dirs = _as_f32(meta.get("light_dirs"), "light_dirs", (K, 3))
    kind = meta.get("light_kind", "directions")
    if kind not in ("directions", "positions"):
        raise CatalogError(f"light_kind must be 'directions' or 'positions', got {kind!r}")
    positions = meta.get("light_positions_mm")
    if positions is not None:
        positions = _as_f32(positions, "light_positions_mm", (K, 3)).tolist()
    camera = meta.get("camera_mm")
    if camera is not None:
        camera = _as_f32(camera, "camera_mm", (3,)).tolist()
    arrays: dict[str, np.ndarray] = {}
    if meta.get("residual_mean") is not None:
        arrays["residual_mean"] = _as_f32(meta["residual_mean"], "residual_mean", (K, C))
    if M:
        basis = meta.get("residual_basis")
        if basis is None:
            raise CatalogError(f"the asset has {M} components but meta has no residual_basis")
        arrays["residual_basis"] = _as_f32(basis, "residual_basis", (M, K, C))
        if attrs["coeff_bits"] in (8, 16):
            for key in ("coeff_scale", "coeff_bias"):
                if meta.get(key) is None:
                    raise CatalogError(f"quantised coefficients need meta[{key!r}] of shape ({M},)")
                arrays[key] = _as_f32(meta[key], key, (M,))
    elif meta.get("residual_basis") is not None and np.asarray(meta["residual_basis"]).size:
        raise CatalogError("meta has a residual_basis but the staging version was created with 0 components")
    light_model = _check_light_model(meta, attrs, C, arrays)
    # everything validated: only now write (overwrite: a failed earlier attempt may have left some)
    for name, data in arrays.items():
        group.create_array(name, data=data, overwrite=True, compressors=integrity.with_checksum())

    from catalog.records import json_safe

    def _float_or_none(v):
        return None if v is None else float(v)

    group.update_attributes(
        {
            "light_dirs": light_dirs.tolist(),
            "light_kind": kind,
            "light_positions_mm": positions,
            "rig": str(meta.get("rig", "dome")),
            "width_mm": _float_or_none(meta.get("width_mm")),
            "height_mm": _float_or_none(meta.get("height_mm")),
            "camera_mm": camera,
            "colorspace": str(meta.get("colorspace", "srgb")),
            "metadata": json_safe(meta.get("metadata") or {}),
            "light_model": light_model,
            "bytes_per_pixel": bytes_per_pixel(group),
        }
    )
    # the chunk list of every array, so that a chunk lost later is found rather than read as zeros
    group.update_attributes({integrity.INTEGRITY_ATTR: integrity.build_manifest(path)})
    fsync_tree(path)
    # ``complete`` last, then fsync its zarr.json: a reader that sees it sees everything before it
    group.update_attributes({"complete": True})
    _fsync_file(path / "zarr.json")
    _fsync_dir(path)
    return dict(group.attrs)


def _check_light_model(meta: dict, attrs: dict, C: int, arrays: dict) -> dict | None:
    """Validate a light-basis representation's meta (``paintlight.asset.Asset.light_model``).

    Adds ``light_mean`` and ``light_components`` to ``arrays`` and returns the JSON attrs.
    """
    lm = meta.get("light_model")
    if lm is None:
        return None
    from paintlight.errors import InputError
    from paintlight.lightbasis import representation_from_meta

    planes = attrs["params"].get("planes")
    if planes is None or len(planes["trailing"]) != 1:
        raise CatalogError("a light-basis asset stores exactly one per-pixel map, planes (H, W, M)")
    M = int(planes["trailing"][0])
    mean = np.asarray(meta.get("light_mean"), dtype=np.float32)
    comps = np.asarray(meta.get("light_components"), dtype=np.float32)
    try:
        rep = representation_from_meta(lm, mean, comps)
    except InputError as exc:
        raise CatalogError(str(exc)) from None
    nb = rep.basis.size
    _as_f32(mean, "light_mean", (nb, C))
    _as_f32(comps, "light_components", (M, nb, C))
    scale = _as_f32(lm.get("scale"), "light_model scale", (M,))
    bias = _as_f32(lm.get("bias"), "light_model bias", (M,))
    if np.any(scale <= 0):
        raise CatalogError("light_model scale must be positive")
    arrays["light_mean"], arrays["light_components"] = mean, comps
    return {**rep.describe(), "scale": scale.tolist(), "bias": bias.tolist()}


def bytes_per_pixel(group) -> float:
    """Uncompressed bytes per pixel of the per-pixel arrays at their stored dtypes (module docstring)."""
    arrays = [arr for _, arr in group["params"].arrays()]
    if "coeffs" in group:
        arrays.append(group["coeffs"])
    return float(per_pixel_bytes((arr.shape[2:], arr.dtype) for arr in arrays))


def asset_meta(asset: Asset) -> dict:
    """The ``meta`` dict of an in-memory asset (the non-tile fields)."""
    meta = {
        "model": asset.model,
        "light_dirs": asset.light_dirs,
        "light_kind": asset.light_kind,
        "light_positions_mm": asset.light_positions_mm,
        "rig": asset.rig,
        "width_mm": asset.width_mm,
        "height_mm": asset.height_mm,
        "camera_mm": asset.camera_mm,
        "colorspace": asset.colorspace,
        "residual_mean": asset.residual_mean,
        "residual_basis": asset.residual_basis if asset.n_components else None,
        "metadata": asset.metadata,
        "light_model": asset.light_model,
        "light_mean": asset.light_mean,
        "light_components": asset.light_components,
    }
    if isinstance(asset.coeffs, QuantizedPlanes):
        meta["coeff_scale"] = asset.coeffs.scale
        meta["coeff_bias"] = asset.coeffs.bias
    return meta


def staging_args(asset: Asset, tile: int = 256) -> dict:
    """Keyword arguments of :func:`create_staging` for an in-memory asset."""
    H, W = asset.shape
    M = asset.n_components
    if isinstance(asset.coeffs, QuantizedPlanes):
        bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(np.asarray(asset.coeffs.q).dtype)
        if bits is None:
            raise CatalogError(f"quantised coefficients must be uint8 or uint16, got {asset.coeffs.q.dtype}")
    else:
        bits = 32
    channels = 1
    if asset.residual_mean is not None and np.ndim(asset.residual_mean) == 2:
        channels = int(np.shape(asset.residual_mean)[1])
    elif "kd" in asset.params and np.ndim(asset.params["kd"]) == 3:
        channels = int(np.shape(asset.params["kd"])[2])
    elif asset.params:
        first = np.asarray(next(iter(asset.params.values())))
        channels = int(first.shape[-1]) if first.ndim >= 3 else 1
    return {
        "shape": (H, W),
        "model": asset.model,
        "param_shapes": {k: tuple(np.shape(v)[2:]) for k, v in asset.params.items()},
        "param_dtypes": {k: np.asarray(v).dtype for k, v in asset.params.items()},
        "channels": channels,
        "n_lights": int(np.shape(asset.light_dirs)[0]),
        "n_components": M,
        "coeff_bits": bits,
        "tile": tile,
    }


def write_arrays(group, asset: Asset) -> None:
    """Write every per-pixel array of an in-memory asset into a staging group (small assets)."""
    H, W = asset.shape
    for name, value in asset.params.items():
        value = np.asarray(value)
        if value.shape[:2] != (H, W):
            raise CatalogError(f"parameter {name!r} has shape {value.shape}, expected leading ({H}, {W})")
        write_param_tile(group, name, slice(0, H), slice(0, W), value)
    if asset.n_components:
        if asset.coeffs is None:
            raise CatalogError(f"the asset has {asset.n_components} components but no coefficients")
        q = (
            asset.coeffs.q
            if isinstance(asset.coeffs, QuantizedPlanes)
            else np.asarray(asset.coeffs, np.float32)
        )
        if q.shape != (H, W, asset.n_components):
            raise CatalogError(f"coefficients have shape {q.shape}, expected {(H, W, asset.n_components)}")
        group["coeffs"][...] = q


def version_label(path: str | Path, attrs: dict) -> integrity.StoreLabel:
    """How damage in the version folder ``assets/<id>/v<N>.zarr`` is named and repaired."""
    path = Path(path)
    asset_id = str(attrs.get("asset_id") or path.parent.name)
    stem = path.name[: -len(".zarr")] if path.name.endswith(".zarr") else path.name
    version = int(stem[1:]) if stem[:1] == "v" and stem[1:].isdigit() else None
    what = f"asset {asset_id} " + (f"v{version}" if version is not None else path.name)
    return integrity.StoreLabel(
        what=what,
        repair=(
            f"nothing is served from it: re-run `workflow run` to publish a new version of {asset_id} "
            "from its capture (or restore the folder from a backup)"
        ),
        extra={"asset_id": asset_id, "version": version},
    )


class VersionReader:
    """A sealed version folder opened for reading: every array read is checked chunk by chunk.

    ``attrs`` are the group attrs; :meth:`array` gives a :class:`catalog.integrity.CheckedArray`
    that raises :class:`catalog.integrity.DamagedError` (naming the asset, version, array and
    chunk) instead of returning data from a damaged, truncated or missing chunk. Readers that go
    window by window use ``reader.array("params/kd")[rows, cols]``.
    """

    def __init__(self, path: Path, group, attrs: dict):
        self.path = path
        self.group = group
        self.attrs = attrs
        self.label = version_label(path, attrs)
        self.checksummed = bool(attrs.get(integrity.INTEGRITY_ATTR))

    def array(self, name: str) -> integrity.CheckedArray:
        return integrity.checked(self.group, self.path, name, self.label)

    def __contains__(self, name: str) -> bool:
        return name in self.group

    def param_names(self) -> list[str]:
        """The parameter maps, in creation order."""
        return list(self.attrs["params"])


class LazyMap:
    """A stored per-pixel map read window by window, as :func:`load_asset` would give it.

    ``lazy[rows, cols]`` (slices, integers, or the index arrays of ``np.ix_``) reads only the
    chunks that window touches and returns a numpy array converted as :func:`as_loaded` converts
    the whole map (floats as float32, ``normal`` renormalised), so a renderer sees the same numbers
    from an opened asset as from a loaded one. ``np.asarray(lazy)`` reads everything: consumers that
    must stay in bounded memory index windows instead.

    A renderer asks for many small blocks of rows inside one band of chunks (``paintlight.render``
    works by blocks of about 65,000 pixels); decompressing the band's chunks again for every block
    would cost tens of times the data. So a row-slice request reads the whole band of chunk rows
    it falls in (full width, ``band`` rows of chunks at least) and keeps the last band: memory is
    one band of the map, ``band_rows x W x trailing`` values.

    Parameters
    ----------
    array : zarr.Array
        The stored map ``(H, W, *trailing)``.
    name : str
        The map's name (``normal`` is renormalised on read).
    raw : bool
        Return the stored values as they are (quantised residual coefficients).
    """

    def __init__(self, array, name: str, *, raw: bool = False):
        self.array = array
        self.name = name
        self.raw = raw
        self.shape = tuple(int(s) for s in array.shape)
        stored = np.dtype(array.dtype)
        self.dtype = stored if raw or stored.kind != "f" else np.dtype(np.float32)
        self.ndim = len(self.shape)
        self.chunks = tuple(int(c) for c in (getattr(array, "shards", None) or array.chunks))
        self._band: tuple[int, int, np.ndarray] | None = None  # (r0, r1, converted rows r0:r1)

    def __len__(self) -> int:
        return self.shape[0]

    def _convert(self, values: np.ndarray) -> np.ndarray:
        return np.asarray(values) if self.raw else as_loaded({self.name: values})[self.name]

    def __getitem__(self, key) -> np.ndarray:
        if not isinstance(key, tuple):
            key = (key,)
        if any(isinstance(k, np.ndarray | list) for k in key):
            # orthogonal (np.ix_-style) selection: zarr reads the bounding chunks once
            flat = [np.asarray(k).reshape(-1) if isinstance(k, np.ndarray | list) else k for k in key]
            box, local = [], []
            for k in flat:
                if isinstance(k, np.ndarray) and k.size:
                    box.append(slice(int(k.min()), int(k.max()) + 1))
                    local.append(k - int(k.min()))
                else:
                    box.append(k)
                    local.append(slice(None) if isinstance(k, slice) else k)
            block = self.array[tuple(box)]
            arrays = [i for i, k in enumerate(local) if isinstance(k, np.ndarray)]
            if len(arrays) > 1:
                sel = tuple(np.ix_(*[local[i] for i in arrays]))
                idx = list(local)
                for j, i in enumerate(arrays):
                    idx[i] = sel[j]
                return self._convert(block[tuple(idx)])
            return self._convert(block[tuple(local)])
        rows = key[0]
        if isinstance(rows, int | np.integer) and self.ndim >= 2:
            rows = slice(int(rows) % self.shape[0], int(rows) % self.shape[0] + 1)
            return self[(rows, *key[1:])][0]
        if isinstance(rows, slice) and rows.step in (None, 1) and self.ndim >= 2:
            a, b, _ = rows.indices(self.shape[0])
            b = max(a, b)
            band = self._rows(a, b)
            return band[(slice(a - self._band[0], b - self._band[0]), *key[1:])]
        return self._convert(self.array[key])

    def _rows(self, a: int, b: int) -> np.ndarray:
        # the cached band if it holds rows a:b, else the aligned band of chunk rows around them
        if self._band is not None and self._band[0] <= a and b <= self._band[1]:
            return self._band[2]
        T = self.chunks[0]
        r0 = (a // T) * T
        r1 = min(self.shape[0], max(-(-b // T) * T, r0 + T))
        self._band = None  # drop the old band before reading the new one
        self._band = (r0, r1, self._convert(self.array[r0:r1]))
        return self._band[2]

    def __array__(self, dtype=None, copy=None):
        out = self[...]
        return out if dtype is None else out.astype(dtype)


def _open_sealed(path: Path, expect_uuid: str | None):
    path = Path(path)
    if not path.is_dir():
        raise CatalogError("asset version data is missing", path=str(path))
    group = _open_group(path, "r")
    attrs = dict(group.attrs)
    if not attrs.get("complete"):
        raise CatalogError("asset version data is incomplete (never sealed)", path=str(path))
    if int(attrs.get("schema_version", 0)) > ASSET_SCHEMA_VERSION:
        raise CatalogError(
            f"asset schema {attrs.get('schema_version')} is newer than this paintlight "
            f"({ASSET_SCHEMA_VERSION})",
            path=str(path),
        )
    if expect_uuid is not None and attrs.get("uuid") != expect_uuid:
        raise CatalogError(
            "asset version data does not match the catalog record (uuid differs): not serving it",
            path=str(path),
        )
    return group, attrs


def open_version(path: str | Path, expect_uuid: str | None = None) -> VersionReader:
    """Open a sealed version group for checked reading (see :class:`VersionReader`).

    Raises
    ------
    CatalogError
        The folder is missing, not sealed (``complete``), of a newer asset schema, or not the
        folder the catalog registered (``uuid`` mismatch).
    """
    group, attrs = _open_sealed(path, expect_uuid)
    return VersionReader(Path(path), group, attrs)


def _asset_from_reader(reader: VersionReader, *, lazy: bool) -> Asset:
    # every array read goes through the checked reader: nothing is returned from a damaged chunk
    attrs = reader.attrs
    names = reader.param_names()  # creation order
    if lazy:
        params = {name: LazyMap(reader.array(f"params/{name}"), name) for name in names}
    else:
        params = as_loaded({name: reader.array(f"params/{name}")[...] for name in names})
    M = int(attrs["n_components"])
    coeffs = None
    basis = None
    if M:
        basis = reader.array("residual_basis")[...].astype(np.float32)
        stored = reader.array("coeffs")
        if np.dtype(stored.dtype).kind == "u":
            q = LazyMap(stored, "coeffs", raw=True) if lazy else stored[...]
            coeffs = QuantizedPlanes(
                q=q, scale=reader.array("coeff_scale")[...], bias=reader.array("coeff_bias")[...]
            )
        else:
            coeffs = LazyMap(stored, "coeffs") if lazy else stored[...].astype(np.float32)
    mean = reader.array("residual_mean")[...].astype(np.float32) if "residual_mean" in reader else None
    light_model = attrs.get("light_model")
    light_mean = light_comps = None
    if light_model is not None:
        light_mean = reader.array("light_mean")[...].astype(np.float32)
        light_comps = reader.array("light_components")[...].astype(np.float32)

    def _opt_array(v):
        return None if v is None else np.asarray(v, dtype=np.float32)

    return Asset(
        model=attrs["model"],
        params=params,
        light_dirs=np.asarray(attrs["light_dirs"], dtype=np.float32),
        light_kind=attrs.get("light_kind", "directions"),
        light_positions_mm=_opt_array(attrs.get("light_positions_mm")),
        rig=attrs.get("rig", "dome"),
        width_mm=attrs.get("width_mm"),
        height_mm=attrs.get("height_mm"),
        camera_mm=_opt_array(attrs.get("camera_mm")),
        colorspace=attrs.get("colorspace", "srgb"),
        residual_mean=mean,
        residual_basis=basis,
        coeffs=coeffs,
        metadata=dict(attrs.get("metadata") or {}),
        light_model=light_model,
        light_mean=light_mean,
        light_components=light_comps,
    )


def load_asset(path: str | Path, expect_uuid: str | None = None) -> Asset:
    """Read a sealed version group into an in-memory :class:`paintlight.asset.Asset`.

    Float maps come back as float32 (``normal`` renormalised to unit length: it was rounded to
    float16); quantised coefficients as :class:`~paintlight.asset.QuantizedPlanes`. Every chunk is
    checked (:func:`open_version`). The whole version is read: for large paintings use
    :func:`open_asset`.

    Raises
    ------
    CatalogError
        As :func:`open_version`.
    catalog.integrity.DamagedError
        A chunk is damaged, truncated or missing.
    """
    return _asset_from_reader(open_version(path, expect_uuid), lazy=False)


def open_asset(path: str | Path, expect_uuid: str | None = None) -> Asset:
    """Open a sealed version for windowed reading: per-pixel maps stay on disk.

    The per-pixel maps (``params``, and the ``q`` planes of quantised coefficients) are
    :class:`LazyMap` objects that read only the window they are indexed with; the small
    per-painting fields (lights, residual mean and basis, scales) are read into memory. Indexed
    by a window, the asset gives exactly the values :func:`load_asset` gives, so
    ``paintlight.render.relight(open_asset(p), light, rows=..., cols=...)`` equals the render of
    the loaded asset on that window, while memory is bounded by the window, not the painting.

    Raises
    ------
    CatalogError
        As :func:`load_asset`.
    """
    return _asset_from_reader(open_version(path, expect_uuid), lazy=True)


def read_attrs(path: str | Path) -> dict:
    """The attrs of a version group (read only)."""
    return dict(_open_group(Path(path), "r").attrs)


def _fsync_file(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_quietly(path: Path) -> None:
    """:func:`_fsync_file`, an OSError ignored: a folder not every platform lets one fsync, or a
    file :func:`flush_early` was given that has gone since."""
    with contextlib.suppress(OSError):
        _fsync_file(path)


#: a folder's fsync makes its entries (file names, renames) durable, where the platform allows it
_fsync_dir = _fsync_quietly


#: threads that fsync a version's files: a flush mostly waits for the disk, and concurrent ones
#: share its journal commits (300 fresh 200 kB files: 0.10 s one at a time, 0.05 s in 8 threads)
FSYNC_THREADS = 8


def fsync_tree(path: str | Path) -> None:
    """fsync every file and folder under ``path`` (every file first, then the folders bottom-up)."""
    from concurrent.futures import ThreadPoolExecutor

    files, folders = [], []
    for root, _dirs, names in os.walk(path, topdown=False):
        files.extend(Path(root) / f for f in names)
        folders.append(Path(root))
    with ThreadPoolExecutor(max_workers=FSYNC_THREADS, thread_name_prefix="fsync") as pool:
        list(pool.map(_fsync_file, files))  # list(): re-raises the first error here
    for folder in folders:
        _fsync_dir(folder)


def discard(path: str | Path) -> None:
    """Remove a staging folder (never called on a published version)."""
    shutil.rmtree(path, ignore_errors=True)
