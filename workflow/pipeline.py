"""The batch pipeline behind ``workflow run``: tiles -> kernel -> PCA reduction -> projection -> catalog.

This module drives one capture (:func:`run_capture`) and a whole home (:func:`run_home`). The run
is data plus pure stage functions: ``workflow.plan`` makes a :class:`workflow.plan.CapturePlan`
whose :class:`workflow.plan.TileJob` holds, by value and by absolute path, everything a tile needs;
the stages (``workflow.stages`` for the paper family, ``workflow.lightstages`` for the light-basis
family) are plain module-level functions of it; an executor (``workflow.executors``:
:class:`workflow.executors.SerialExecutor`, a loop and the oracle, or
:class:`workflow.executors.DaskExecutor`) maps them over the tiles and merges the partial states in
one fixed tree; ``workflow.workarea`` keeps two runs out of one work area and cleans up after dead
ones.

Stages, per capture
-------------------
1. **fit** (per tile): read the raw tile from the capture zarr; scale by the capture's saturation
   level, linearise (``paintlight.color.decode``); flag saturated samples (raw >= saturation);
   per-pixel light (and view) directions from light positions (paper eq. 1); ``model.fit``; round
   the parameters to the catalog's storage dtypes and compute the residual against *those* (what the
   renderer will see); write the rounded parameters into the run's work area (one file a tile), and
   keep no residual (the project stage computes it again, bit for bit); persist the tile's partial
   state (PCA sums, pixel sample, counts) as ``.npz`` and then a ``.done`` marker. Returns a
   :class:`workflow.stages.TilePartial`. (The light-basis family's first stage only observes:
   statistics and a pixel sample of its display values, ``workflow.lightstages``.)
2. **reduce**: merge the partials pairwise (:class:`paintlight.residual.PCAState` and
   :class:`paintlight.residual.PixelSample` merge exactly, in any order).
3. **finalize** (client, small): residual basis; number of components (``--components K`` or the
   smallest count meeting ``--target-rms`` on the pixel sample); quantisation scale and bias from
   coefficient bounds that the PCA sums carry (``paintlight.quantize.scale_bias_from_bounds``), so
   no extra pass over the painting is needed and no coefficient is clamped. The paper family's
   held-out estimate is fitted on the executor meanwhile and waited for before publication.
4. **project** (per tile): residual tile -> coefficients -> 8/16-bit planes, and the parameter tile,
   written into the catalog's staging version in one call (``catalog.store.write_tile``; one tile =
   one zarr chunk of each map: workers never share one).
5. **publish**: ``Catalog.publish`` seals the version and makes it visible in one transaction.

Captures overlap on a cluster
-----------------------------
:func:`run_home` begins a capture (:func:`begin_capture`: its lock, its work area, its fit stage
submitted from a thread) before it finishes the one before (:meth:`CaptureRun.finish`: stages
3-5). Each capture's tasks have their own priority (``executor.prioritized``, earlier captures
higher), so the next capture's fit tiles only fill the time this capture leaves a worker idle:
its representation's choice or residual basis, the end of a stage, its publication. At most two
captures are in flight; a failure finishing one cancels the other's fit stage
(:meth:`CaptureRun.abandon`; its finished tiles stay for a re-run). The serial executor runs the
captures one after the other, as before.

Incremental and resumable
-------------------------
A capture is skipped when the catalog already has a version with its (capture revision, settings
hash). Otherwise the run works in ``$PAINTLIGHT_HOME/work/<id>/<run-key>/`` with
``run-key = hash(capture revision, settings hash, tile size, package version)``. A tile whose
``.done`` marker exists is not fitted again: its partial state is read back from its ``.npz``
(markers are written last, and every file is written under a temporary name then renamed, so a
killed run never leaves a marker for a half-written tile). A lock file keeps two runs out of one
work area. Staging versions made by a dead run are discarded (their paths are recorded in
``run.json``); the work area is removed after a successful publish.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from workflow.lightstages import (
    LightProjection,
    encode_tile,
    finalize_light,
    light_meta,
    observe_tile,
    prepare_light,
)
from workflow.plan import CaptureInfo, CapturePlan, Settings, make_plan, prepare_work
from workflow.stages import (
    Projection,
    TilePartial,
    finalize,
    fit_tile,
    merge_partials,
    merge_project,
    paper_heldout_rms,
    project_tile,
)
from workflow.workarea import RunLock, clean_dead_runs, discard_stagings, read_run_json, write_run_json

#: tiles per Dask task at most, for the stages whose tiles take tens of milliseconds
#: (``DaskExecutor.map_reduce``; the task count stays at about 8 a worker)
TILE_BATCH = 8

# ------------------------------------------------------------------------------------ one capture


@dataclass
class CaptureResult:
    """What happened to one capture (a row of the summary table; ``--json``)."""

    id: str
    status: str  # "published" | "up to date" | "busy"
    version: int | None = None
    pixels: int = 0
    seconds: float = 0.0  # from the capture's start, or the previous capture's publication if later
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
    started = begin_capture(plan, executor, catalog, progress, on_stage=on_stage)
    return started if isinstance(started, CaptureResult) else started.finish()


def begin_capture(plan: CapturePlan, executor, catalog, progress, *, on_stage=None, background: bool = False):
    """Take a capture's lock and start its fit stage: a :class:`CaptureRun`, or the result if there is none.

    The result (a :class:`CaptureResult`) says "up to date" (the catalog has the version already)
    or "busy" (another run holds the capture's work area). With ``background`` the fit stage runs
    in a thread of the :class:`CaptureRun`, and this returns at once; otherwise it has finished.
    Arguments as :func:`run_capture`.
    """
    cap = plan.capture
    t0 = time.perf_counter()
    existing = up_to_date(catalog, cap, plan.settings_hash)
    if existing is not None:
        return CaptureResult(cap.id, "up to date", version=existing, pixels=cap.n_pixels,
                             run_key=plan.run_key)
    lock = RunLock(Path(plan.job.work_url) / "lock")
    if not lock.acquire():
        return CaptureResult(cap.id, "busy", pixels=cap.n_pixels, run_key=plan.run_key)
    try:
        # again under the lock: a run that held it may have just published this very version
        existing = up_to_date(catalog, cap, plan.settings_hash)
        if existing is not None:
            lock.release()
            return CaptureResult(cap.id, "up to date", version=existing, pixels=cap.n_pixels,
                                 run_key=plan.run_key)
        run = CaptureRun(plan, executor, catalog, progress, on_stage or (lambda name: None), lock, t0)
    except BaseException:
        lock.release()
        raise
    try:
        run.start(background)
    except BaseException:
        run.abandon()
        raise
    return run


class CaptureRun:
    """One capture's run under its lock: its fit stage started, the stages after it still to come.

    :func:`begin_capture` makes it; :meth:`finish` waits for the fit stage, then finalizes,
    projects, publishes and cleans up; :meth:`abandon` cancels it instead. On a cluster
    :func:`run_home` begins the next capture before it finishes this one, so that the next fit
    stage's tiles fill the time this capture leaves its workers idle (its validation and
    publication, the ends of its stages).
    """

    def __init__(self, plan: CapturePlan, executor, catalog, progress, on_stage, lock: RunLock, t0: float):
        self.plan, self.executor, self.catalog, self.progress = plan, executor, catalog, progress
        self.on_stage, self.lock, self.t0 = on_stage, lock, t0
        # the lights' preparation, the fit stage (in the background), the held-out estimate
        self.pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="paintlight-capture")
        self.meta: dict = {}
        self.prep = self.fit = None

    def start(self, background: bool) -> None:
        """Stage 1-2 of the capture (in this thread, or started in the pool with ``background``)."""
        cap, job = self.plan.capture, self.plan.job
        clean_dead_runs(Path(self.catalog.home), cap.id, self.plan.run_key, self.catalog)
        self.meta = _start_work(self.catalog, job, Path(job.work_url))
        light = job.settings.light_family
        # what the choose stage needs from the lights alone, worked out while the executor
        # observes the tiles (this process only waits for them); the paper family's
        # validation folds, likewise
        self.prep = self.pool.submit(prepare_light if light else validation_folds, cap,
                                     *((job.settings,) if light else ()))
        self.on_stage("fit")
        # the default's tiles take tens of milliseconds (batched on a cluster), the paper fit's
        # seconds, one tile a task: those go largest first, so that the last tasks of the stage
        # are the small edge tiles and no worker waits long for the last one (the merge tree
        # follows the same order in every executor)
        tiles = list(self.plan.tiles) if light else sorted(self.plan.tiles, key=lambda t: -t.n_pixels)
        args = (f"{cap.id}: fit", observe_tile if light else fit_tile, (job,), tiles, merge_partials,
                self.progress)
        batch = TILE_BATCH if light else 1
        if background:
            self.fit = self.pool.submit(self.executor.map_reduce, *args, max_batch=batch)
        else:
            self.fit = Future()
            self.fit.set_result(self.executor.map_reduce(*args, max_batch=batch))

    def finish(self, since: float | None = None) -> CaptureResult:
        """Stages 3-5 once the fit stage is done; the capture's summary row.

        ``since``: where the capture's seconds start (default: when it began). :func:`run_home`
        gives the previous capture's publication, so that overlapping captures' seconds add up
        to the run's wall time rather than count the overlap twice.
        """
        work = Path(self.plan.job.work_url)
        try:
            version, total, fin, metrics = self._finalize_and_publish(self.t0 if since is None else since)
            self.lock.release()
            shutil.rmtree(work, ignore_errors=True)
            with contextlib.suppress(OSError):
                work.parent.rmdir()
            return _published_result(self.plan, self.catalog, version, total, fin, metrics)
        finally:
            self.executor.cancel()  # nothing, unless a stage failed while the held-out fit ran
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.lock.release()

    def abandon(self) -> None:
        """Cancel the fit stage (its finished tiles stay for a re-run) and let go of the lock."""
        try:
            self.executor.cancel()
            self.pool.shutdown(wait=True, cancel_futures=True)
        finally:
            self.lock.release()

    def _finalize_and_publish(self, t0: float):
        """Stages 3-5: ``(version, merged partial, finalized, metrics)``."""
        plan, executor, catalog, progress, on_stage = (self.plan, self.executor, self.catalog, self.progress,
                                                       self.on_stage)
        cap, job = plan.capture, plan.job
        work = Path(job.work_url)
        light = job.settings.light_family
        total: TilePartial = self.fit.result()
        prep = self.prep.result()
        # 3: the representation (light family) or residual basis (paper family), plane mapping;
        # the paper family's held-out estimate is fitted by the executor meanwhile, and waited
        # for only once the tiles are projected: nothing before publication needs it
        on_stage("finalize")
        heldout = None if light else self.pool.submit(paper_heldout_rms, total.sample, cap, job.settings,
                                                      folds=prep, executor=executor, progress=progress)
        fin, staging = _finalize_and_stage(catalog, job, total, prep if light else None, executor)
        self.meta["stagings"].append(str(Path(staging).resolve()))
        write_run_json(work, self.meta)
        # 4: project (encode)
        on_stage("project")
        fn, proj = _projection(job, fin, str(Path(staging).resolve()))
        executor.map_reduce(f"{cap.id}: project", fn, (job, proj), list(plan.tiles), merge_project,
                            progress, max_batch=TILE_BATCH)
        if heldout is not None:
            fin = replace(fin, heldout_rms=heldout.result())
        # 5: publish
        on_stage("publish")
        seconds = time.perf_counter() - t0
        asset_meta, metrics = _asset_meta(cap, job, fin), _metrics(cap, job, total, fin, seconds)
        record = {
            "settings": job.settings.record(),
            "settings_hash": plan.settings_hash,
            "capture_revision": cap.revision,
            "inputs": dict(cap.inputs),
            "metadata": cap.metadata,
            "metrics": metrics,
            "provenance": _provenance(cap, plan, executor),
        }
        return catalog.publish(cap.id, staging, asset_meta, record), total, fin, metrics


def validation_folds(capture: CaptureInfo) -> list:
    """The paper family's held-out validation folds of ``capture``'s lights (``inner_folds``)."""
    from paintlight.lightbasis import inner_folds

    return list(inner_folds(capture.nominal_dirs()))


def _start_work(catalog, job, work: Path) -> dict:
    """Discard a dead attempt's stagings, start the work area (unless resumed), write ``run.json``."""
    # staging folders of a dead attempt of this same run are never reused: the project stage
    # is cheap and rewriting it avoids trusting chunks a killed process may have half-written
    discard_stagings(catalog, read_run_json(work).get("stagings", []))
    prepare_work(work)
    meta = {"capture": job.capture.id, "revision": job.capture.revision, "settings": job.settings.record(),
            "tile": job.tile_size, "stagings": []}
    write_run_json(work, meta)
    return meta


