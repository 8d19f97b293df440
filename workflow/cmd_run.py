"""``workflow run``: fit every ingested capture that changed and publish its asset version.

Dask is imported inside the command (``workflow --help`` stays instant). By default the command
starts a ``distributed.LocalCluster`` of ``--workers`` processes with one thread each and shuts
it down at the end; ``--scheduler tcp://host:port`` uses an existing cluster instead (whose
workers must see ``--home`` at the same absolute path); ``--serial`` runs the same stages in this
process without Dask.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time

import click

from catalog.cliutil import home_option, resolve_home
from paintlight.errors import InputError
from workflow.allocator import WORKER_MALLOC, tune_allocator
from workflow.choices import DEFAULT_MAX_BYTES, SEARCHES
from workflow.choices import MODELS as MODEL_CHOICES

#: below this many pixels to fit, and without --workers / --scheduler, the run stays in this process
SERIAL_BELOW_PIXELS = 2_000_000

#: modules every local worker imports as it starts (distributed's worker preload), so that the
#: first tile waits for none of them; the paper model's kernels load from numba's cache on first use
WORKER_PRELOAD = ("workflow.lightstages", "workflow.stages", "catalog.store", "paintlight.lightbasis",
                  "paintlight.quantize", "paintlight.residual")

#: what the fork server the workers are forked from imports once for all of them
#: (:mod:`workflow.workerstart`): distributed, zarr (0.24 s, which the first tile read imported) and
#: the pipeline's modules
FORK_SERVER_PRELOAD = ("distributed", "zarr", *WORKER_PRELOAD)


#: distributed's monitoring of the local cluster, relaxed where it is left at distributed's default
#: (``key: (default, ours)``): the dashboard's statistical profiler sampling each worker's task
#: thread every 10 ms, the nannies' memory poll every 100 ms, the system monitor every 500 ms, the
#: event-loop watchdog every 20 ms. On an idle 2-worker cluster they took 2.5 % of a core in this
#: process and 4.3 % in the workers, relaxed 1.0 % and 1.0 %; four alternating pairs of 16 MP runs
#: on 2 workers took 10.7 s against 11.6 s on average, every pair faster. A value the user set
#: in their dask configuration is left alone.
RELAXED_MONITORING = {
    "distributed.worker.profile.enabled": (True, False),
    "distributed.worker.memory.monitor-interval": ("100ms", "1s"),
    "distributed.admin.system-monitor.interval": ("500ms", "2s"),
    "distributed.admin.tick.interval": ("20ms", "200ms"),
}


def local_cluster_config() -> dict:
    """The dask configuration :func:`_local_cluster` starts its cluster under."""
    import dask

    # read by glibc when a worker process starts, so set before it is spawned (the nanny's
    # pre-spawn environment), not in `env` (set inside the worker once it runs)
    config = {f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in WORKER_MALLOC.items()}
    for key, (default, ours) in RELAXED_MONITORING.items():
        if dask.config.get(key, default) == default:
            config[key] = ours
    return config


def _local_cluster(workers: int):
    """A LocalCluster of ``workers`` one-thread processes and its client: ``(cluster, client)``.

    Started under :func:`local_cluster_config`: the nannies pass the configuration on to their
    workers, and the scheduler and the nannies live in this process. The workers are forked from
    :mod:`workflow.workerstart`'s server if :func:`early_local_cluster` started it and it is usable
    (:func:`_start_method`), otherwise spawned. A worker the nanny restarts later (after a crash) is
    spawned: the start method is read as each process starts, and only this start sets it.
    """
    import dask
    from distributed import Client, LocalCluster

    from workflow.workerstart import WORKER_THREADS

    with dask.config.set(local_cluster_config()), dask.config.set(_start_method()):
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            # any free port: None does not turn distributed's HTTP server off, it takes 8787, and on a
            # shared machine where another cluster holds 8787 that is a warning on every run
            dashboard_address=":0",
            # one thread per worker for numba too (distributed pins the BLAS pools, not numba's);
            # the fork server starts with the same values (workerstart.WORKER_THREADS)
            env={k: WORKER_THREADS[k] for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS")},
            preload=list(WORKER_PRELOAD),
        )
        try:
            return cluster, Client(cluster)
        except BaseException:
            cluster.close()
            raise


def _start_method() -> dict:
    """The workers' start method: forked from :mod:`workflow.workerstart`'s server where it is usable.

    Only where the user's dask configuration leaves distributed's default ("spawn"), and while the
    server's environment is the one a nanny would give a spawned worker now.
    """
    import dask

    from workflow import workerstart

    key = "distributed.worker.multiprocessing-method"
    if dask.config.get(key) != "spawn":
        return {}
    pre_spawn = workerstart.pre_spawn_environment(dask.config.get("distributed.nanny.pre-spawn-environ"))
    return {key: "forkserver"} if workerstart.usable(pre_spawn) else {}


@contextlib.contextmanager
def early_local_cluster(workers: int | None):
    """Start the local cluster of ``workers`` now, in a thread; yields its future (None: no cluster).

    The future's result is ``(cluster, client)``. Starting the worker processes (0.5-1 s: the
    scheduler, and a fork server that imports distributed, zarr and the pipeline's modules once for
    every worker, :mod:`workflow.workerstart`) then overlaps with what the command does before it
    fits anything: finding the captures, what of them is to fit, and the first capture's plan.
    The cluster is closed on leaving, used or not.
    """
    if workers is None:
        yield None
        return
    from concurrent.futures import ThreadPoolExecutor

    from workflow import workerstart

    # the workers' fork server first: it imports their modules while this process imports its own
    workerstart.start(FORK_SERVER_PRELOAD)
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="start-cluster")
    future = pool.submit(_local_cluster, workers)
    pool.shutdown(wait=False)
    try:
        yield future
    finally:
        try:
            cluster, client = future.result()
        except Exception:  # the start's error surfaced where the cluster was used (or nothing used it)
            cluster = None
        if cluster is not None:
            client.close()
            cluster.close()


def _client_future(early):
    """A future of the client alone, from :func:`early_local_cluster`'s ``(cluster, client)`` future."""
    from concurrent.futures import Future

    client = Future()

    def resolve(done) -> None:
        try:
            client.set_result(done.result()[1])
        except BaseException as exc:  # the start's error, raised where the client is first used
            client.set_exception(exc)

    early.add_done_callback(resolve)
    return client


