"""The batch pipeline behind ``workflow run``: tiles -> kernel -> PCA reduction -> projection -> catalog.

The pipeline is data plus pure stage functions (STYLE.md, item 4): a :class:`TileJob` holds,
by value and by absolute path, everything a tile needs; :func:`fit_tile`, :func:`merge_partials`
and :func:`project_tile` are plain module-level functions of it. Two executors run those same
functions: :class:`SerialExecutor` (a loop: the oracle) and :class:`DaskExecutor`
(``distributed`` futures, a fixed merge tree on the cluster). Both merge the per-tile partial
states in the same fixed pairwise order (:func:`workflow.tiles.reduction_tree`), so the two agree
to float rounding of the BLAS calls (bit for bit in practice).

Stages, per capture
-------------------
1. **fit** (per tile): read the raw tile from the capture zarr; scale by the capture's saturation
   level, linearise (``paintlight.color.decode``); flag saturated samples (raw >= saturation);
   per-pixel light (and view) directions from light positions (paper eq. 1); ``model.fit``; round
   the parameters to the catalog's storage dtypes and compute the residual against *those* (what the
   renderer will see); write parameters and residual (``float16`` by default) into the run's work
   zarr; persist the tile's partial state (PCA sums, pixel sample, counts) as ``.npz`` and then a
   ``.done`` marker. Returns a :class:`TilePartial`.
2. **reduce**: merge the partials pairwise (:class:`paintlight.residual.PCAState` and
   :class:`paintlight.residual.PixelSample` merge exactly, in any order).
3. **finalize** (client, small): residual basis; number of components (``--components K`` or the
   smallest count meeting ``--target-rms`` on the pixel sample); quantisation scale and bias from
   coefficient bounds that the PCA sums carry (``paintlight.quantize.scale_bias_from_bounds``), so
   no extra pass over the painting is needed and no coefficient is clamped.
4. **project** (per tile): residual tile -> coefficients -> 8/16-bit planes, and the parameter tile,
   written into the catalog's staging version (one tile = one zarr chunk: workers never share one).
5. **publish**: ``Catalog.publish`` seals the version and makes it visible in one transaction.

Incremental and resumable
-------------------------
A capture is skipped when the catalog already has a version with its (capture revision, settings
hash). Otherwise the run works in ``$PAINTLIGHT_HOME/work/<id>/<run-key>/`` with
``run-key = hash(capture revision, settings hash, tile size, package version)``. A tile whose
``.done`` marker exists is not fitted again: its partial state is read back from its ``.npz``
(markers are written last, and every file is written under a temporary name then renamed, so a
killed run never leaves a marker for a half-written tile). A lock file (``flock``, released by the
kernel when a process dies, even by ``kill -9``) keeps two runs out of one work area. Staging
versions made by a dead run are discarded (their paths are recorded in ``run.json``); the work area
is removed after a successful publish.

Metrics
-------
``fit_rms`` is the RMS in grey levels (docs/architecture.md, "Metrics") of the *asset as stored*
(model + residual mean + kept components, dequantised) against the photographs, at the captured
lights, measured on a uniform sample of up to ``sample_size`` pixels (the whole image when it is
smaller; the standard error of the estimate is about ``rms / sqrt(2 N K C)``). ``model_rms`` is
the same for the reflectance model alone.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import io
import json
import os
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from catalog.store import as_loaded, as_stored, storage_dtype
from paintlight.errors import InputError
from workflow.lightstages import LightProjection, encode_tile, finalize_light, light_meta, observe_tile
from workflow.tiles import Tile, TreeAccumulator, reduction_tree, tile_grid

#: bump when the work-area layout or the stage semantics change (part of the run key)
PIPELINE_SCHEMA = 1
#: work-area subfolder of ``$PAINTLIGHT_HOME``
WORK_DIR = "work"
MODELS = ("auto", "lightpca", "rbf", "ptm", "hsh2", "hsh3", "paper", "diffuse")
#: the paper model's cap on a lobe's peak, relative to the pixel's brightest photograph
PEAK_MARGIN = 1.25
#: ``--max-bytes-per-pixel`` default: the budget ``auto`` chooses within
DEFAULT_MAX_BYTES = 16.0


# ------------------------------------------------------------------------------------------ settings


@dataclass(frozen=True)
class Settings:
    """What a run fits with. Everything but ``tile`` is part of the settings hash.

    Attributes
    ----------
    model : str
        ``--model``: one of :data:`MODELS`. ``auto`` (the default), ``lightpca``, ``rbf``, ``ptm``,
        ``hsh2`` and ``hsh3`` are light-basis representations (``workflow.lightstages``); ``paper``
        and ``diffuse`` the paper's reflectance model plus residual PCA.
    components : int or None
        ``--components K``: light-basis family: exactly K planes (``lightpca``/``auto``/``rbf``);
        paper family: exactly K residual components (capped at what the basis has).
    target_rms : float or None
        ``--target-rms X``: light-basis family: the fewest bytes whose *held-out* validation RMS
        (grey levels) is at most X; paper family: the fewest components whose asset RMS on the
        training lights is at most X (default ``paintlight.residual.DEFAULT_TARGET_RMS``).
    max_bytes_per_pixel : float
        ``--max-bytes-per-pixel B``: the budget ``auto`` and ``lightpca`` choose within.
    max_components : int
        Cap for the target rule.
    coeff_bits : {8, 16}
        Coefficient plane precision.
    residual_dtype : {"float16", "float32"}
        Precision of the residual tiles kept in the work area between the two passes. The PCA sums
        are taken over exactly these stored values, so both passes see the same residual.
    sample_size : int
        Pixels in the uniform sample used for the component choice, quantisation range and metrics.
    tile : int or None
        Tile edge in pixels; ``None`` uses the capture's own chunk size. Not in the settings hash:
        the asset does not depend on it (beyond float rounding in the PCA sums).
    """

    model: str = "auto"
    components: int | None = None
    target_rms: float | None = None
    max_bytes_per_pixel: float = DEFAULT_MAX_BYTES
    max_components: int = 16
    coeff_bits: int = 8
    residual_dtype: str = "float16"
    sample_size: int = 20000
    tile: int | None = None

    def __post_init__(self):
        if self.model not in MODELS:
            raise InputError(f"unknown model {self.model!r}; choose one of {', '.join(MODELS)}")
        if self.components is not None and self.target_rms is not None:
            raise InputError("give --components or --target-rms, not both")
        if self.components is not None and not (isinstance(self.components, int) and self.components >= 0):
            raise InputError(f"--components must be a whole number >= 0, got {self.components!r}")
        if self.target_rms is not None and not (np.isfinite(self.target_rms) and self.target_rms >= 0):
            raise InputError(f"--target-rms must be a number of grey levels >= 0, got {self.target_rms!r}")
        if not (np.isfinite(self.max_bytes_per_pixel) and self.max_bytes_per_pixel >= 1):
            raise InputError(f"--max-bytes-per-pixel must be a number >= 1, got {self.max_bytes_per_pixel!r}")
        if self.coeff_bits not in (8, 16):
            raise InputError(f"coefficient bits must be 8 or 16, got {self.coeff_bits!r}")
        if self.residual_dtype not in ("float16", "float32"):
            raise InputError(f"residual dtype must be float16 or float32, got {self.residual_dtype!r}")
        if self.tile is not None and not (isinstance(self.tile, int) and 8 <= self.tile <= 8192):
            raise InputError(f"--tile must be a whole number of pixels in 8..8192, got {self.tile!r}")
        if not (isinstance(self.sample_size, int) and self.sample_size >= 1):
            raise InputError(f"sample size must be >= 1, got {self.sample_size!r}")

    @property
    def light_family(self) -> bool:
        """True for the light-basis representations (``workflow.lightstages``)."""
        from workflow.lightstages import is_light_model

        return is_light_model(self.model)

    def effective_target(self) -> float | None:
        if self.components is not None:
            return None
        if self.light_family:
            return None if self.target_rms is None else float(self.target_rms)
        if self.target_rms is not None:
            return float(self.target_rms)
        from paintlight.residual import DEFAULT_TARGET_RMS

        return float(DEFAULT_TARGET_RMS)

    def record(self) -> dict:
        """The settings as stored in the catalog record (and hashed)."""
        return {
            "model": self.model,
            "components": self.components,
            "target_rms": self.effective_target(),
            "max_bytes_per_pixel": float(self.max_bytes_per_pixel),
            "max_components": self.max_components,
            "coeff_bits": self.coeff_bits,
            "residual_dtype": self.residual_dtype,
            "sample_size": self.sample_size,
            "pipeline_schema": PIPELINE_SCHEMA,
        }

    def hash(self) -> str:
        from catalog.api import settings_hash

        return settings_hash(self.record())


# ------------------------------------------------------------------------------------ the capture


@dataclass(frozen=True)
class CaptureInfo:
    """What the stages need to know about one ingested capture: plain values and an absolute path."""

    id: str
    url: str
    revision: str
    height: int
    width: int
    n_lights: int
    channels: int
    dtype: str
    saturation: float
    colorspace: str
    light_kind: str
    lights: tuple
    width_mm: float | None
    height_mm: float | None
    camera_mm: tuple | None
    tile: int
    inputs: dict = field(default_factory=dict, compare=False)
    metadata: dict = field(default_factory=dict, compare=False)
    # sphere calibration (workflow/calibrate.py): where the lights came from, and circles
    # (x, y, r pixels) over the spheres, whose pixels stay out of the residual basis and metrics
    lights_source: str = "lp"
    mask: tuple = ()

    @classmethod
    def open(cls, path: str | Path) -> CaptureInfo:
        """Read a capture store's attrs (``workflow.capture.open_capture``: complete stores only)."""
        from workflow.capture import open_capture

        path = Path(path).resolve()
        store = open_capture(path)
        a = store.attrs
        if tuple(store.images.shape) != (a["height"], a["width"], len(a["lights"]), a["channels"]):
            raise InputError(
                f"capture store images have shape {tuple(store.images.shape)}, but its attrs say "
                f"{a['height']} x {a['width']} pixels, {len(a['lights'])} lights, {a['channels']} channels; "
                "re-ingest it",
                path=str(path),
            )
        cam = a.get("camera_mm")
        return cls(
            id=str(a["id"]),
            url=str(path),
            revision=str(a["revision"]),
            height=int(a["height"]),
            width=int(a["width"]),
            n_lights=len(a["lights"]),
            channels=int(a["channels"]),
            dtype=str(a["dtype"]),
            saturation=float(a["saturation"]),
            colorspace=str(a["colorspace"]),
            light_kind=str(a["light_kind"]),
            lights=tuple(tuple(float(v) for v in row) for row in a["lights"]),
            width_mm=None if a.get("width_mm") is None else float(a["width_mm"]),
            height_mm=None if a.get("height_mm") is None else float(a["height_mm"]),
            camera_mm=None if cam is None else tuple(float(v) for v in cam),
            tile=int(a["tile"]),
            inputs=dict(a.get("inputs") or {}),
            metadata=dict(a.get("metadata") or {}),
            lights_source=str(a.get("lights_source") or "lp"),
            mask=tuple(tuple(float(v) for v in c) for c in (a.get("mask") or {}).get("circles", [])),
        )

    @property
    def n_pixels(self) -> int:
        return self.height * self.width

    def nominal_dirs(self) -> np.ndarray:
        """Unit light directions (K, 3) from the painting's centre (what the asset is indexed by)."""
        from paintlight.geometry import light_directions

        return light_directions(np.asarray(self.lights), self.light_kind)


