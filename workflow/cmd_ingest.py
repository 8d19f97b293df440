"""``workflow ingest COLLECTION``: validate every capture, then tile the valid ones into zarr."""

from __future__ import annotations

import sys

import click

from catalog.cliutil import home_option, resolve_home


@click.command("ingest")
@click.argument("collection", type=click.Path(file_okay=False, path_type=str))
@home_option
@click.option(
    "--tile",
    default=256,
    show_default=True,
    type=int,
    help="Tile edge in pixels (chunks are T x T x lights).",
)
@click.option(
    "--max-pixels",
    default=None,
    type=int,
    help="Refuse images above this many pixels (default $PAINTLIGHT_MAX_PIXELS or 250 million).",
)
@click.option(
    "--drop-below-horizon",
    is_flag=True,
    help="Leave out lights with z <= 0 (a dome's horizon ring) instead of refusing the capture.",
)
@click.option(
    "--calibrate",
    is_flag=True,
    help="Calibrate captures without a .lp from the reflective sphere in their photographs first.",
)
def ingest(collection, home, tile, max_pixels, drop_below_horizon, calibrate):
    """Validate every capture of COLLECTION and tile it into $PAINTLIGHT_HOME/captures/<id>.zarr.

    Every capture is checked before anything is written; a bad capture gets one error line and no
    store, the good ones are still ingested, and the exit status is 2 if any capture was bad.
    Re-ingesting unchanged input does nothing.
    """
    from workflow.allocator import tune_allocator
    from workflow.imageio import max_pixels_limit
    from workflow.ingest import check_tile, ingest_collection

    tune_allocator()  # tile stacks and their encoded chunks reuse heap memory, tile after tile
    check_tile(tile)
    max_pixels_limit(max_pixels)  # a bad limit is a usage error before any work
    home_dir = resolve_home(home)

    def report(r):
        if r.status == "error":
            click.echo(f"error: {r.id}: {r.message}", err=True)
        else:
            click.echo(f"{r.id}: {r.message}")

    results = ingest_collection(
        collection, home_dir, tile=tile, max_pixels=max_pixels, report=report,
        drop_below_horizon=drop_below_horizon, calibrate=calibrate,
    )
    bad = [r for r in results if not r.ok]
    good = len(results) - len(bad)
    click.echo(f"{good} capture(s) ingested or up to date, {len(bad)} with errors; home {home_dir}")
    if bad:
        sys.exit(2)