@contextlib.contextmanager
def make_executor(serial: bool, workers: int, scheduler: str | None, early=None):
    """The executor for the run: serial, an existing cluster, or a local cluster.

    ``early`` is :func:`early_local_cluster`'s future, if the local cluster was started already
    (it is closed there, and the executor waits for it on first use); otherwise one is made here
    and closed on leaving.
    """
    from workflow.executors import DaskExecutor, SerialExecutor

    if serial:
        yield SerialExecutor()
        return
    if scheduler:
        import dask
        from distributed import Client

        timeout = dask.config.get("distributed.comm.timeouts.connect")
        try:
            client = Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError) as exc:
            raise InputError(
                f"cannot reach the Dask scheduler at {scheduler} within {timeout} ({type(exc).__name__})"
            ) from None
        try:
            if not client.scheduler_info(n_workers=-1)["workers"]:
                client.wait_for_workers(1, timeout=30)
            yield DaskExecutor(client)
        finally:
            client.close()
        return
    if early is not None:
        yield DaskExecutor(_client_future(early))
        return
    cluster, client = _local_cluster(workers)
    try:
        yield DaskExecutor(client)
    finally:
        client.close()
        cluster.close()


def _fmt(v, spec: str, none: str = "-") -> str:
    return none if v is None else format(v, spec)


def summary_rows(results) -> list[list[str]]:
    rows = []
    for r in results:
        rows.append([
            r.id,
            r.status,
            f"{r.pixels:,}",
            _fmt(r.seconds if r.status == "published" else None, ".1f"),
            _fmt(r.pixels_per_second, ",.0f"),
            _fmt(r.heldout_rms, ".2f"),
            _fmt(r.fit_rms, ".2f"),
            _fmt(r.bytes_per_pixel, ".1f"),
            _fmt(r.components, "d"),
            _fmt(r.version, "d"),
            f"{r.tiles_fitted}/{r.tiles}" + (f" ({r.tiles_reused} reused)" if r.tiles_reused else "")
            if r.status == "published" else "-",
        ])
    return rows