# ------------------------------------------------------------------------------------ the plan


@dataclass(frozen=True)
class TileJob:
    """Everything a tile stage needs, by value and by absolute path (picklable, no open handles).

    Workers may run in any working directory on any machine that sees these paths: nothing here is
    relative.
    """

    capture: CaptureInfo
    settings: Settings
    tile_size: int
    work_url: str
    param_shapes: dict
    param_dtypes: dict
    sample_stride: int

    @property
    def work_zarr(self) -> str:
        return os.path.join(self.work_url, "work.zarr")

    @property
    def tiles_dir(self) -> str:
        return os.path.join(self.work_url, "tiles")


@dataclass(frozen=True)
class Projection:
    """What the projection pass needs beyond the job: the basis, k, the plane mapping, the staging path."""

    basis: object  # paintlight.residual.ResidualBasis truncated to k components
    k: int
    bits: int
    scale: np.ndarray | None
    bias: np.ndarray | None
    staging_url: str


@dataclass(frozen=True)
class CapturePlan:
    """One capture's run, as data: the job, its tiles, its keys."""

    job: TileJob
    tiles: tuple[Tile, ...]
    run_key: str
    settings_hash: str

    @property
    def capture(self) -> CaptureInfo:
        return self.job.capture


def run_key(capture: CaptureInfo, settings: Settings, tile_size: int) -> str:
    """``hash(capture revision, settings hash, tile size, package version, pipeline schema)``."""
    import paintlight

    text = json.dumps(
        [capture.revision, settings.hash(), int(tile_size), paintlight.__version__, PIPELINE_SCHEMA]
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def sample_stride(n_pixels: int, sample_size: int) -> int:
    """Offer only every s-th pixel (global index) to the sample: about 4 x ``sample_size`` candidates.

    The sample is then a uniform random subset of a systematic subset of the painting, and each
    tile carries a few hundred rows instead of up to ``sample_size`` of them.
    """
    return max(1, int(n_pixels) // (4 * int(sample_size)))


# ------------------------------------------------------------------------------------ stage results


@dataclass(frozen=True, eq=False)
class TilePartial:
    """A fit-stage result: PCA sums, pixel sample and counts of one tile or of merged tiles."""

    pca: object  # paintlight.residual.PCAState
    sample: object  # paintlight.residual.PixelSample
    n_tiles: int = 1
    n_fitted: int = 0
    n_reused: int = 0
    n_pixels: int = 0
    n_converged: int = 0
    n_saturated: int = 0
    n_shadowed: int = 0
    kernel_seconds: float = 0.0
    tile_seconds: float = 0.0


_COUNTS = ("n_tiles", "n_fitted", "n_reused", "n_pixels", "n_converged", "n_saturated", "n_shadowed")
_SECONDS = ("kernel_seconds", "tile_seconds")


def merge_partials(a: TilePartial, b: TilePartial) -> TilePartial:
    """Merge two partials (the reduction's one operation: exact, order-independent up to rounding)."""
    kw = {k: getattr(a, k) + getattr(b, k) for k in _COUNTS + _SECONDS}
    return TilePartial(pca=a.pca.merge(b.pca), sample=a.sample.merge(b.sample), **kw)


@dataclass(frozen=True)
class ProjectPartial:
    """A project-stage result: counts, summed."""

    n_tiles: int = 1
    n_pixels: int = 0
    seconds: float = 0.0


def merge_project(a: ProjectPartial, b: ProjectPartial) -> ProjectPartial:
    return ProjectPartial(a.n_tiles + b.n_tiles, a.n_pixels + b.n_pixels, a.seconds + b.seconds)


# ------------------------------------------------------------------------------------ tile helpers


def _atomic_write(path: str, data: bytes) -> None:
    # temporary name + rename: a reader (or a resumed run) sees the whole file or none of it. No
    # fsync: this protects against the death of a process (kill -9, a lost worker), where the page
    # cache survives; the zarr chunks it vouches for are not fsynced either.
    tmp = f"{path}.{uuid.uuid4().hex[:8]}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


_LUTS: dict = {}


def _decode_lut(dtype: np.dtype, saturation: float, colorspace: str) -> np.ndarray:
    """``decode(min(v / saturation, 1))`` for every value ``v`` of an 8- or 16-bit dtype (cached).

    Decoding by table costs one gather per sample instead of a power per sample (the sRGB curve
    was a fifth of a tile's time outside the kernel).
    """
    from paintlight.color import decode

    key = (np.dtype(dtype).str, float(saturation), colorspace)
    if key not in _LUTS:
        levels = np.arange(np.iinfo(dtype).max + 1, dtype=np.float32)
        _LUTS[key] = decode(np.clip(levels / np.float32(saturation), 0.0, 1.0), colorspace).astype(np.float32)
    return _LUTS[key]


def decode_raw(raw: np.ndarray, saturation: float, colorspace: str) -> tuple[np.ndarray, np.ndarray]:
    """The one raw-to-linear rule: file values -> linear float32 (1.0 = clip level), saturated mask.

    Parameters
    ----------
    raw : ndarray, any shape
        Values as stored in the files (uint8, uint16 or float).
    saturation : float
        The capture's clip level in raw units.
    colorspace : str
        The files' encoding (``paintlight.color.decode``).

    Notes
    -----
    ``values = decode(clip(raw / saturation, 0, 1), colorspace)`` (by table for 8- and 16-bit
    data); a sample is saturated where ``raw >= saturation`` (the sensor clipped: censored in the
    fit). Negative float values clip to 0.
    """
    from paintlight.color import decode

    raw = np.asarray(raw)
    saturated = raw >= saturation
    if raw.dtype in (np.uint8, np.uint16):
        return _decode_lut(raw.dtype, saturation, colorspace)[raw], saturated
    values = np.clip(raw.astype(np.float32) / np.float32(saturation), 0.0, 1.0)
    return decode(values, colorspace).astype(np.float32, copy=False), saturated


def read_tile(capture: CaptureInfo, tile: Tile) -> tuple[np.ndarray, np.ndarray]:
    """Linear stack ``(P, K, C)`` float32 (1.0 = clip level) and saturated mask ``(P, K, C)`` of a tile.

    The raw values are converted by :func:`decode_raw`.
    """
    from workflow.capture import open_capture

    # the checked reader: a damaged or missing chunk is an error naming it, never fitted pixels
    rows, cols = tile.slices
    raw = open_capture(capture.url).read_tile(rows, cols)
    h, w = tile.shape
    raw = raw.reshape(h * w, capture.n_lights, capture.channels)
    return decode_raw(raw, capture.saturation, capture.colorspace)


def tile_unmasked(capture: CaptureInfo, tile: Tile) -> np.ndarray | None:
    """``(P,)`` bool, False on the capture's masked circles (the calibration spheres); None if none."""
    if not capture.mask:
        return None
    rows, cols = tile.slices
    yy = np.arange(rows.start, rows.stop, dtype=np.float64)[:, None]
    xx = np.arange(cols.start, cols.stop, dtype=np.float64)[None, :]
    keep = np.ones((yy.size, xx.size), bool)
    for x, y, r in capture.mask:
        keep &= (xx - x) ** 2 + (yy - y) ** 2 > r * r
    return keep.ravel()


def tile_geometry(capture: CaptureInfo, tile: Tile):
    """Light directions ``(K, 3)`` or ``(P, K, 3)`` and view directions (None, ``(3,)`` or ``(P, 3)``)."""
    from paintlight import geometry

    lights = np.asarray(capture.lights, dtype=np.float64)
    need_xy = capture.light_kind == "positions" or (
        capture.camera_mm is not None and capture.width_mm is not None and capture.height_mm is not None
    )
    xy = None
    if need_xy:
        if capture.width_mm is None or capture.height_mm is None:
            raise InputError("lights given as positions need width_mm and height_mm", path=capture.url)
        rows, cols = tile.slices
        xy = geometry.pixel_positions_mm(
            range(rows.start, rows.stop), range(cols.start, cols.stop),
            capture.height, capture.width, capture.width_mm, capture.height_mm,
        )
    per_pixel = xy if capture.light_kind == "positions" else None
    L = geometry.light_directions(lights, capture.light_kind, per_pixel)
    V = None
    if capture.camera_mm is not None:
        V = geometry.view_directions(np.asarray(capture.camera_mm), xy)
    return L, V


def get_model(name: str, capture: CaptureInfo):
    """The reflectance model for a capture (``paintlight.models.get_model``).

    The paper family is told the capture's rig (arc or dome, from the nominal light directions):
    left to itself it would decide per tile, from that tile's mean per-pixel directions, and two
    tiles of one painting could be fitted with different orientation models. ``paper`` is the
    paper's model with the lobe where it pays (per-pixel BIC, ``PaperModel(mode="auto")``) and its
    peak capped at 1.25 x the brightest photograph of the pixel, so that no light between the
    captured ones makes a pixel flare brighter than every photograph of it.
    """
    from paintlight.geometry import rig_kind
    from paintlight.models import get_model as _get

    rig = rig_kind(capture.nominal_dirs())
    if name == "paper":
        return _get("auto", rig=rig, peak_margin=PEAK_MARGIN)
    if name == "diffuse":
        return _get("diffuse", rig=rig)
    return _get(name)


def _marker_paths(job: TileJob, tile: Tile) -> tuple[str, str]:
    base = os.path.join(job.tiles_dir, tile.key)
    return base + ".npz", base + ".done"


def _prefixed(prefix: str, arrays: dict) -> dict[str, np.ndarray]:
    return {prefix + k: v for k, v in arrays.items()}


def _unprefixed(prefix: str, z) -> dict[str, np.ndarray]:
    return {k[len(prefix):]: z[k] for k in z.files if k.startswith(prefix)}


def _save_partial(job: TileJob, tile: Tile, part: TilePartial) -> None:
    npz, done = _marker_paths(job, tile)
    arrays = {
        **_prefixed("pca.", part.pca.to_arrays()),
        **_prefixed("sample.", part.sample.to_arrays()),
        "counts": np.array([getattr(part, k) for k in _COUNTS], dtype=np.int64),
        "seconds": np.array([getattr(part, k) for k in _SECONDS], dtype=np.float64),
    }
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write(npz, buf.getvalue())
    # the marker last: it says "params, residual and partial state of this tile are all on disk"
    _atomic_write(done, json.dumps({"tile": tile.key, "pixels": tile.n_pixels}).encode())


def _load_partial(job: TileJob, tile: Tile) -> TilePartial | None:
    """The stored partial of a finished tile, or None (no marker, or unreadable: fit it again)."""
    from paintlight.residual import PCAState, PixelSample

    npz, done = _marker_paths(job, tile)
    if not (os.path.exists(done) and os.path.exists(npz)):
        return None
    try:
        with np.load(npz, allow_pickle=False) as z:
            pca = PCAState.from_arrays(_unprefixed("pca.", z))
            sample = PixelSample.from_arrays(_unprefixed("sample.", z))
            counts = dict(zip(_COUNTS, (int(v) for v in z["counts"]), strict=True))
            seconds = dict(zip(_SECONDS, (float(v) for v in z["seconds"]), strict=True))
    except (OSError, ValueError, KeyError, TypeError):
        # written by another version of the code: refitting the tile is always safe
        return None
    counts.update(n_fitted=0, n_reused=1)
    return TilePartial(pca=pca, sample=sample, **counts, **seconds)


# ------------------------------------------------------------------------------------ stage functions


def tile_statistics(job: TileJob, tile: Tile, X: np.ndarray, **sample_arrays: np.ndarray):
    """The tile's contribution to the painting's PCA state and its pixel sample.

    ``X`` ``(P, F)`` is accumulated into a :class:`paintlight.residual.PCAState`; the pixels on the
    sampling grid (global index divisible by ``job.sample_stride``) are offered to the
    :class:`paintlight.residual.PixelSample` with ``sample_arrays`` (leading axis P). Pixels of a
    calibration sphere stay out of both (they are fitted and encoded like any others): a mirror's
    highlight is not the painting.
    """
    from paintlight.residual import PCAState, PixelSample

    cap = job.capture
    h, w = tile.shape
    unmasked = tile_unmasked(cap, tile)
    pca = PCAState.empty(X.shape[1]).update(X if unmasked is None else X[unmasked])
    # global pixel indices of the tile, row-major over the whole image
    gi = ((tile.r0 + np.arange(h))[:, None] * cap.width + (tile.c0 + np.arange(w))[None, :]).ravel()
    on_grid = gi % job.sample_stride == 0
    pick = np.nonzero(on_grid if unmasked is None else on_grid & unmasked)[0]
    sample = PixelSample.empty(job.settings.sample_size, seed=0).update(
        gi[pick], **{k: v[pick] for k, v in sample_arrays.items()})
    return pca, sample


def fit_tile(job: TileJob, tile: Tile) -> TilePartial:
    """Stage 1 for one tile (pure function of its inputs; idempotent; silent).

    Returns the stored partial if the tile's ``.done`` marker exists (a resumed run, or a task
    that Dask re-runs after losing a worker), otherwise fits the tile and writes its outputs.

    Notes
    -----
    Residual: ``r = I - f(theta_stored)`` (``paintlight.fit.residuals``; 0 where censored),
    stored at ``job.settings.residual_dtype``; the PCA sums ``n, sum(x - a), sum (x - a)(x - a)^T``
    are over the stored values, ``x = r.reshape(P, K * C)``.
    """
    reused = _load_partial(job, tile)
    if reused is not None:
        return reused
    import zarr

    from paintlight.fit import residuals

    t0 = time.perf_counter()
    cap = job.capture
    h, w = tile.shape
    K, C = cap.n_lights, cap.channels
    stack, saturated = read_tile(cap, tile)
    L, V = tile_geometry(cap, tile)
    model = get_model(job.settings.model, cap)
    tk = time.perf_counter()
    fit = model.fit(stack, L, V=V, saturated=saturated)
    kernel_seconds = time.perf_counter() - tk
    # residuals against the parameters the renderer of the stored asset uses
    stored = {name: as_stored(name, v) for name, v in fit.params.items()}
    params = as_loaded(stored)
    res = residuals(model, params, stack, L, V, saturated)
    if job.settings.residual_dtype == "float16":
        # a wild prediction (a baseline model far outside its range) must not become inf in float16
        np.clip(res, -65000.0, 65000.0, out=res)
    res_stored = res.astype(job.settings.residual_dtype)

    work = zarr.open_group(store=job.work_zarr, mode="r+")
    rows, cols = tile.slices
    for name, v in stored.items():
        work[f"params/{name}"][rows, cols] = v.reshape(h, w, *v.shape[1:])
    work["residual"][rows, cols] = res_stored.reshape(h, w, K, C)

    X = res_stored.reshape(h * w, K * C).astype(np.float32)
    pca, sample = tile_statistics(job, tile, X, observed=stack, residual=X.reshape(-1, K, C))
    d = fit.diagnostics
    part = TilePartial(
        pca=pca,
        sample=sample,
        n_tiles=1,
        n_fitted=1,
        n_reused=0,
        n_pixels=h * w,
        n_converged=int(np.count_nonzero(d["converged"])) if "converged" in d else h * w,
        n_saturated=int(np.count_nonzero(saturated)),
        n_shadowed=int(np.sum(d["n_shadowed"], dtype=np.int64)) if "n_shadowed" in d else 0,
        kernel_seconds=kernel_seconds,
        tile_seconds=time.perf_counter() - t0,
    )
    _save_partial(job, tile, part)
    return part


def project_tile(job: TileJob, proj: Projection, tile: Tile) -> ProjectPartial:
    """Stage 4 for one tile: residual -> coefficient planes, and the parameters, into the staging version.

    Notes
    -----
    ``c = (x - mu) U_k^T`` (``paintlight.residual.project``), then ``q = clip(rint((c - bias) /
    scale), 0, 2^b - 1)`` (``paintlight.quantize.quantize``). Idempotent: re-running a tile
    rewrites the same chunks with the same bytes.
    """
    import zarr

    from catalog.store import open_staging, write_param_tile
    from paintlight.quantize import quantize
    from paintlight.residual import project

    t0 = time.perf_counter()
    h, w = tile.shape
    rows, cols = tile.slices
    work = zarr.open_group(store=job.work_zarr, mode="r")
    staging = open_staging(proj.staging_url)
    for name in job.param_shapes:
        write_param_tile(staging, name, rows, cols, work[f"params/{name}"][rows, cols])
    if proj.k:
        X = work["residual"][rows, cols].reshape(h * w, -1).astype(np.float32)
        coeffs = project(X, proj.basis, proj.k).reshape(h, w, proj.k)
        if proj.bits in (8, 16):
            q = quantize(coeffs, proj.bits, proj.scale, proj.bias).q
        else:
            q = coeffs
        staging["coeffs"][rows, cols] = q
    return ProjectPartial(1, h * w, time.perf_counter() - t0)


# ------------------------------------------------------------------------------------ executors


class SerialExecutor:
    """Runs the stages in this process, tile after tile: the oracle the Dask run must match.

    Partial results are merged as they arrive (:class:`workflow.tiles.TreeAccumulator`), in the
    same fixed tree as the Dask run, holding only O(log n) partials at a time.
    """

    name = "serial"
    n_workers = 1

    def map_reduce(self, stage: str, fn, const: tuple, items: list, merge, progress):
        """``merge``-reduce ``fn(*const, item)`` over ``items`` (fixed tree), reporting each item."""
        acc = TreeAccumulator(merge)
        total = len(items)
        progress(stage, 0, total)
        for i, item in enumerate(items):
            acc.push(fn(*const, item))
            progress(stage, i + 1, total)
        return acc.result()

    def describe(self) -> dict:
        return {"executor": "serial", "workers": 1}


class DaskExecutor:
    """Runs the stages as ``distributed`` futures on a cluster (local or remote).

    Each tile is one task (the unit of retry): a task lost with its worker is re-run by the
    scheduler, and the tile functions are idempotent (``.done`` markers), so a re-run costs a file
    read. ``retries`` re-runs a task that raised (e.g. a transient I/O error on shared storage).
    Merges run on the cluster in the same fixed tree as :class:`SerialExecutor`
    (:func:`workflow.tiles.reduction_tree`); the client only ever receives the final result.
    """

    name = "dask"

    def __init__(self, client, retries: int = 2):
        self.client = client
        self.retries = retries
        self._token = uuid.uuid4().hex[:8]
        self._calls = 0

    @property
    def n_workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1)["workers"])

    def map_reduce(self, stage: str, fn, const: tuple, items: list, merge, progress):
        """As :meth:`SerialExecutor.map_reduce`, on the cluster."""
        from distributed import as_completed

        self._calls += 1
        # unique keys per call: a key that already exists on the scheduler would return the old task
        prefix = f"{fn.__name__.replace('_', '-')}-{self._token}-{self._calls}"
        total = len(items)
        progress(stage, 0, total)
        futures = [
            self.client.submit(fn, *const, item, key=f"{prefix}-{i}", retries=self.retries, pure=False)
            for i, item in enumerate(items)
        ]
        slots = list(futures)
        for li, level in enumerate(reduction_tree(len(slots))):
            for a, b in level:
                slots[a] = self.client.submit(merge, slots[a], slots[b], key=f"{prefix}-merge-{li}-{a}",
                                              retries=self.retries, pure=False)
        final = slots[0]
        del slots
        done = 0
        for fut in as_completed(futures):
            if fut.status == "error":
                fut.result()  # raises the task's exception here
            done += 1
            progress(stage, done, total)
        # the client lets go of the tile results; the scheduler keeps (or recomputes) what the
        # pending merges still need
        del futures, fut
        return final.result()

    def describe(self) -> dict:
        import dask
        import distributed

        return {
            "executor": "dask",
            "workers": self.n_workers,
            "scheduler": self.client.scheduler.address,
            "dask": dask.__version__,
            "distributed": distributed.__version__,
        }


