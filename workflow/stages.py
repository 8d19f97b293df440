"""The stage functions of the paper family, one tile at a time, and the client's finalize step.

Every function here is a pure, module-level function of a picklable :class:`workflow.plan.TileJob`
and a :class:`workflow.tiles.Tile` (idempotent, silent), so that any executor
(``workflow.executors``) can run it anywhere. :func:`fit_tile` and :func:`project_tile` are the per
tile stages; :func:`merge_partials` and :func:`merge_project` the reductions; :func:`finalize` the
client step between them. :func:`decode_raw` is the one raw-to-linear rule, :func:`read_tile`,
:func:`tile_geometry` and :func:`tile_unmasked` what a tile reads, and the partial state of a
finished tile is kept as ``.npz`` + ``.done`` in the run's work area so a resumed run reads it back.

Metrics
-------
``fit_rms`` is the RMS in grey levels (docs/architecture.md, "Metrics") of the *asset as stored*
(model + residual mean + kept components, dequantised) against the photographs, at the captured
lights, measured on a uniform sample of up to ``sample_size`` pixels (the whole image when it is
smaller; the standard error of the estimate is about ``rms / sqrt(2 N K C)``). ``model_rms`` is
the same for the reflectance model alone.
"""

from __future__ import annotations

import functools
import io
import json
import os
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from catalog.store import as_loaded, as_stored
from paintlight.errors import InputError
from workflow.tiles import Tile
from workflow.workarea import atomic_write

if TYPE_CHECKING:
    from workflow.plan import CaptureInfo, Settings, TileJob

#: the paper model's cap on a lobe's peak, relative to the pixel's brightest photograph
PEAK_MARGIN = 1.25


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


@dataclass(frozen=True)
class Projection:
    """What the projection pass needs beyond the job: the basis, k, the plane mapping, the staging path."""

    basis: object  # paintlight.residual.ResidualBasis truncated to k components
    k: int
    bits: int
    scale: np.ndarray | None
    bias: np.ndarray | None
    staging_url: str


# ------------------------------------------------------------------------------------ tile helpers



_LUTS: dict = {}


def _decode_lut(dtype: np.dtype, saturation: float, colorspace: str) -> np.ndarray:
    """``decode(min(v / saturation, 1))`` for every value ``v`` of an 8- or 16-bit dtype (cached).

    Decoding by table costs one gather per sample instead of a power per sample.
    """
    from paintlight.color import decode

    key = (np.dtype(dtype).str, float(saturation), colorspace)
    if key not in _LUTS:
        levels = np.arange(np.iinfo(dtype).max + 1, dtype=np.float32)
        _LUTS[key] = decode(np.clip(levels / np.float32(saturation), 0.0, 1.0), colorspace).astype(np.float32)
    return _LUTS[key]


def _linear_scale(saturation: float) -> np.float32:
    """``1 / saturation`` in float32, rounded up where needed so that ``saturation * scale >= 1``."""
    scale = np.float32(1.0) / np.float32(saturation)
    if np.float32(saturation) * scale < np.float32(1.0):
        scale = np.nextafter(scale, np.float32(np.inf))
    return scale