HEADERS = ["capture", "status", "pixels", "seconds", "pixels/s", "held-out RMS", "fit RMS", "bytes/px",
           "planes", "version", "tiles fitted"]


def print_summary(results, seconds: float, tty: bool) -> None:
    rows = summary_rows(results)
    published = sum(r.status == "published" for r in results)
    pixels = sum(r.pixels for r in results if r.status == "published")
    rate = f" ({pixels / seconds:,.0f} pixels/s)" if pixels and seconds > 0 else ""
    foot = (f"{len(results)} captures, {published} published, {pixels:,} pixels fitted in "
            f"{seconds:.1f} s{rate}")
    if tty:
        from rich.console import Console
        from rich.table import Table

        table = Table(title="workflow run", caption=foot)
        for i, h in enumerate(HEADERS):
            table.add_column(h, justify="left" if i < 2 else "right")
        for row in rows:
            table.add_row(*row)
        Console().print(table)
        return
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(HEADERS)]
    click.echo("  ".join(h.ljust(w) for h, w in zip(HEADERS, widths, strict=True)).rstrip())
    for row in rows:
        click.echo("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    click.echo(foot)


def check_flag_conflicts(ctx, serial: bool, scheduler, components, target_rms) -> None:
    """Refuse flag combinations where one flag would silently override the other.

    ``--workers`` has a default, so only a ``--workers`` typed on the command line (or set
    through click's default map) counts as given.
    """
    workers_given = ctx.get_parameter_source("workers") not in (
        click.core.ParameterSource.DEFAULT, None)
    if serial and scheduler:
        raise InputError("--serial and --scheduler exclude each other: --serial runs without Dask")
    if serial and workers_given:
        raise InputError("--serial and --workers exclude each other: --serial runs in this process, "
                         "without worker processes")
    if scheduler and workers_given:
        raise InputError("--scheduler and --workers exclude each other: the existing cluster at "
                         f"{scheduler} already has its workers")
    if components is not None and target_rms is not None:
        raise InputError("--components and --target-rms exclude each other: --components K keeps "
                         "exactly K components, --target-rms X chooses how many")


def set_aside_older_matches(catalog, captures, settings, note):
    """Drop the captures an older version already fitted with these settings; their summary rows.

    Returns ``(captures to pass on, results for the dropped ones)``.
    """
    from workflow.pipeline import CaptureResult, older_matches

    matches = older_matches(catalog, captures, settings)
    dropped = {cap.id for cap, _, _ in matches}
    rows = []
    for cap, v, latest in matches:
        note(f"{cap.id}: version {v} already has this capture revision and these settings (the latest, "
             f"version {latest}, has others): nothing fitted; `catalog show {cap.id} --version {v}` reads "
             f"it, `workflow run --refit {cap.id}` publishes it again as the latest")
        rows.append(CaptureResult(cap.id, "matches older", version=v, pixels=cap.n_pixels))
    return [c for c in captures if c.id not in dropped], rows


@click.command("run")
@click.argument("ids", nargs=-1, metavar="[ID]...")
@home_option
@click.option("--workers", type=click.IntRange(1, 1024), default=2, show_default=True,
              help="worker processes of the local Dask cluster (one thread each)")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="use an existing Dask cluster (tcp://host:port) instead of a local one")
@click.option("--serial", is_flag=True, help="run the same stages in this process, without Dask")
@click.option("--model", type=click.Choice(MODEL_CHOICES), default="auto", show_default=True,
              help="representation: auto chooses per painting by held-out validation (README, 'Models')")
@click.option("--components", type=click.IntRange(0, 4096), default=None,
              help="exactly K coefficient planes (auto, lightpca, rbf) or residual components "
                   "(paper, diffuse)")
@click.option("--target-rms", type=float, default=None, metavar="X",
              help="the fewest bytes whose held-out RMS (grey levels, validated on training lights) is <= X; "
                   "paper/diffuse: training-light RMS of the residual (default 2.0)")
@click.option("--max-bytes-per-pixel", type=float, default=DEFAULT_MAX_BYTES, show_default=True, metavar="B",
              help="the byte budget auto and lightpca choose within")
@click.option("--tile", type=click.IntRange(8, 8192), default=None,
              help="tile edge in pixels (default: the capture's chunk size)")
@click.option("--coeff-bits", type=click.Choice(["8", "16"]), default="8", show_default=True,
              help="precision of the residual coefficient planes")