# ------------------------------------------------------------------------------------ the work area


class RunLock:
    """An exclusive, non-blocking ``flock`` on ``<work>/lock``; the kernel drops it when the holder dies."""

    def __init__(self, path: Path):
        self.path = path
        self._fd: int | None = None

    def acquire(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return False
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _is_locked(path: Path) -> bool:
    lock = RunLock(path)
    if lock.acquire():
        lock.release()
        return False
    return True


def _read_run_json(work: Path) -> dict:
    try:
        return json.loads((work / "run.json").read_text())
    except (OSError, ValueError):
        return {}


def _write_run_json(work: Path, data: dict) -> None:
    _atomic_write(str(work / "run.json"), json.dumps(data, indent=1).encode())


def _discard_stagings(catalog, paths) -> None:
    from catalog.store import discard

    root = catalog.staging_dir.resolve()
    for p in paths:
        p = Path(p)
        # only our own unpublished folders under the catalog's staging root
        if p.exists() and p.resolve().parent == root:
            discard(p)


def clean_dead_runs(home: Path, capture_id: str, keep: str, catalog) -> list[str]:
    """Remove work areas of this capture's other, dead runs (and their staging folders).

    A run is dead when nobody holds its lock. Returns the run keys removed.
    """
    base = home / WORK_DIR / capture_id
    removed = []
    if not base.is_dir():
        return removed
    for d in sorted(base.iterdir()):
        if d.name == keep or not d.is_dir() or _is_locked(d / "lock"):
            continue
        _discard_stagings(catalog, _read_run_json(d).get("stagings", []))
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d.name)
    return removed


