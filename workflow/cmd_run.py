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

from workflow.pipeline import DEFAULT_MAX_BYTES
from workflow.pipeline import MODELS as MODEL_CHOICES


@contextlib.contextmanager
def make_executor(serial: bool, workers: int, scheduler: str | None):
    """The executor for the run: serial, an existing cluster, or a LocalCluster made here."""
    from workflow.pipeline import DaskExecutor, SerialExecutor

    if serial:
        yield SerialExecutor()
        return
    from distributed import Client, LocalCluster

    if scheduler:
        import dask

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
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        # one thread per worker for numba too (distributed pins the BLAS pools, not numba's)
        env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"},
    )
    client = Client(cluster)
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
    foot = f"{len(results)} captures, {published} published, {pixels:,} pixels fitted in {seconds:.1f} s{rate}"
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


@click.command("run")
@home_option
@click.option("--workers", type=click.IntRange(1, 1024), default=2, show_default=True,
              help="worker processes of the local Dask cluster (one thread each)")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="use an existing Dask cluster (tcp://host:port) instead of a local one")
@click.option("--serial", is_flag=True, help="run the same stages in this process, without Dask")
@click.option("--model", type=click.Choice(MODEL_CHOICES), default="auto", show_default=True,
              help="representation: auto chooses per painting by held-out validation (README, 'Models')")
@click.option("--components", type=click.IntRange(0, 4096), default=None,
              help="exactly K coefficient planes (auto, lightpca, rbf) or residual components (paper, diffuse)")
@click.option("--target-rms", type=float, default=None, metavar="X",
              help="the fewest bytes whose held-out RMS (grey levels, validated on training lights) is <= X; "
                   "paper/diffuse: training-light RMS of the residual (default 2.0)")
@click.option("--max-bytes-per-pixel", type=float, default=DEFAULT_MAX_BYTES, show_default=True, metavar="B",
              help="the byte budget auto and lightpca choose within")
@click.option("--tile", type=click.IntRange(8, 8192), default=None,
              help="tile edge in pixels (default: the capture's chunk size)")
@click.option("--coeff-bits", type=click.Choice(["8", "16"]), default="8", show_default=True,
              help="precision of the residual coefficient planes")
@click.option("--silent", is_flag=True, help="no progress or notes (the summary still prints)")
@click.option("--json", "as_json", is_flag=True, help="print the summary as JSON on stdout")
def run(home, workers, scheduler, serial, model, components, target_rms, max_bytes_per_pixel, tile, coeff_bits,
        silent, as_json):
    """Fit every ingested capture whose inputs or settings changed, and publish its asset.

    Captures whose capture revision and settings are already published are skipped (and said so).
    A run killed part way reuses the tiles it finished when run again, and publishes once.
    """
    from workflow.pipeline import Settings, find_captures, pending, run_home
    from workflow.progress import make_progress

    if serial and scheduler:
        raise InputError("--serial and --scheduler exclude each other")
    if components is not None and target_rms is not None:
        raise InputError("give --components or --target-rms, not both")
    t0 = time.perf_counter()
    home = resolve_home(home).resolve()
    settings = Settings(model=model, components=components, target_rms=target_rms, tile=tile,
                        coeff_bits=int(coeff_bits), max_bytes_per_pixel=float(max_bytes_per_pixel))
    captures = find_captures(home)
    if not captures:
        raise InputError(
            "no ingested captures here: run `workflow ingest COLLECTION --home DIR` first",
            path=str(home / "captures"),
        )
    reporter = make_progress(silent or as_json)

    from catalog.api import Catalog

    with Catalog(home) as catalog:
        todo, done = pending(home, settings, catalog, captures)
    if not todo:
        results = run_home(home, settings, None, reporter, captures=captures, note=reporter.note)
        reporter.note(f"nothing to do: all {len(done)} captures are up to date")
    else:
        with make_executor(serial, workers, scheduler) as executor, reporter:
            results = run_home(home, settings, executor, reporter, captures=captures, note=reporter.note)
    seconds = time.perf_counter() - t0
    if as_json:
        click.echo(json.dumps({
            "home": str(home),
            "seconds": seconds,
            "published": sum(r.status == "published" for r in results),
            "up_to_date": sum(r.status == "up to date" for r in results),
            "busy": sum(r.status == "busy" for r in results),
            "captures": [{**r.to_dict(), "pixels_per_second": r.pixels_per_second} for r in results],
        }, indent=2))
    else:
        print_summary(results, seconds, sys.stdout.isatty())