@click.option("--search", type=click.Choice(SEARCHES), default=SEARCHES[0], show_default=True,
              help="paper, diffuse: how hard each pixel is searched; thorough is the slower search "
                   "of earlier versions (README, 'Models')")
@click.option("--silent", is_flag=True, help="no progress or notes (the summary still prints)")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON on stdout")
@click.option("--refit", is_flag=True,
              help="fit again a capture whose older version has these settings, as a new latest version")
@click.pass_context
def run(ctx, ids, home, workers, scheduler, serial, model, components, target_rms, max_bytes_per_pixel, tile,
        coeff_bits, search, silent, as_json, refit):
    """Fit the ingested captures ID... (default: all) whose inputs or settings changed; publish each.

    A capture whose latest version has its capture revision and these settings is up to date and
    not fitted. One whose older version has them is not fitted either (that would duplicate the
    older version): the run names that version, and --refit publishes the copy as the latest.
    A run killed part way reuses the tiles it finished when run again, and publishes once.
    """
    check_flag_conflicts(ctx, serial, scheduler, components, target_rms)
    t0 = time.perf_counter()
    tune_allocator()
    workers_given = ctx.get_parameter_source("workers") not in (click.core.ParameterSource.DEFAULT, None)
    # --workers N asks for the cluster whatever there is to fit: it starts while the captures are
    # found, and closes when the command ends (click closes the resource with the context)
    early = ctx.with_resource(early_local_cluster(workers if workers_given and not scheduler else None))
    from workflow.pipeline import find_captures, pending, run_home
    from workflow.plan import Settings
    from workflow.progress import make_progress

    home = resolve_home(home).resolve()
    settings = Settings(model=model, components=components, target_rms=target_rms, tile=tile,
                        coeff_bits=int(coeff_bits), max_bytes_per_pixel=float(max_bytes_per_pixel),
                        search=search)
    captures = find_captures(home, ids)
    if not captures:
        raise InputError(
            "no ingested captures here: run `workflow ingest COLLECTION --home DIR` first",
            path=str(home / "captures"),
        )
    reporter = make_progress(silent or as_json)

    from catalog.api import Catalog

    with Catalog(home) as catalog:
        set_aside = []
        if not refit:
            captures, set_aside = set_aside_older_matches(catalog, captures, settings, reporter.note)
        todo, done = pending(home, settings, catalog, captures)
    if not todo:
        results = run_home(home, settings, None, reporter, captures=captures, note=reporter.note)
        reporter.note(f"nothing to fit: {len(done)} up to date, {len(set_aside)} matching an older version")
    else:
        from threadpoolctl import threadpool_limits

        pixels = sum(c.n_pixels for c in todo)
        if not (serial or scheduler or workers_given) and pixels < SERIAL_BELOW_PIXELS:
            # starting a cluster costs seconds that a small collection never wins back
            serial = True
            reporter.note(f"{pixels:,} pixels to fit: fitting in this process, without a Dask cluster "
                          f"(--workers N starts one anyway)")
        if early is None and not (serial or scheduler):
            # the local cluster starts now, while the first capture's plan is made
            early = ctx.with_resource(early_local_cluster(workers))
        # one BLAS thread in this process, as in every Dask worker: its matrices are small
        # (statistics of one tile, a few hundred features) and a second thread that waits for a
        # busy core made the serial run several times slower on a loaded machine
        with make_executor(serial, workers, scheduler, early) as executor, reporter, \
                threadpool_limits(limits=1, user_api="blas"):
            results = run_home(home, settings, executor, reporter, captures=captures, note=reporter.note)
    results = sorted(results + set_aside, key=lambda r: r.id)
    seconds = time.perf_counter() - t0
    if as_json:
        click.echo(json.dumps({
            "home": str(home),
            "seconds": seconds,
            "published": sum(r.status == "published" for r in results),
            "up_to_date": sum(r.status == "up to date" for r in results),
            "busy": sum(r.status == "busy" for r in results),
            "matches_older": sum(r.status == "matches older" for r in results),
            "captures": [{**r.to_dict(), "pixels_per_second": r.pixels_per_second} for r in results],
        }, indent=2))
    else:
        print_summary(results, seconds, sys.stdout.isatty())