def _probe_params(capture: CaptureInfo, settings: Settings) -> tuple[dict, dict]:
    """Parameter shapes and dtypes the model produces, from a fit of a 2 x 2 corner of the capture.

    The light-basis family has no per-pixel fit: its one map (``planes``) is sized at the choose stage.
    """
    if settings.light_family:
        return {}, {}
    h, w = min(2, capture.height), min(2, capture.width)
    corner = Tile(0, 0, 0, 0, h, 0, w)
    stack, sat = read_tile(capture, corner)
    L, V = tile_geometry(capture, corner)
    fit = get_model(settings.model, capture).fit(stack, L, V=V, saturated=sat)
    shapes = {k: tuple(int(s) for s in np.shape(v)[1:]) for k, v in fit.params.items()}
    dtypes = {k: np.asarray(v).dtype.str for k, v in fit.params.items()}
    return shapes, dtypes


def prepare_work(plan_args: dict, work: Path) -> None:
    """Create the work zarr (parameter and residual arrays, chunk = tile) unless a resumed run has it."""
    import zarr

    if (work / "work.zarr" / "zarr.json").exists() and (work / "run.json").exists():
        return
    cap, T = plan_args["capture"], plan_args["tile_size"]
    if plan_args["settings"].light_family:
        # nothing per pixel survives the observe stage: only the tile markers and partial states
        shutil.rmtree(work / "tiles", ignore_errors=True)
        (work / "tiles").mkdir(parents=True, exist_ok=True)
        zarr.create_group(store=str(work / "work.zarr"), overwrite=True)
        return
    H, W, K, C = cap.height, cap.width, cap.n_lights, cap.channels
    th, tw = min(T, H), min(T, W)
    # markers vouch for chunks of the work zarr: a new work zarr starts with none
    shutil.rmtree(work / "tiles", ignore_errors=True)
    (work / "tiles").mkdir(parents=True, exist_ok=True)
    g = zarr.create_group(store=str(work / "work.zarr"), overwrite=True)
    pg = g.require_group("params")
    for name, trailing in plan_args["param_shapes"].items():
        dt = storage_dtype(name, plan_args["param_dtypes"][name])
        pg.create_array(name, shape=(H, W, *trailing), dtype=dt, chunks=(th, tw, *trailing), fill_value=0)
    g.create_array(
        "residual",
        shape=(H, W, K, C),
        dtype=plan_args["settings"].residual_dtype,
        chunks=(th, tw, K, C),
        fill_value=0,
        # residuals are noise-like floats: heavy compression buys little and costs CPU per tile
        compressors=None,
    )