def _finalize_and_stage(catalog, job, total: TilePartial, prep=None, executor=None):
    """Stage 3 and the staging version it sizes: ``(finalized, staging path)``.

    ``prep``: :func:`workflow.lightstages.prepare_light` of the capture (light family), if computed;
    ``executor``: the run's (the light family's validation shares its workers).
    """
    cap = job.capture
    K, C = cap.n_lights, cap.channels
    if job.settings.light_family:
        fin = finalize_light(total, cap, job.settings, prep=prep, executor=executor)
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
    return fin, staging


def _projection(job, fin, staging_url: str):
    """The stage-4 function of the run's family and its constant argument."""
    bits = job.settings.coeff_bits
    if job.settings.light_family:
        return encode_tile, LightProjection(encoder=fin.encoder, bits=bits, scale=fin.scale, bias=fin.bias,
                                            staging_url=staging_url)
    return project_tile, Projection(basis=fin.basis, k=fin.k, bits=bits, scale=fin.scale, bias=fin.bias,
                                    staging_url=staging_url)


def _asset_meta(cap: CaptureInfo, job, fin) -> dict:
    """The non-tile fields of the asset (``catalog.store.finish_staging``)."""
    from paintlight.geometry import rig_kind

    light_dirs = cap.nominal_dirs()
    meta = {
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
    if job.settings.light_family:
        meta.update(light_meta(fin))
    else:
        res_mean, res_basis = fin.basis.for_asset(cap.n_lights, cap.channels, fin.k)
        meta.update(residual_mean=res_mean, residual_basis=res_basis if fin.k else None,
                    coeff_scale=fin.scale, coeff_bias=fin.bias)
    return meta


def _metrics(cap: CaptureInfo, job, total: TilePartial, fin, seconds: float) -> dict:
    """The version's ``metrics`` record: accuracy, time, counts, and the family's own figures."""
    K, C = cap.n_lights, cap.channels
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
    if job.settings.light_family:
        metrics.update(heldout_rms=fin.heldout_rms,
                       heldout_psnr=float(20 * np.log10(255.0 / max(fin.heldout_rms, 1e-9))),
                       representation=fin.choice["representation"], planes=fin.n_planes,
                       target_reached=fin.choice["target_reached"],
                       validation_pixels=fin.choice["validation_pixels"])
    else:
        metrics.update(model_rms=fin.model_rms, rms_by_components=fin.curve)
        if fin.heldout_rms is not None:
            metrics.update(heldout_rms=fin.heldout_rms,
                           heldout_psnr=float(20 * np.log10(255.0 / max(fin.heldout_rms, 1e-9))))
    return metrics


def _published_result(plan: CapturePlan, catalog, version: int, total: TilePartial, fin,
                      m: dict) -> CaptureResult:
    """The summary row of a capture just published as ``version`` with metrics ``m``."""
    cap = plan.capture
    light = plan.job.settings.light_family
    return CaptureResult(
        cap.id, "published", version=version, pixels=cap.n_pixels, seconds=m["fit_seconds"],
        fit_rms=fin.fit_rms, model_rms=None if light else fin.model_rms,
        bytes_per_pixel=catalog.get(cap.id, version).metrics.bytes_per_pixel,
        components=fin.n_planes if light else fin.k, tiles=total.n_tiles,
        tiles_fitted=total.n_fitted, tiles_reused=total.n_reused, kernel_seconds=total.kernel_seconds,
        tile_seconds=total.tile_seconds,
        run_key=plan.run_key,
        heldout_rms=m.get("heldout_rms"),
        representation=m.get("representation", plan.job.settings.model),
        target_reached=m.get("target_reached"),
    )


# ------------------------------------------------------------------------------------ a whole home


def find_captures(home: Path, ids=None) -> list[CaptureInfo]:
    """The complete ingested captures of a home (optionally only ``ids``), sorted by id."""
    from workflow.capture import capture_store_path, list_captures, select_ids

    known = select_ids(list_captures(home), ids, noun="ingested capture", listed="ingested", path=home)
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

        def report(r: CaptureResult, plan: CapturePlan) -> None:
            if r.status == "busy":
                note(f"{r.id}: skipped, another run holds {Path(plan.job.work_url) / 'lock'}")
            elif r.status == "published":
                extra = ""
                if r.tiles_reused:
                    extra = f", {r.tiles_reused} of {r.tiles} tiles reused from an interrupted run"
                if r.heldout_rms is not None:
                    note(f"{r.id}: published version {r.version} ({r.representation}, "
                         f"{r.components} planes, "
                         f"{r.bytes_per_pixel:g} B/px, held-out RMS {r.heldout_rms:.2f} grey levels "
                         f"(validation){extra})")
                else:
                    note(f"{r.id}: published version {r.version} ({r.components} components, "
                         f"fit RMS {r.fit_rms:.2f} grey levels{extra})")
                if r.target_reached is False:
                    note(f"{r.id}: the target RMS {settings.target_rms:g} was not reached within "
                         f"{settings.max_bytes_per_pixel:g} bytes per pixel; kept the most accurate "
                         f"representation found (held-out RMS {r.heldout_rms:.2f})")
            results.append(r)

        # on a cluster, the next capture's fit stage starts before this one is finished: its
        # tasks (a lower priority) run where this capture's leave a worker idle
        background = getattr(executor, "name", "serial") == "dask"
        in_flight: list[CaptureRun] = []
        last = time.perf_counter()

        def finish_oldest() -> None:
            nonlocal last
            run = in_flight.pop(0)
            report(run.finish(since=max(run.t0, last)), run.plan)
            last = time.perf_counter()

        try:
            for i, cap in enumerate(todo):
                try:
                    plan = make_plan(cap, settings, home)
                    started = begin_capture(plan, executor.prioritized(-i), catalog, progress,
                                            on_stage=on_stage, background=background)
                except Exception:
                    # the captures begun before this one are published first, as a run of one
                    # capture at a time would have published them before it came to this one
                    while in_flight:
                        finish_oldest()
                    raise
                if isinstance(started, CaptureResult):
                    report(started, plan)
                else:
                    in_flight.append(started)
                while len(in_flight) > (1 if background and i + 1 < len(todo) else 0):
                    finish_oldest()
        except BaseException:
            for run in in_flight:
                run.abandon()
            raise
    order = {c.id: i for i, c in enumerate(sorted(todo + [c for c, _ in done], key=lambda c: c.id))}
    return sorted(results, key=lambda r: order.get(r.id, 0))
