"""``workflow evaluate``: held-out accuracy, bytes per pixel, fit time, charts, stress sweeps.

Heavy imports (numpy work, matplotlib) happen inside the command, so ``workflow --help`` stays
instant.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

QUICK_METHODS = ("default", "ptm", "hsh3", "paper")
QUICK_SAMPLE_PIXELS = 96 * 72
QUICK_FIG12 = (0, 1, 2, 4, 8, 13)


def _progress(quiet: bool):
    start = time.perf_counter()
    last = {"stage": None}

    def report(stage: str, done: int, total: int) -> None:
        # one line per stage start (tile-by-tile progress of each run would flood the terminal)
        if quiet or stage == last["stage"]:
            return
        last["stage"] = stage
        click.echo(f"  [{time.perf_counter() - start:6.1f} s] {stage} ({done}/{total})", err=True)

    return report


@click.command("evaluate")
@click.argument("collection", required=False, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(path_type=Path),
    metavar="DIR",
    help="Folder for results.json, results.csv and the charts (created).",
)
@click.option(
    "--holdout-every",
    default=6,
    show_default=True,
    type=click.IntRange(2, None),
    help="Hold out every N-th light, starting at index 2 (the shared protocol).",
)
@click.option(
    "--methods",
    multiple=True,
    metavar="M[,M...]",
    help="Comma list of `default` (exactly the settings of `workflow run`), --model names, "
    "<model>+k<M> (--components M) and <model>+thorough (--search thorough). Default: default and "
    "every --model name.",
)
@click.option(
    "--sample-pixels",
    type=click.IntRange(1, None),
    default=None,
    metavar="N",
    help="Score each capture on a uniform grid of at most N pixels (default 1000000; "
    "smaller captures are scored on every pixel).",
)
@click.option("--only", multiple=True, metavar="ID", help="Evaluate only these captures of the collection.")
@click.option(
    "--drop-below-horizon",
    is_flag=True,
    help="Leave out lights with z <= 0, as `workflow ingest --drop-below-horizon` does.",
)
@click.option("--no-fig12", is_flag=True, help="Skip the Figure 12 curve (paper model, residual components).")
@click.option(
    "--stress", is_flag=True, help="Also run the synthetic stress sweeps (stress.json/.csv, stress_*.png)."
)
@click.option(
    "--stress-base",
    type=click.Choice(["dome", "oil"]),
    default="dome",
    show_default=True,
    help="Synthetic capture the stress sweeps start from.",
)
@click.option(
    "--quick",
    is_flag=True,
    help=f"Smoke run: methods {', '.join(QUICK_METHODS)} (those that exist), at most "
    f"{QUICK_SAMPLE_PIXELS} scored pixels per capture, a short Figure 12, shorter sweeps.",
)
@click.option("--quiet", is_flag=True, help="No progress lines.")
def evaluate(
    collection,
    out,
    holdout_every,
    methods,
    sample_pixels,
    only,
    drop_below_horizon,
    no_fig12,
    stress,
    stress_base,
    quick,
    quiet,
):
    """Score methods on held-out lights of every capture in COLLECTION, on the pipeline's own path.

    For each capture, every 6th light (indices 2, 8, 14, ...) is held out; the other lights are
    ingested into a temporary home as `workflow ingest` does, and each method is fitted and
    published there as `workflow run --serial` does. The published asset is rendered at the
    held-out lights (as `catalog render` does) and scored against the photographs: RMS grey levels,
    PSNR, SSIM, with the record's bytes per pixel and fit seconds. Writes results.json,
    results.csv, psnr_vs_bytes.png, psnr_vs_time.png and fig12_components.png into DIR.

    With --stress, synthetic sweeps (saturation, cast shadows, noise, number of lights, narrow
    spread, metal) are scored too; COLLECTION may then be omitted.
    """
    from workflow import evaluate as ev
    from workflow import evaluate_report as rep

    if collection is None and not stress:
        raise click.UsageError("give a COLLECTION folder (or --stress for the synthetic sweeps only)")
    if quick and not methods:
        methods = [",".join(m for m in QUICK_METHODS if m == "default" or m in ev.models())]
    specs = ev.parse_methods(list(methods) or None)
    if sample_pixels is None:
        sample_pixels = QUICK_SAMPLE_PIXELS if quick else ev.DEFAULT_SAMPLE_PIXELS
    sources = []
    if collection is not None:  # every bad input is found before anything is written
        sources = ev.collection_sources(collection, "collection", only or None, drop_below_horizon)
        for src in sources:
            ev.split_capture(src, holdout_every)
    out.mkdir(parents=True, exist_ok=True)
    report = _progress(quiet)
    written = {}
    if sources:
        result = ev.run_evaluation(
            sources,
            specs,
            holdout_every=holdout_every,
            sample_pixels=sample_pixels,
            fig12_components=None if no_fig12 else (QUICK_FIG12 if quick else ev.FIG12_COMPONENTS),
            progress=report,
        )
        argv = sys.argv[1:]
        result["command"] = " ".join(["workflow", *argv]) if argv[:1] == ["evaluate"] else None
        result["collection"] = str(collection)
        written.update(rep.write_outputs(result, out))
        for c in result["captures"]:
            click.echo(f"{c['id']}: scored on {c['scored_on']}")
        for s in result["summary"]:
            line = f"{s['capture']}: best {s['best_method']} {s['best_psnr']:.2f} dB"
            if s["default_psnr"] is not None:
                line += f"; default {s['default_psnr']:.2f} dB at {s['default_bytes_per_pixel']:.0f} B/px"
            for mg in s["margins"]:
                if mg["margin_db"] is not None:
                    line += (
                        f"; vs best classic <= {mg['budget']:g} B/px ({mg['best_classic']}) "
                        f"{mg['margin_db']:+.2f} dB"
                    )
            click.echo(line)
        for r in result["results"]:
            if r["error"]:
                click.echo(f"{r['capture']}: {r['method']} failed: {r['error']}")
    if stress:
        from workflow import evaluate_stress as st

        sres = st.run_stress(
            specs,
            base=stress_base,
            quick=quick,
            width=48 if quick else 64,
            height=36 if quick else 48,
            holdout_every=holdout_every,
            progress=report,
        )
        written.update(st.write_stress(sres, out))
        for sweep, rates in sres["failure_rates"].items():
            worst = ", ".join(f"{m} {r:.0%}" for m, r in rates.items() if r > 0) or "none"
            click.echo(f"stress {sweep}: failures {worst}")
    click.echo(f"evaluate: wrote {', '.join(sorted(p.name for p in written.values()))} to {out}")