def make_plan(capture: CaptureInfo, settings: Settings, home: Path) -> CapturePlan:
    """The run of one capture as data (also creates nothing)."""
    T = int(settings.tile or capture.tile)
    key = run_key(capture, settings, T)
    work = (home / WORK_DIR / capture.id / key).resolve()
    shapes, dtypes = _probe_params(capture, settings)
    job = TileJob(
        capture=capture,
        settings=settings,
        tile_size=T,
        work_url=str(work),
        param_shapes=shapes,
        param_dtypes=dtypes,
        sample_stride=sample_stride(capture.n_pixels, settings.sample_size),
    )
    return CapturePlan(job=job, tiles=tuple(tile_grid(capture.height, capture.width, T)), run_key=key,
                       settings_hash=settings.hash())


# ------------------------------------------------------------------------------------ finalize


@dataclass(frozen=True)
class Finalized:
    """Stage 3's result: the kept basis, the plane mapping and the sample metrics."""

    basis: object
    k: int
    scale: np.ndarray | None
    bias: np.ndarray | None
    fit_rms: float
    model_rms: float
    curve: list
    heldout_rms: float | None = None


def paper_heldout_rms(sample, capture: CaptureInfo, settings: Settings, n_pixels: int = 3000) -> float | None:
    """Validation estimate of a paper-family asset's error at lights it was not fitted on (grey levels).

    The reflectance model is fitted to a prefix of the pixel sample (uniform) on the held-in lights of
    each of ``paintlight.lightbasis.inner_folds`` and scored at its held-out lights, as the light-basis
    family is validated; the per-light errors are summarised the same way (the error of a typical
    held-out light). Only the model term is scored: the residual components are known at captured
    lights only and add little between them, so the estimate errs high.
    """
    from paintlight import geometry
    from paintlight.color import encode
    from paintlight.lightbasis import inner_folds

    obs = np.asarray(sample.arrays["observed"], dtype=np.float32)[:n_pixels]
    if len(obs) == 0:
        return None
    idx = np.asarray(sample.index[:n_pixels])
    rows, cols = idx // capture.width, idx % capture.width
    xy = None
    if capture.light_kind == "positions" or capture.camera_mm is not None:
        if capture.width_mm is None or capture.height_mm is None:
            return None
        xy = geometry.pixel_positions_mm(rows, cols, capture.height, capture.width,
                                         capture.width_mm, capture.height_mm)
    lights = np.asarray(capture.lights, dtype=np.float64)
    per_pixel = xy if capture.light_kind == "positions" else None
    Lall = geometry.light_directions(lights, capture.light_kind, per_pixel)
    V = None if capture.camera_mm is None else geometry.view_directions(np.asarray(capture.camera_mm), xy)
    model = get_model(settings.model, capture)
    target = encode(obs, capture.colorspace)
    logs = []
    for tr, te in inner_folds(capture.nominal_dirs()):
        Ltr = Lall[..., tr, :]
        try:
            fit = model.fit(obs[:, tr], Ltr, V=V, saturated=obs[:, tr] >= 1.0)
        except InputError:
            return None
        pred = model.evaluate(fit.params, Lall[..., te, :], V)
        d = 255.0 * (encode(np.clip(pred, 0.0, 1.0), capture.colorspace) - target[:, te])
        logs.append(np.log(np.maximum(np.mean(np.square(d, dtype=np.float64), axis=(0, 2)), 1e-12)))
    if not logs:
        return None
    return float(np.sqrt(np.exp(np.concatenate(logs).mean())))


