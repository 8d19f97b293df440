"""``workflow evaluate``: held-out accuracy, bytes per pixel, fit time, charts, stress sweeps.

Heavy imports (numpy work, matplotlib) happen inside the command, so ``workflow --help`` stays
instant.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from paintlight.errors import InputError

QUICK_METHODS = ("ptm", "hsh3", "paper", "auto")
QUICK_COMPONENTS = (0, "sel")
QUICK_MAX_PIXELS = 96 * 72
#: pixels a capture is scored on by default; larger captures are scored on a stated sample of
#: every s-th row and column (the evaluation holds the sample's stacks, residuals and renders in
#: memory: about 1 GB for 2 MP and 24 lights)
DEFAULT_SAMPLE_PIXELS = 2_000_000
QUICK_FIG12 = (0, 1, 2, 4, 8, 13)


def _progress(quiet: bool):
    start = time.perf_counter()

    def report(stage: str, done: int, total: int) -> None:
        if not quiet:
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
    help="Methods: ptm, hsh2, hsh3, diffuse, paper, auto (each with 0, 4 and the selected number "
    "of residual components), or exactly <model>+k<M> / <model>+sel. Default: all.",
)
@click.option(
    "--components",
    default="0,4,sel",
    show_default=True,
    metavar="LIST",
    help="Residual component settings for bare model names: counts and/or 'sel'.",
)
@click.option(
    "--target-rms",
    type=float,
    default=None,
    metavar="GREY",
    help="Target of the component selection (grey levels on training lights); default the "
    "residual module's default.",
)
@click.option(
    "--coeff-bits",
    type=click.Choice(["8", "16"]),
    default="8",
    show_default=True,
    help="Quantisation of the residual coefficient planes.",
)
@click.option(
    "--max-pixels",
    type=click.IntRange(100, None),
    default=None,
    metavar="N",
    help="Subsample each capture (every s-th row and column) to at most N pixels "
    f"(default {DEFAULT_SAMPLE_PIXELS:,}: a larger capture is scored on that stated sample, read "
    "band by band).",
)
@click.option("--only", multiple=True, metavar="ID", help="Evaluate only these captures of the collection.")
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
    help=f"Smoke run: at most {QUICK_MAX_PIXELS} pixels per capture, methods "
    f"{', '.join(QUICK_METHODS)} with 0 and the selected components, shorter sweeps "
    "(under a minute).",
)
@click.option("--quiet", is_flag=True, help="No progress lines.")
def evaluate(
    collection,
    out,
    holdout_every,
    methods,
    components,
    target_rms,
    coeff_bits,
    max_pixels,
    only,
    stress,
    stress_base,
    quick,
    quiet,
):
    """Score every method on held-out lights of every capture in COLLECTION.

    For each capture, every 6th light (indices 2, 8, 14, ...) is held out, each method is fitted on
    the others, the held-out directions are rendered from the in-memory asset (as `catalog
    render` would) and scored against the photographs: RMS grey levels, PSNR, SSIM, with bytes
    per pixel and fit seconds per megapixel. Writes results.json, results.csv,
    psnr_vs_bytes.png, psnr_vs_time.png and fig12_components.png into DIR.

    With --stress, synthetic sweeps (saturation, cast shadows, noise, number of lights, narrow
    spread, metal) are scored too; COLLECTION may then be omitted.
    """
    from workflow import evaluate as ev

    if collection is None and not stress:
        raise click.UsageError("give a COLLECTION folder (or --stress for the synthetic sweeps only)")
    if quick:
        methods = methods or QUICK_METHODS
        if components == "0,4,sel":
            components = ",".join(str(c) for c in QUICK_COMPONENTS)
        max_pixels = max_pixels or QUICK_MAX_PIXELS
    comps = [c for c in components.split(",") if c.strip()]
    try:
        specs = ev.parse_methods(methods or None, comps)
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"--components must be counts or 'sel', got {components!r}") from None
    out.mkdir(parents=True, exist_ok=True)
    report = _progress(quiet)
    written = {}
    if collection is not None:
        max_pixels = max_pixels or DEFAULT_SAMPLE_PIXELS
        # only the sample is read: a 100 MP capture never needs its whole stack in memory
        captures = ev.load_collection(collection, source="collection", only=only or None,
                                      max_pixels=max_pixels)
        for cap in captures:
            if cap.note:
                click.echo(f"{cap.id}: {cap.note}")
        result = ev.run_evaluation(
            captures,
            specs,
            holdout_every=holdout_every,
            coeff_bits=int(coeff_bits),
            max_pixels=max_pixels,
            fig12_components=QUICK_FIG12 if quick else ev.FIG12_COMPONENTS,
            target_rms=target_rms,
            progress=report,
        )
        argv = sys.argv[1:]
        result["command"] = " ".join(["workflow", *argv]) if argv[:1] == ["evaluate"] else None
        result["collection"] = str(collection)
        written.update(ev.write_outputs(result, out))
        for s in result["summary"]:
            line = f"{s['capture']}: best {s['best_method']} {s['best_psnr']:.2f} dB"
            if "best_classic" in s:
                line += f"; best classic {s['best_classic']} {s['best_classic_psnr']:.2f} dB"
            if "best_at_classic_bytes" in s:
                line += (
                    f"; at <= its bytes: {s['best_at_classic_bytes']} "
                    f"{s['margin_at_classic_bytes_db']:+.2f} dB"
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