def decode_raw(raw: np.ndarray, saturation: float, colorspace: str, *,
               mask: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """The one raw-to-linear rule: file values -> linear float32 (1.0 = clip level), saturated mask.

    Parameters
    ----------
    raw : ndarray, any shape
        Values as stored in the files (uint8, uint16 or float).
    saturation : float
        The capture's clip level in raw units.
    colorspace : str
        The files' encoding (``paintlight.color.decode``).
    mask : bool
        Also return the saturated mask (else None in its place).

    Notes
    -----
    ``values = decode(clip(raw / saturation, 0, 1), colorspace)``; a sample is saturated where
    ``raw >= saturation`` (the sensor clipped: censored in the fit). Negative float values clip
    to 0. 8- and 16-bit data are decoded by table, except with no curve to apply (``linear``),
    where ``raw * (1 / saturation)`` in one pass is cheaper than a gather (the values agree with
    the division to the last bit or one unit in it, and are exactly 1 at the clip level).
    """
    from paintlight.color import decode

    raw = np.asarray(raw)
    numba_engine = None
    if mask and raw.dtype in (np.uint8, np.uint16) and colorspace != "linear" and raw.size >= 1 << 16:
        # a tile's worth (a probe's corner is not worth numba's start in this process, 0.8 s);
        # imported here: the default run's client fits nothing and loads no numba
        from paintlight._kernel import NUMBA as numba_engine
    if numba_engine is not None:
        # the paper fit's tiles: the table and the mask in one pass
        table = _decode_lut(raw.dtype, saturation, colorspace)
        values, saturated = np.empty(raw.shape, np.float32), np.empty(raw.shape, bool)
        numba_engine.decode_by_table(np.ascontiguousarray(raw).reshape(-1), table, float(saturation),
                                     values.reshape(-1), saturated.reshape(-1))
        return values, saturated
    saturated = raw >= saturation if mask else None
    if raw.dtype in (np.uint8, np.uint16):
        if colorspace == "linear":
            scale = _linear_scale(saturation)
            values = np.multiply(raw, scale, dtype=np.float32)
            top = np.iinfo(raw.dtype).max
            if saturation < top or np.float32(top) * scale > np.float32(1.0):
                np.minimum(values, np.float32(1.0), out=values)
            return values, saturated
        return _decode_lut(raw.dtype, saturation, colorspace)[raw], saturated
    values = np.clip(raw.astype(np.float32) / np.float32(saturation), 0.0, 1.0)
    return decode(values, colorspace).astype(np.float32, copy=False), saturated


def read_tile(capture: CaptureInfo, tile: Tile) -> tuple[np.ndarray, np.ndarray]:
    """Linear stack ``(P, K, C)`` float32 (1.0 = clip level) and saturated mask ``(P, K, C)`` of a tile.

    The raw values are converted by :func:`decode_raw`.
    """
    from workflow.capture import open_capture_cached

    # the checked reader: a damaged or missing chunk is an error naming it, never fitted pixels
    rows, cols = tile.slices
    raw = open_capture_cached(capture.url).read_tile(rows, cols)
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


def get_model(name: str, capture: CaptureInfo, engine: str = "auto", search: str = "fast"):
    """The reflectance model for a capture (``paintlight.models.get_model``; ``engine`` and
    ``search``, ``Settings.search``, for the paper family).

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
        return _get("auto", rig=rig, peak_margin=PEAK_MARGIN, engine=engine, search=search)
    if name == "diffuse":
        return _get("diffuse", rig=rig, engine=engine, search=search)
    return _get(name)


def _marker_paths(job: TileJob, tile: Tile) -> tuple[str, str]:
    base = os.path.join(job.tiles_dir, tile.key)
    return base + ".npz", base + ".done"


def _params_path(job: TileJob, tile: Tile) -> str:
    return os.path.join(job.tiles_dir, tile.key + ".params.npz")


def save_tile_params(job: TileJob, tile: Tile, stored: dict[str, np.ndarray]) -> None:
    """A tile's stored parameter maps into the work area, for its project stage (one file).

    One uncompressed ``.npz``, written whole or not at all (``atomic_write``) before the tile's
    ``.done`` marker: five zarr arrays cost 17 ms to write and 12 ms to read back a 256 x 256
    tile (per-call overhead; the maps are 1.4 MB), this file 4 ms both ways.
    """
    h, w = tile.shape
    buf = io.BytesIO()
    np.savez(buf, **{name: np.reshape(v, (h, w, *job.param_shapes[name])) for name, v in stored.items()})
    atomic_write(_params_path(job, tile), buf.getvalue())


def load_tile_params(job: TileJob, tile: Tile) -> dict[str, np.ndarray]:
    """The maps :func:`save_tile_params` wrote, ``(h, w, ...)`` in their storage dtypes."""
    with np.load(_params_path(job, tile), allow_pickle=False) as z:
        return {name: z[name] for name in job.param_shapes}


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
    atomic_write(npz, buf.getvalue())
    # the marker last: it says "params, residual and partial state of this tile are all on disk"
    atomic_write(done, json.dumps({"tile": tile.key, "pixels": tile.n_pixels}).encode())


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


def resumable(stage):
    """Stage 1's resume rule around ``stage(job, tile) -> TilePartial`` (the decorated function).

    The stored partial of a finished tile is returned as it is (a resumed run, or a task that
    Dask re-runs after losing a worker); otherwise the stage runs, its ``tile_seconds`` is set
    to the time it took, and the partial is stored (``.npz``, then the ``.done`` marker) before
    it is returned. The wrapper keeps the stage's module and name, so executors pickle it by
    reference as before.
    """

    @functools.wraps(stage)
    def run(job: TileJob, tile: Tile) -> TilePartial:
        reused = _load_partial(job, tile)
        if reused is not None:
            return reused
        t0 = time.perf_counter()
        part = replace(stage(job, tile), tile_seconds=time.perf_counter() - t0)
        _save_partial(job, tile, part)
        return part

    return run


# ------------------------------------------------------------------------------------ stage functions


def tile_statistics(job: TileJob, tile: Tile, X: np.ndarray, scale: float = 1.0, **sample_arrays):
    """The tile's contribution to the painting's PCA state and its pixel sample.

    ``scale * X`` (``X`` ``(P, F)``) is accumulated into a :class:`paintlight.residual.PCAState`;
    the pixels on the sampling grid (global index divisible by ``job.sample_stride``) are offered
    to the :class:`paintlight.residual.PixelSample` with ``sample_arrays`` (leading axis P).
    Pixels of a calibration sphere stay out of both (they are fitted and encoded like any
    others): a mirror's highlight is not the painting.
    """
    from paintlight.residual import PCAState, PixelSample

    cap = job.capture
    h, w = tile.shape
    unmasked = tile_unmasked(cap, tile)
    pca = PCAState.empty(X.shape[1]).update(X if unmasked is None else X[unmasked], scale=scale)
    # global pixel indices of the tile, row-major over the whole image
    gi = ((tile.r0 + np.arange(h))[:, None] * cap.width + (tile.c0 + np.arange(w))[None, :]).ravel()
    on_grid = gi % job.sample_stride == 0
    pick = np.nonzero(on_grid if unmasked is None else on_grid & unmasked)[0]
    sample = PixelSample.empty(job.settings.sample_size, seed=0).update(
        gi[pick], **{k: v[pick] for k, v in sample_arrays.items()})
    return pca, sample


def _paper_tile_inputs(job: TileJob, tile: Tile):
    """``(model, stack, saturated, L, V)`` of a tile: what both paper-family stages evaluate on."""
    cap = job.capture
    stack, saturated = read_tile(cap, tile)
    L, V = tile_geometry(cap, tile)
    return get_model(job.settings.model, cap, search=job.settings.search), stack, saturated, L, V


@resumable
def fit_tile(job: TileJob, tile: Tile) -> TilePartial:
    """Stage 1 for one tile (pure function of its inputs; idempotent; silent).

    Returns the stored partial if the tile's ``.done`` marker exists (:func:`resumable`: a
    resumed run, or a task that Dask re-runs after losing a worker), otherwise fits the tile and
    writes its outputs.

    Notes
    -----
    Residual: ``r = I - f(theta_stored)`` (``Model.fit_residual``: the fit's own residual pass at
    the stored parameters, fused for the paper family; 0 where censored), float32; the PCA sums
    ``n, sum(x - a), sum (x - a)(x - a)^T`` are over it, ``x = r.reshape(P, K * C)``. Only the
    parameters are written (:func:`save_tile_params`): the residual is a pure function of the
    capture's tile and the stored parameters, which :func:`project_tile` computes again
    (:func:`tile_residual`), bit for bit. Storing it instead (float16, 258 bytes a pixel at 43
    lights) cost more to write and read back than computing it again: a 256 x 256 tile's 17 MB
    were 0.1 - 0.2 s of fresh page-cache pages.
    """
    cap = job.capture
    h, w = tile.shape
    K, C = cap.n_lights, cap.channels
    model, stack, saturated, L, V = _paper_tile_inputs(job, tile)
    stored = {}

    def read_back(params):
        # the parameters the renderer of the stored asset reads: the residual is against them
        stored.update((name, as_stored(name, v)) for name, v in params.items())
        return as_loaded(stored)

    tk = time.perf_counter()
    fit = model.fit_residual(stack, L, V=V, saturated=saturated, stored=read_back)
    kernel_seconds = time.perf_counter() - tk

    save_tile_params(job, tile, stored)
    X = fit.residual.reshape(h * w, K * C)
    pca, sample = tile_statistics(job, tile, X, observed=stack, residual=X.reshape(-1, K, C))
    d = fit.diagnostics
    return TilePartial(
        pca=pca,
        sample=sample,
        n_fitted=1,
        n_pixels=h * w,
        n_converged=int(np.count_nonzero(d["converged"])) if "converged" in d else h * w,
        n_saturated=int(np.count_nonzero(saturated)),
        n_shadowed=int(np.sum(d["n_shadowed"], dtype=np.int64)) if "n_shadowed" in d else 0,
        kernel_seconds=kernel_seconds,
    )


def tile_residual(job: TileJob, tile: Tile, stored: dict[str, np.ndarray]) -> np.ndarray:
    """The residual rows ``(P, K * C)`` float32 of a tile at its stored parameter maps.

    ``stored`` holds the maps as the work area has them (:func:`load_tile_params`). This is
    :func:`fit_tile`'s residual exactly: the same inputs (``_paper_tile_inputs``), and the model's own
    ``residuals`` at ``as_loaded(stored)``, which is what ``Model.fit_residual`` evaluates there.
    """
    P = tile.n_pixels
    model, stack, saturated, L, V = _paper_tile_inputs(job, tile)
    params = as_loaded({name: np.reshape(v, (P, *job.param_shapes[name])) for name, v in stored.items()})
    return model.residuals(params, stack, L, V, saturated).reshape(P, -1)


def project_tile(job: TileJob, proj: Projection, tile: Tile) -> ProjectPartial:
    """Stage 4 for one tile: residual -> coefficient planes, and the parameters, into the staging version.

    Notes
    -----
    ``x``: the tile's residual at its stored parameters (:func:`tile_residual`), then
    ``c = (x - mu) U_k^T`` (``paintlight.residual.project``), then ``q = clip(rint((c - bias) /
    scale), 0, 2^b - 1)`` (``paintlight.quantize.quantize``). Idempotent: re-running a tile
    rewrites the same chunks with the same bytes.
    """
    from catalog.store import write_tile
    from paintlight.quantize import quantize
    from paintlight.residual import project

    t0 = time.perf_counter()
    h, w = tile.shape
    rows, cols = tile.slices
    stored = load_tile_params(job, tile)
    maps = {f"params/{name}": v for name, v in stored.items()}
    if proj.k:
        X = tile_residual(job, tile, stored)
        coeffs = project(X, proj.basis, proj.k).reshape(h, w, proj.k)
        quantized = proj.bits in (8, 16)
        maps["coeffs"] = quantize(coeffs, proj.bits, proj.scale, proj.bias).q if quantized else coeffs
    # one call writes every chunk of the tile, concurrently
    write_tile(proj.staging_url, rows, cols, maps)
    return ProjectPartial(1, h * w, time.perf_counter() - t0)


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


@dataclass(frozen=True)
class HeldoutLogs:
    """Log mean squared grey error of each held-out light, in fold order (None: a fold was not fitted)."""

    logs: np.ndarray | None


def merge_heldout(a: HeldoutLogs, b: HeldoutLogs) -> HeldoutLogs:
    if a.logs is None or b.logs is None:
        return HeldoutLogs(None)
    return HeldoutLogs(np.concatenate([a.logs, b.logs]))


def _sample_geometry(capture: CaptureInfo, index: np.ndarray):
    """Light and view directions at the sampled pixels (global indices), as ``tile_geometry`` gives them."""
    from paintlight import geometry

    rows, cols = index // capture.width, index % capture.width
    xy = None
    if capture.light_kind == "positions" or capture.camera_mm is not None:
        xy = geometry.pixel_positions_mm(rows, cols, capture.height, capture.width,
                                         capture.width_mm, capture.height_mm)
    lights = np.asarray(capture.lights, dtype=np.float64)
    per_pixel = xy if capture.light_kind == "positions" else None
    Lall = geometry.light_directions(lights, capture.light_kind, per_pixel)
    V = None if capture.camera_mm is None else geometry.view_directions(np.asarray(capture.camera_mm), xy)
    return Lall, V


def heldout_fold_logs(capture: CaptureInfo, settings: Settings, observed: np.ndarray, index: np.ndarray,
                      fold: tuple[np.ndarray, np.ndarray]) -> HeldoutLogs:
    """One fold ``(held-in, held-out light indices)`` of :func:`paper_heldout_rms`: fitted on its
    held-in lights, scored at its held-out ones."""
    from paintlight.color import encode

    tr, te = fold
    Lall, V = _sample_geometry(capture, index)
    model = get_model(settings.model, capture, search=settings.search)
    try:
        fit = model.fit(observed[:, tr], Lall[..., tr, :], V=V, saturated=observed[:, tr] >= 1.0)
    except InputError:
        return HeldoutLogs(None)
    pred = model.evaluate(fit.params, Lall[..., te, :], V)
    target = encode(observed[:, te], capture.colorspace)
    d = 255.0 * (encode(np.clip(pred, 0.0, 1.0), capture.colorspace) - target)
    return HeldoutLogs(np.log(np.maximum(np.mean(np.square(d, dtype=np.float64), axis=(0, 2)), 1e-12)))


def paper_heldout_rms(sample, capture: CaptureInfo, settings: Settings, n_pixels: int = 3000, *,
                      folds=None, executor=None, progress=None) -> float | None:
    """Validation estimate of a paper-family asset's error at lights it was not fitted on (grey levels).

    The reflectance model is fitted to a prefix of the pixel sample (uniform) on the held-in lights of
    each of ``paintlight.lightbasis.inner_folds`` and scored at its held-out lights, as the light-basis
    family is validated; the per-light errors are summarised the same way (the error of a typical
    held-out light). Only the model term is scored: the residual components are known at captured
    lights only and add little between them, so the estimate errs high.

    The folds are tasks of ``executor`` (default: this process), merged in fold order: on a
    cluster they run on the workers, whose fitting kernel is loaded already, while this process
    works out the residual basis. ``folds``: ``inner_folds`` of the capture's lights, if worked out
    already (the pipeline does it while the tiles are fitted).
    """
    from paintlight.lightbasis import inner_folds
    from workflow.executors import SerialExecutor

    obs = np.asarray(sample.arrays["observed"], dtype=np.float32)[:n_pixels]
    if len(obs) == 0:
        return None
    if (capture.light_kind == "positions" or capture.camera_mm is not None) and (
            capture.width_mm is None or capture.height_mm is None):
        return None
    idx = np.asarray(sample.index[:n_pixels])
    folds = list(inner_folds(capture.nominal_dirs()) if folds is None else folds)
    if not folds:
        return None
    executor = executor or SerialExecutor()
    total = executor.map_reduce(f"{capture.id}: validate", heldout_fold_logs, (capture, settings, obs, idx),
                                folds, merge_heldout, progress or (lambda *a: None))
    if total.logs is None:
        return None
    return float(np.sqrt(np.exp(total.logs.mean())))


#: sample values (rows x features) per block of :func:`_asset_and_model_rms`
_RMS_BLOCK_VALUES = 1 << 16


def _asset_and_model_rms(obs: np.ndarray, res: np.ndarray, coeffs: np.ndarray, basis, colorspace: str):
    """RMS grey-level errors over the pixel sample ``(N, K, C)``: ``(asset, model alone)``.

    The asset as stored predicts model + residual mean + the dequantised components ``coeffs``
    ``(N, k)``; the model alone predicts ``obs - res``. Summed in blocks of rows whose temporaries
    stay in the cache and are reused: over the whole sample, its first pass was fresh memory
    (0.24 s in a run, of which 0.19 s in the kernel, for a pass that takes 0.02 s).
    """
    from paintlight.color import encode
    from paintlight.residual import reconstruct

    N = len(obs)
    if N == 0:
        return float("nan"), float("nan")
    F = obs[0].size
    obs, res = obs.reshape(N, F), res.reshape(N, F)
    rows = max(1, _RMS_BLOCK_VALUES // F)
    sq = np.zeros(2)  # asset, model alone

    def squares(pred: np.ndarray, target: np.ndarray) -> float:
        d = encode(np.clip(pred, 0.0, 1.0), colorspace)
        d -= target
        d64 = d.ravel().astype(np.float64)
        return float(d64 @ d64)

    for start in range(0, N, rows):
        stop = min(N, start + rows)
        target = encode(np.clip(obs[start:stop], 0.0, 1.0), colorspace)
        model = obs[start:stop] - res[start:stop]
        sq[0] += squares(model + reconstruct(coeffs[start:stop], basis), target)
        sq[1] += squares(model, target)
    asset_rms, model_rms = 255.0 * np.sqrt(sq / (N * F))
    return float(asset_rms), float(model_rms)


def finalize(total: TilePartial, capture: CaptureInfo, settings: Settings) -> Finalized:
    """Stage 3: basis, component count, quantisation range, and the asset's RMS on the pixel sample.

    ``heldout_rms`` is left None: the pipeline fits :func:`paper_heldout_rms` on the executor
    meanwhile and fills it in before publication.
    """
    from paintlight.quantize import quantize, scale_bias_from_bounds
    from paintlight.residual import choose_components, project, reconstruction_curve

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
    fit_rms, model_rms = _asset_and_model_rms(obs, res, coeffs, basis, capture.colorspace)
    return Finalized(
        basis=basis,
        k=int(k),
        scale=scale,
        bias=bias,
        fit_rms=fit_rms,
        model_rms=model_rms,
        curve=[float(v) for v in np.asarray(curve)],
    )