def _grey_rms(pred: np.ndarray, obs: np.ndarray, colorspace: str) -> float:
    from paintlight.color import encode

    if pred.size == 0:
        return float("nan")
    d = 255.0 * (encode(np.clip(pred, 0.0, 1.0), colorspace) - encode(np.clip(obs, 0.0, 1.0), colorspace))
    return float(np.sqrt(np.mean(np.square(d, dtype=np.float64))))


def finalize(total: TilePartial, capture: CaptureInfo, settings: Settings) -> Finalized:
    """Stage 3: basis, component count, quantisation range, and the asset's RMS on the pixel sample."""
    from paintlight.quantize import quantize, scale_bias_from_bounds
    from paintlight.residual import choose_components, project, reconstruct, reconstruction_curve

    F = capture.n_lights * capture.channels
    cap = settings.components if settings.components is not None else settings.max_components
    basis = total.pca.finalize(max_components=min(int(cap), F))
    obs = np.asarray(total.sample.arrays["observed"], dtype=np.float32)
    res = np.asarray(total.sample.arrays["residual"], dtype=np.float32)
    if settings.components is not None:
        k = min(settings.components, basis.n_components)
        curve = reconstruction_curve(basis, obs, res, capture.colorspace, k)
    else:
        k, curve = choose_components(
            basis, settings.effective_target(), obs, res, colorspace=capture.colorspace,
            max_components=min(settings.max_components, basis.n_components), return_curve=True,
        )
    basis = basis.truncate(k)
    R = res.reshape(len(res), F)
    scale = bias = None
    coeffs = project(R, basis, k)
    if k:
        # bounds that hold for every pixel (from the PCA sums' per-feature min / max): nothing is
        # clamped, and they are known without another pass (paintlight.quantize explains why a
        # clamp learnt from a sample costs more)
        scale, bias = scale_bias_from_bounds(basis.coeff_lo, basis.coeff_hi, settings.coeff_bits)
        coeffs = quantize(coeffs, settings.coeff_bits, scale, bias).dequantize()
    # the asset as stored: model + residual mean + k dequantised components
    model_pred = obs - res
    pred = model_pred + reconstruct(coeffs, basis).reshape(obs.shape)
    return Finalized(
        basis=basis,
        k=int(k),
        scale=scale,
        bias=bias,
        fit_rms=_grey_rms(pred, obs, capture.colorspace),
        model_rms=_grey_rms(model_pred, obs, capture.colorspace),
        curve=[float(v) for v in np.asarray(curve)],
        heldout_rms=paper_heldout_rms(total.sample, capture, settings),
    )


# ------------------------------------------------------------------------------------ one capture


@dataclass
class CaptureResult:
    """What happened to one capture (a row of the summary table; ``--json``)."""

    id: str
    status: str  # "published" | "up to date" | "busy"
    version: int | None = None
    pixels: int = 0
    seconds: float = 0.0
    fit_rms: float | None = None
    model_rms: float | None = None
    bytes_per_pixel: float | None = None
    components: int | None = None
    tiles: int = 0
    tiles_fitted: int = 0
    tiles_reused: int = 0
    kernel_seconds: float = 0.0
    tile_seconds: float = 0.0
    run_key: str | None = None
    heldout_rms: float | None = None
    representation: str | None = None
    target_reached: bool | None = None

    @property
    def pixels_per_second(self) -> float | None:
        """End-to-end throughput of a published run (pixels / wall seconds)."""
        return self.pixels / self.seconds if self.status == "published" and self.seconds > 0 else None

    def to_dict(self) -> dict:
        return asdict(self)


def _provenance(capture: CaptureInfo, plan: CapturePlan, executor) -> dict:
    import platform

    import zarr

    import paintlight

    return {
        "inputs": dict(capture.inputs),
        "package_version": paintlight.__version__,
        "numpy": np.__version__,
        "zarr": zarr.__version__,
        "python": platform.python_version(),
        "run_key": plan.run_key,
        "tile": plan.job.tile_size,
        "capture_store": capture.url,
        "lights_source": capture.lights_source,
        "masked_circles": [list(c) for c in capture.mask],
        **executor.describe(),
    }


def run_capture(plan: CapturePlan, executor, catalog, progress, *, on_stage=None) -> CaptureResult:
    """Run one capture's plan to a published version (or find it already published).

    Parameters
    ----------
    plan : CapturePlan
    executor : SerialExecutor or DaskExecutor
    catalog : catalog.api.Catalog
    progress : callable ``(stage, done, total)``
    on_stage : callable ``(name)``, optional
        Called as each stage starts (tests use it to interrupt a run at a known point).
    """
    cap = plan.capture
    job = plan.job
    t0 = time.perf_counter()
    existing = up_to_date(catalog, cap, plan.settings_hash)
    if existing is not None:
        return CaptureResult(cap.id, "up to date", version=existing, pixels=cap.n_pixels,
                             run_key=plan.run_key)
    home = Path(catalog.home)
    work = Path(job.work_url)
    lock = RunLock(work / "lock")
    if not lock.acquire():
        return CaptureResult(cap.id, "busy", pixels=cap.n_pixels, run_key=plan.run_key)
    try:
        # again under the lock: a run that held it may have just published this very version
        existing = up_to_date(catalog, cap, plan.settings_hash)
        if existing is not None:
            return CaptureResult(cap.id, "up to date", version=existing, pixels=cap.n_pixels,
                                 run_key=plan.run_key)
        clean_dead_runs(home, cap.id, plan.run_key, catalog)
        meta = _read_run_json(work)
        # staging folders of a dead attempt of this same run are never reused: the project stage
        # is cheap and rewriting it avoids trusting chunks a killed process may have half-written
        _discard_stagings(catalog, meta.get("stagings", []))
        prepare_work(
            {"capture": cap, "settings": job.settings, "tile_size": job.tile_size,
             "param_shapes": job.param_shapes, "param_dtypes": job.param_dtypes},
            work,
        )
        meta = {"capture": cap.id, "revision": cap.revision, "settings": job.settings.record(),
                "tile": job.tile_size, "stagings": []}
        _write_run_json(work, meta)

        light = job.settings.light_family
        # 1-2: fit (or observe) every tile, reduce the partial states on the cluster
        stage = f"{cap.id}: fit"
        if on_stage:
            on_stage("fit")
        tile_fn = observe_tile if light else fit_tile
        total: TilePartial = executor.map_reduce(stage, tile_fn, (job,), list(plan.tiles), merge_partials,
                                                 progress)

        # 3: the representation (light family) or residual basis (paper family), plane mapping
        if on_stage:
            on_stage("finalize")
        K, C = cap.n_lights, cap.channels
        if light:
            fin = finalize_light(total, cap, job.settings)
            planes_dtype = np.dtype(np.uint8 if job.settings.coeff_bits == 8 else np.uint16)
            staging = catalog.create_staging(
                cap.id, shape=(cap.height, cap.width), model=job.settings.model,
                param_shapes={"planes": (fin.n_planes,)}, channels=C, n_lights=K, n_components=0,
                coeff_bits=job.settings.coeff_bits, tile=job.tile_size, param_dtypes={"planes": planes_dtype},
            )
        else:
            fin = finalize(total, cap, job.settings)
            staging = catalog.create_staging(
                cap.id, shape=(cap.height, cap.width), model=job.settings.model,
                param_shapes=job.param_shapes, channels=C, n_lights=K, n_components=fin.k,
                coeff_bits=job.settings.coeff_bits, tile=job.tile_size,
                param_dtypes={k: np.dtype(v) for k, v in job.param_dtypes.items()},
            )
        meta["stagings"].append(str(Path(staging).resolve()))
        _write_run_json(work, meta)

        # 4: project (encode)
        stage = f"{cap.id}: project"
        if on_stage:
            on_stage("project")
        staging_url = str(Path(staging).resolve())
        if light:
            lproj = LightProjection(encoder=fin.encoder, bits=job.settings.coeff_bits, scale=fin.scale,
                                    bias=fin.bias, staging_url=staging_url)
            executor.map_reduce(stage, encode_tile, (job, lproj), list(plan.tiles), merge_project, progress)
        else:
            proj = Projection(basis=fin.basis, k=fin.k, bits=job.settings.coeff_bits, scale=fin.scale,
                              bias=fin.bias, staging_url=staging_url)
            executor.map_reduce(stage, project_tile, (job, proj), list(plan.tiles), merge_project, progress)

        # 5: publish
        if on_stage:
            on_stage("publish")
        seconds = time.perf_counter() - t0
        light_dirs = cap.nominal_dirs()
        from paintlight.geometry import rig_kind

        asset_meta = {
            "model": job.settings.model,
            "light_dirs": light_dirs,
            "light_kind": cap.light_kind,
            "light_positions_mm": np.asarray(cap.lights) if cap.light_kind == "positions" else None,
            "rig": rig_kind(light_dirs),
            "width_mm": cap.width_mm,
            "height_mm": cap.height_mm,
            "camera_mm": None if cap.camera_mm is None else np.asarray(cap.camera_mm),
            "colorspace": cap.colorspace,
            "metadata": cap.metadata,
        }
        metrics = {
            "fit_rms": fin.fit_rms,
            "fit_seconds": seconds,
            "kernel_seconds": total.kernel_seconds,
            "tile_seconds": total.tile_seconds,
            "pixels": cap.n_pixels,
            "pixels_per_second": cap.n_pixels / max(seconds, 1e-9),
            "converged_fraction": total.n_converged / max(total.n_pixels, 1),
            "saturated_fraction": total.n_saturated / max(total.n_pixels * K * C, 1),
            "tiles": total.n_tiles,
            "tiles_fitted": total.n_fitted,
            "tiles_reused": total.n_reused,
            "sample_pixels": len(total.sample),
        }
        if light:
            asset_meta.update(light_meta(fin))
            metrics.update(heldout_rms=fin.heldout_rms,
                           heldout_psnr=float(20 * np.log10(255.0 / max(fin.heldout_rms, 1e-9))),
                           representation=fin.choice["representation"], planes=fin.n_planes,
                           target_reached=fin.choice["target_reached"],
                           validation_pixels=fin.choice["validation_pixels"])
            n_components = fin.n_planes
            model_rms = None
        else:
            res_mean, res_basis = fin.basis.for_asset(K, C, fin.k)
            asset_meta.update(residual_mean=res_mean, residual_basis=res_basis if fin.k else None,
                              coeff_scale=fin.scale, coeff_bias=fin.bias)
            metrics.update(model_rms=fin.model_rms, rms_by_components=fin.curve)
            if fin.heldout_rms is not None:
                metrics.update(heldout_rms=fin.heldout_rms,
                               heldout_psnr=float(20 * np.log10(255.0 / max(fin.heldout_rms, 1e-9))))
            n_components = fin.k
            model_rms = fin.model_rms
        record = {
            "settings": job.settings.record(),
            "settings_hash": plan.settings_hash,
            "capture_revision": cap.revision,
            "inputs": dict(cap.inputs),
            "metadata": cap.metadata,
            "metrics": metrics,
            "provenance": _provenance(cap, plan, executor),
        }
        version = catalog.publish(cap.id, staging, asset_meta, record)
        bpp = catalog.get(cap.id, version).metrics.bytes_per_pixel
        lock.release()
        shutil.rmtree(work, ignore_errors=True)
        with contextlib.suppress(OSError):
            work.parent.rmdir()
        return CaptureResult(
            cap.id, "published", version=version, pixels=cap.n_pixels, seconds=seconds, fit_rms=fin.fit_rms,
            model_rms=model_rms, bytes_per_pixel=bpp, components=n_components, tiles=total.n_tiles,
            tiles_fitted=total.n_fitted, tiles_reused=total.n_reused, kernel_seconds=total.kernel_seconds,
            tile_seconds=total.tile_seconds,
            run_key=plan.run_key,
            heldout_rms=metrics.get("heldout_rms"),
            representation=metrics.get("representation", job.settings.model),
            target_reached=metrics.get("target_reached"),
        )
    finally:
        lock.release()


# ------------------------------------------------------------------------------------ a whole home


def find_captures(home: Path, ids=None) -> list[CaptureInfo]:
    """The complete ingested captures of a home (optionally only ``ids``), sorted by id."""
    from workflow.capture import capture_store_path, list_captures

    known = list_captures(home)
    if ids:
        missing = sorted(set(ids) - set(known))
        if missing:
            raise InputError(
                f"no ingested capture {', '.join(missing)} (ingested: {', '.join(known) or 'none'})",
                path=str(home),
            )
        known = [k for k in known if k in set(ids)]
    return [CaptureInfo.open(capture_store_path(home, k)) for k in known]


def up_to_date(catalog, capture: CaptureInfo, settings_hash: str) -> int | None:
    """The asset's latest version if it was fitted from this capture revision with these settings.

    Only the latest version counts: after fitting with settings B, going back to settings A fits
    (and publishes) again, so that the asset's current version is always what was last asked for.
    """
    v = catalog.find_version(capture.id, capture.revision, settings_hash)
    if v is None or v != catalog.versions(capture.id)[-1]:
        return None
    return v


def pending(home: Path, settings: Settings, catalog, captures=None) -> tuple[list, list]:
    """Split a home's captures into (to fit, up to date as ``(capture, version)``)."""
    captures = find_captures(home) if captures is None else captures
    todo, done = [], []
    h = settings.hash()
    for cap in captures:
        v = up_to_date(catalog, cap, h)
        (done.append((cap, v)) if v is not None else todo.append(cap))
    return todo, done


def older_matches(catalog, captures, settings: Settings) -> list[tuple[CaptureInfo, int, int]]:
    """The captures whose inputs and settings equal an older version's, not the latest one's.

    Returns ``(capture, matching version, latest version)`` for each. ``workflow run`` does not
    fit these again (that would publish a copy of the matching version under a new number); it
    names the matching version instead, unless ``--refit`` asks for the copy to become the latest.
    """
    h = settings.hash()
    out = []
    for cap in captures:
        versions = catalog.versions(cap.id)
        v = catalog.find_version(cap.id, cap.revision, h) if versions else None
        if v is not None and v != versions[-1]:
            out.append((cap, v, versions[-1]))
    return out


def run_home(home, settings: Settings, executor, progress, *, captures=None, note=None,
             on_stage=None) -> list[CaptureResult]:
    """Fit and publish every capture of ``home`` that changed; the library entry point of ``workflow run``.

    Parameters
    ----------
    home : path-like
        ``$PAINTLIGHT_HOME`` (made absolute here, so workers never depend on the caller's cwd).
    settings : Settings
    executor : SerialExecutor or DaskExecutor
    progress : callable ``(stage, done, total)``
    captures : list of CaptureInfo, optional
        Default: every complete capture in ``home/captures``.
    note : callable ``(str)``, optional
        Receives one line per skipped or published capture.
    """
    from catalog.api import Catalog

    home = Path(home).resolve()
    note = note or (lambda s: None)
    results = []
    with Catalog(home) as catalog:
        todo, done = pending(home, settings, catalog, captures)
        for cap, v in done:
            # a run killed after publishing but before cleaning up leaves its work area behind
            clean_dead_runs(home, cap.id, "", catalog)
            note(f"{cap.id}: up to date (version {v} has this capture revision and these settings)")
            results.append(CaptureResult(cap.id, "up to date", version=v, pixels=cap.n_pixels))
        for cap in todo:
            plan = make_plan(cap, settings, home)
            r = run_capture(plan, executor, catalog, progress, on_stage=on_stage)
            if r.status == "busy":
                note(f"{cap.id}: skipped, another run holds {Path(plan.job.work_url) / 'lock'}")
            elif r.status == "published":
                extra = ""
                if r.tiles_reused:
                    extra = f", {r.tiles_reused} of {r.tiles} tiles reused from an interrupted run"
                if r.heldout_rms is not None:
                    note(f"{cap.id}: published version {r.version} ({r.representation}, "
                         f"{r.components} planes, "
                         f"{r.bytes_per_pixel:g} B/px, held-out RMS {r.heldout_rms:.2f} grey levels "
                         f"(validation){extra})")
                else:
                    note(f"{cap.id}: published version {r.version} ({r.components} components, "
                         f"fit RMS {r.fit_rms:.2f} grey levels{extra})")
                if r.target_reached is False:
                    note(f"{cap.id}: the target RMS {settings.target_rms:g} was not reached within "
                         f"{settings.max_bytes_per_pixel:g} bytes per pixel; kept the most accurate "
                         f"representation found (held-out RMS {r.heldout_rms:.2f})")
            results.append(r)
    order = {c.id: i for i, c in enumerate(sorted(todo + [c for c, _ in done], key=lambda c: c.id))}
    return sorted(results, key=lambda r: order.get(r.id, 0))
