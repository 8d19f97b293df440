"""``make evaluate``: regenerate docs/evaluation.md, the evidence behind paintlight's claims.

Runs the held-out evaluation (:mod:`workflow.evaluate`, every method on the pipeline's own path:
ingest, ``run_home``, render of the published asset) on the synthetic collection
(``paintlight.synth.make_collection``, written as ``workflow synth`` writes it) and on the real
captures in ``../shared/data/realrti`` (results only: the photographs never enter the
repository), then the stress sweeps (:mod:`workflow.evaluate_stress`), and writes

- ``docs/figures/evaluation/``: ``results.json``, ``results.csv``, ``stress.json``, ``stress.csv``,
  ``psnr_vs_bytes.png``, ``psnr_vs_time.png``, ``fig12_components.png``, ``stress_<sweep>.png``;
- ``docs/evaluation.md``: the tables, the charts, the command, the machine, and a reading of the
  numbers generated from them (every sentence that states a number or an ordering is computed
  from this run's results, so the page cannot drift from the data).

Usage: ``python -m bench.evaluation_record [--quick] [--methods M,...] [--no-real] [--no-synthetic]
[--no-stress] [--full-stress] [--sample-pixels N] [--synth-size W H] [--from-json]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the real captures: $PAINTLIGHT_REALRTI, else ../shared/data/realrti next to the repository
REALRTI = Path(os.environ.get("PAINTLIGHT_REALRTI") or REPO / ".." / "shared" / "data" / "realrti")
#: what the RealRTI folders hold (from its SOURCE.md; the folders carry no capture.toml)
REAL_TITLES = {
    "item5": ("canvas painting (fattori), handheld light", "oil on canvas"),
    "item6": ("canvas painting (marina), light dome", "oil on canvas"),
    "item7": ("relief on clay (leaf), light dome", "clay relief"),
    "item10": ("coin, light dome", "metal"),
}
DOCS = REPO / "docs"
FIG = DOCS / "figures" / "evaluation"


def _f(v, nd=2, dash="-"):
    if v is None:
        return dash
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{nd}f}"


def _table(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _rows_of(result, capture):
    return [r for r in result["results"] if r["capture"] == capture]


def _row(rows, method):
    return next((r for r in rows if r["method"] == method and r["heldout_psnr"] is not None), None)


def why_lose(rows: list[dict], default: dict, classic: dict, cap: dict) -> list[str]:
    """Measured facts that explain a loss of the default against a classic method (no guesses)."""
    facts = []
    if default["train_rms"] is not None and classic["train_rms"] is not None:
        if default["train_rms"] > classic["train_rms"]:
            facts.append(
                f"it fits even the captured lights worse ({default['train_rms']:.2f} against "
                f"{classic['train_rms']:.2f} grey levels RMS on the training lights): the representation "
                "lacks "
                "the freedom this capture needs"
            )
        else:
            gd = default["heldout_rms"] / max(default["train_rms"], 1e-9)
            gc = classic["heldout_rms"] / max(classic["train_rms"], 1e-9)
            facts.append(
                f"it fits the captured lights as well or better ({default['train_rms']:.2f} against "
                f"{classic['train_rms']:.2f} grey levels) but generalises worse to lights between them "
                f"(held-out / training RMS {gd:.2f} against {gc:.2f})"
            )
    paper, diffuse = _row(rows, "paper"), _row(rows, "diffuse")
    if default.get("lobe_frac") and paper and diffuse and paper["heldout_psnr"] < diffuse["heldout_psnr"]:
        facts.append(
            f"the specular lobe (on {default['lobe_frac']:.0%} of the default's pixels) does not pay here: "
            f"`paper` {paper['heldout_psnr']:.2f} dB is below `diffuse` {diffuse['heldout_psnr']:.2f} dB"
        )
    if cap.get("heldout_saturated_frac", 0) > 0.01:
        facts.append(f"{cap['heldout_saturated_frac']:.1%} of the held-out samples are clipped")
    return facts


def losses(result: dict) -> list[str]:
    """The 'where we lose, and why' sentences, from the numbers of this run.

    Per capture: each budget the default does not meet, each budget where a classic method within
    it beats the default, and, at any storage, a classic method that beats the default.
    """
    from workflow.evaluate import CLASSIC

    out = []
    caps = {c["id"]: c for c in result["captures"]}
    for s in result["summary"]:
        rows = _rows_of(result, s["capture"])
        default = _row(rows, "default")
        if default is None:
            continue
        cap = f"`{s['capture']}`"
        over = [m["budget"] for m in s["margins"] if not m["default_within"]]
        if over:
            out.append(
                f"{cap}: the default stores {default['bytes_per_pixel']:.0f} B/px, over the "
                + " and ".join(f"{b:g}" for b in over)
                + " B/px budget"
                + ("s" if len(over) > 1 else "")
                + "."
            )
        for m in s["margins"]:
            if m["best_classic"] is None or not m["default_within"] or m["margin_db"] >= 0:
                continue
            classic = _row(rows, m["best_classic"])
            facts = why_lose(rows, default, classic, caps.get(s["capture"], {}))
            out.append(
                f"{cap}, <= {m['budget']:g} B/px: `{m['best_classic']}` ({m['best_classic_psnr']:.2f} dB, "
                f"{m['best_classic_bytes_per_pixel']:.0f} B/px) is {-m['margin_db']:.2f} dB above the default"
                + (": " + "; ".join(facts) if facts else "")
                + "."
            )
        classics = [r for r in rows if r["method"] in CLASSIC and r["heldout_psnr"] is not None]
        if not any(m["best_classic"] for m in s["margins"]) and classics:
            small = min(classics, key=lambda r: r["bytes_per_pixel"])
            out.append(
                f"{cap}: no classic method stores <= {max(m['budget'] for m in s['margins']):g} B/px in this "
                f"run (the smallest, `{small['method']}`, stores {small['bytes_per_pixel']:.0f} B/px)."
            )
        best = max(classics, key=lambda r: r["heldout_psnr"], default=None)
        if best is not None and best["heldout_psnr"] > default["heldout_psnr"]:
            facts = why_lose(rows, default, best, caps.get(s["capture"], {}))
            gap = best["heldout_psnr"] - default["heldout_psnr"]
            out.append(
                f"{cap}, at any storage: `{best['method']}` ({best['heldout_psnr']:.2f} dB, "
                f"{best['bytes_per_pixel']:.0f} B/px) is {gap:.2f} dB "
                f"above the default ({default['heldout_psnr']:.2f} dB, {default['bytes_per_pixel']:.0f} B/px)"
                + (": " + "; ".join(facts) if facts else "")
                + "."
            )
        others = [r for r in rows if r["method"] not in CLASSIC and r["method"] != "default"
                  and r["heldout_psnr"] is not None and r["heldout_psnr"] > default["heldout_psnr"]]
        top = max(others, key=lambda r: r["heldout_psnr"], default=None)
        if top is not None:
            gap = top["heldout_psnr"] - default["heldout_psnr"]
            budget = max((m["budget"] for m in s["margins"]), default=None)
            over = budget is not None and top["bytes_per_pixel"] > budget
            out.append(
                f"{cap}: `{top['method']}` ({top['heldout_psnr']:.2f} dB, "
                f"{top['bytes_per_pixel']:.0f} B/px) is {gap:.2f} dB above the default"
                + (f"; it stores more than the {budget:g} B/px the default chooses within, so `auto` "
                   "does not consider it" if over else "")
                + (f" (it keeps a specular lobe on {100 * top['lobe_frac']:.0f} % of the pixels)"
                   if top.get("lobe_frac") is not None else "")
                + "."
            )
    return out


def write_markdown(result: dict, stress: dict | None, path: Path, *, argv, seconds: float, skipped) -> Path:
    m = result["machine"]
    p = result["protocol"]
    lines = [
        "# Evaluation: accuracy on held-out lights, storage, fit time, stability",
        "",
        "Generated by `make evaluate` (`.venv/bin/python -m bench.evaluation_record"
        + (" " + " ".join(argv) if argv else "")
        + "`); do not edit by hand.",
        f"Run {result['started']} in {seconds:.0f} s on {m['cpu']} ({m['cpus']} cores, {m['memory_gb']} GB, "
        f"shared with other jobs; load {_f(m.get('load_average_1min_at_start'))} at start), {m['platform']}, "
        f"Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, numba {m.get('numba') or 'absent'}.",
        "",
        "Data: JSON and CSV beside the charts in [`figures/evaluation/`](figures/evaluation/). The real "
        "captures are read from `../shared/data/realrti/` (RealRTI, University of Verona; no licence stated, "
        "so only these numbers are in the repository, never the photographs).",
        "",
    ]
    if skipped:
        lines += ["Skipped: " + "; ".join(skipped) + ".", ""]
    lines += [
        "## Protocol",
        "",
        f"- Held-out lights: `{p['holdout']}`: indices 2, 8, 14, ...",
        "- Every number is what `workflow run` publishes: the training lights become a capture folder (links "
        "to the photographs, a `.lp` listing only them), ingested by `workflow.ingest` into a temporary "
        "home; "
        "each method is fitted and published there by `workflow.pipeline.run_home` with the serial executor.",
        "- The held-out lights are rendered from the *published* asset by `Catalog.load_asset` + "
        "`paintlight.render.relight` (what `catalog render` draws), at the light in the capture's own "
        "convention, and compared with the held-out photographs decoded by `workflow.stages.decode_raw` "
        "(the pipeline's raw-to-linear rule).",
        "- Scores (`paintlight.metrics`): RMS in 8-bit grey levels after encoding (sRGB for 8/16-bit files), "
        "PSNR = 20 log10(255 / RMS), SSIM averaged over the held-out images.",
        f"- Scored pixels: a uniform grid of at most {p['sample_pixels']} pixels per capture (every pixel of "
        "the captures here, unless the capture's line below says otherwise).",
        "- Bytes per pixel, training RMS (`fit_rms`) and fit seconds are read from the published version's "
        "catalog record; fit seconds are the wall clock of the serial run on a shared machine.",
        "- Methods: `default` is exactly `Settings()` (the defaults of `workflow run`); a model name is "
        "`workflow run --model NAME`; `NAME+kM` adds `--components M`.",
        "",
    ]
    lines += ["## The default against the classics", ""]
    srows = []
    for s in result["summary"]:
        m9, m16 = (s["margins"] + [None, None])[:2]
        cells = [
            f"`{s['capture']}`",
            s["source"],
            _f(s["default_psnr"]),
            _f(s["default_bytes_per_pixel"], 0),
            s["best_method"],
            _f(s["best_psnr"]),
        ]
        for mg in (m9, m16):
            if mg is None or mg["best_classic"] is None:
                cells += ["-", "-"]
            else:
                cells += [
                    f"{mg['best_classic']} {mg['best_classic_psnr']:.2f} "
                    f"({mg['best_classic_bytes_per_pixel']:.0f} B/px)",
                    _f(mg["margin_db"]) + ("" if mg["default_within"] else " (default over budget)"),
                ]
        srows.append(cells)
    budgets = [mg["budget"] for mg in result["summary"][0]["margins"]] if result["summary"] else [9, 16]
    heads = ["capture", "source", "default PSNR dB", "default B/px", "best method", "PSNR dB"]
    for b in budgets:
        heads += [f"best classic <= {b:g} B/px", "margin dB"]
    lines += [
        _table(heads, srows),
        "",
        "'Classic' = the best of `ptm`, `hsh2`, `hsh3`, `rbf` (those the pipeline has) storing at most the "
        "budget; the margin is the default's held-out PSNR minus that one's (negative: the default loses).",
        "",
    ]
    lines += ["## Where we lose, and why", ""]
    lost = losses(result)
    lines += (
        [f"- {s}" for s in lost]
        if lost
        else [
            "- Nowhere in this run: the default is at or above the best "
            "classic at every budget on every capture."
        ]
    )
    errs = [r for r in result["results"] if r["error"]]
    if errs:
        lines += [f"- `{r['capture']}` `{r['method']}` has no asset: {r['error']}" for r in errs]
    lines += [
        "",
        "## Accuracy against storage and time",
        "",
        "![held-out PSNR against bytes per pixel](figures/evaluation/psnr_vs_bytes.png)",
        "",
        "![held-out PSNR against fit time](figures/evaluation/psnr_vs_time.png)",
        "",
    ]
    if result["fig12"]:
        lines += [
            "## Figure 12 of the paper, reproduced and extended",
            "",
            "Held-out (solid) and training-light (dashed) RMS against residual components kept, for the "
            "paper "
            "model, from one published `--components` run per capture (its first k components are the "
            "`--components k` asset). The paper reports under 4 grey levels with 13 components on its "
            "training "
            "images.",
            "",
            "![RMS against residual components](figures/evaluation/fig12_components.png)",
            "",
        ]
        f12rows = []
        for e in result["fig12"]:
            for k, h, t in zip(e["components"], e["heldout_rms"], e["train_rms"], strict=True):
                f12rows.append(
                    [
                        f"`{e['capture']}`",
                        str(k) + (" (selected)" if k == e["selected"] else ""),
                        _f(h),
                        _f(t),
                    ]
                )
        lines += [_table(["capture", "components", "held-out RMS", "training RMS"], f12rows), ""]
    lines += ["## Every method on every capture", ""]
    for c in result["captures"]:
        lines += [
            f"### `{c['id']}` ({c['source']}; {c.get('medium') or c.get('title') or ''}; {c['width']} x "
            f"{c['height']} px, {c['n_lights']} lights, {c['light_kind']}, {c['dtype']}, scored on "
            f"{c['scored_on']}; {c['heldout_saturated_frac']:.1%} of held-out samples clipped)",
            "",
        ]
        if c.get("note"):
            lines += [f"Note: {c['note']}.", ""]
        trows = []
        for r in _rows_of(result, c["id"]):
            if r["error"]:
                trows.append([r["method"], r["model"]] + ["-"] * 7 + [f"error: {r['error']}"])
                continue
            trows.append(
                [
                    r["method"],
                    r["model"],
                    _f(r["heldout_rms"]),
                    _f(r["heldout_psnr"]),
                    _f(r["heldout_ssim"], 3),
                    _f(r["train_rms"]),
                    _f(r["bytes_per_pixel"], 0),
                    str(r["components"]),
                    _f(r["fit_seconds_per_mp"], 0),
                    "" if r["lobe_frac"] is None else f"lobe on {r['lobe_frac']:.0%} of pixels",
                ]
            )
        lines += [
            _table(
                [
                    "method",
                    "model",
                    "held-out RMS",
                    "PSNR dB",
                    "SSIM",
                    "train RMS",
                    "B/px",
                    "components",
                    "fit s/MP",
                    "notes",
                ],
                trows,
            ),
            "",
        ]
    if stress:
        lines += _stress_section(stress)
    path.write_text("\n".join(lines) + "\n")
    return path


def _stress_section(stress: dict) -> list[str]:
    st = stress["settings"]
    lines = [
        "## Stability where methods fail (stress sweeps)",
        "",
        f"Synthetic `{st['base']}` capture, {st['width']} x {st['height']} px, seed {st['seed']}, on the "
        "same "
        "path (written as `workflow synth` writes it, ingested, published, rendered); one knob turned per "
        "sweep. A method *fails* a condition on a fit error, any non-finite render, a non-converged "
        "fraction "
        f"more than {st['fail_nonconverged']:.0%} above the clean capture's, or a held-out PSNR more than "
        f"{st['fail_drop_db']:g} dB below the clean capture's. The noise, lights and spread sweeps are "
        "scored "
        "against the *clean* capture's held-out photographs.",
        "",
        _table(["method", "clean PSNR dB"], [[m, _f(v)] for m, v in stress["clean"].items()]),
        "",
    ]
    for sweep, spec in st["sweeps"].items():
        rs = [r for r in stress["conditions"] if r["sweep"] == sweep]
        xs = list(dict.fromkeys(r["x"] for r in rs))
        trows = []
        for mth in dict.fromkeys(r["method"] for r in rs):
            cells = []
            for x in xs:
                r = next((r for r in rs if r["method"] == mth and r["x"] == x), None)
                if r is None:
                    cells.append("")
                elif r["heldout_psnr"] is None:
                    cells.append("fit error")
                else:
                    cells.append(_f(r["heldout_psnr"], 1) + (" **x**" if r["failed"] else ""))
            trows.append([mth, *cells, f"{stress['failure_rates'][sweep].get(mth, 0):.0%}"])
        xl = [(f"{x:.1%}" if sweep == "saturation" else f"{x:g}") for x in xs]
        lines += [
            f"### {sweep}: `{spec['knob']}` ({spec['x_label']})",
            "",
            _table(["method", *xl, "failure rate"], trows),
            "",
            f"![stress {sweep}](figures/evaluation/stress_{sweep}.png)",
            "",
        ]
    errs = sorted({r["error"] for r in stress["conditions"] if r["error"]})
    if errs:
        lines += ["Fit errors met in the sweeps:", ""] + [f"- {e}" for e in errs] + [""]
    return lines


def synthetic_sources(root: Path, size: tuple[int, int]) -> list:
    """The synthetic set written under ``root``: ``synth.make_collection`` (rendered with the
    Blinn-Phong lobe paintlight fits) and three reflectances no paintlight model fits (a
    microfacet lobe, rough diffuse: ``dome-ggx``, ``oil-ggx``, ``watercolour-rough``)."""
    from paintlight import synth
    from workflow import evaluate as ev

    root = Path(root)
    return [ev.write_synthetic(c, root) for c in synth.make_collection(*size)] + [
        ev.write_synthetic(synth.make_dome(*size, specular="ggx", diffuse_roughness=0.3), root,
                           capture_id="dome-ggx"),
        ev.write_synthetic(synth.make_oil(*size, specular="ggx", diffuse_roughness=0.3), root,
                           capture_id="oil-ggx"),
        ev.write_synthetic(synth.make_watercolour(*size, diffuse_roughness=0.5), root,
                           capture_id="watercolour-rough"),
    ]


def real_sources(root: Path) -> list:
    """The real captures, read as ``workflow ingest --drop-below-horizon`` reads them.

    One RealRTI capture (item7) lists a grazing light a hair below the horizon (z = -0.0012), which
    ``workflow ingest`` refuses by default; with the flag that light is left out, and the capture's
    note (and so docs/evaluation.md) says which.
    """
    from workflow import evaluate as ev

    out = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and any(p.glob("*.lp"))):
        title, medium = REAL_TITLES.get(folder.name, (None, None))
        out.append(
            ev.CaptureSource(folder, "real", drop_below_horizon=True, info={"title": title, "medium": medium})
        )
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="small synthetic captures, few methods (smoke run)"
    )
    parser.add_argument(
        "--methods", default=None, help="comma list (default: default and every --model name)"
    )
    parser.add_argument("--sample-pixels", type=int, default=None, help="scored pixels per capture (grid)")
    parser.add_argument("--synth-size", type=int, nargs=2, default=(192, 144), metavar=("W", "H"))
    parser.add_argument("--no-real", action="store_true")
    parser.add_argument("--no-synthetic", action="store_true")
    parser.add_argument("--no-stress", action="store_true")
    parser.add_argument(
        "--full-stress", action="store_true", help="every sweep value (default: the short sweeps)"
    )
    parser.add_argument("--docs", default=str(DOCS), help="docs folder to write (default the repository's)")
    parser.add_argument(
        "--from-json",
        action="store_true",
        help="only rewrite evaluation.md from the results.json and stress.json already in the docs",
    )
    args = parser.parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    docs = Path(args.docs)
    fig = docs / "figures" / "evaluation"
    if args.from_json:
        result = json.loads((fig / "results.json").read_text())
        sp = fig / "stress.json"
        stress = json.loads(sp.read_text()) if sp.is_file() else None
        rec = result.get("record", {})
        out = write_markdown(
            result,
            stress,
            docs / "evaluation.md",
            argv=rec.get("argv", []),
            seconds=rec.get("seconds", result["seconds"]),
            skipped=rec.get("skipped", []),
        )
        print(f"evaluation: {out} rewritten from {fig}/results.json")
        return 0

    from workflow import evaluate as ev
    from workflow import evaluate_report as rep
    from workflow import evaluate_stress as st

    fig.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    last = {"stage": None}

    def progress(stage, done, total):
        if stage != last["stage"]:
            last["stage"] = stage
            print(
                f"  [{time.perf_counter() - t0:6.1f} s] {stage} ({done}/{total})", file=sys.stderr, flush=True
            )

    if args.methods:
        methods = ev.parse_methods(args.methods)
    elif args.quick:
        methods = ev.parse_methods(
            ",".join(m for m in ("default", "ptm", "hsh3", "paper") if m == "default" or m in ev.models())
        )
    else:
        methods = ev.parse_methods(None)
    size = (64, 48) if args.quick else tuple(args.synth_size)
    sample = args.sample_pixels or ev.DEFAULT_SAMPLE_PIXELS
    skipped = []
    with tempfile.TemporaryDirectory(prefix="paintlight-record-") as tmp:
        sources = []
        if args.no_synthetic:
            skipped.append("the synthetic set (--no-synthetic)")
        else:
            sources += synthetic_sources(Path(tmp), size)
        if args.no_real:
            skipped.append("the real captures (--no-real)")
        elif REALRTI.is_dir():
            sources += real_sources(REALRTI)
        else:
            skipped.append(f"the real captures: {REALRTI.resolve()} not found")
            print(f"note: {REALRTI} not found; real captures skipped", file=sys.stderr)
        result = ev.run_evaluation(
            sources,
            methods,
            sample_pixels=sample,
            fig12_components=(0, 1, 2, 4, 8, 13) if args.quick else ev.FIG12_COMPONENTS,
            progress=progress,
        )
    t_eval = time.perf_counter() - t0
    result["command"] = "make evaluate  # = .venv/bin/python -m bench.evaluation_record " + " ".join(argv)
    rep.write_outputs(result, fig)
    stress = None
    if not args.no_stress:
        stress = st.run_stress(
            methods,
            quick=args.quick or not args.full_stress,
            width=48 if args.quick else 64,
            height=36 if args.quick else 48,
            progress=progress,
        )
        st.write_stress(stress, fig)
    else:
        skipped.append("the stress sweeps (--no-stress)")
    seconds = time.perf_counter() - t0
    # how the record was made, so --from-json can rewrite the page without rerunning
    result["record"] = {"argv": argv, "seconds": seconds, "evaluation_seconds": t_eval, "skipped": skipped}
    rep.write_json(result, fig / "results.json")
    out = write_markdown(result, stress, docs / "evaluation.md", argv=argv, seconds=seconds, skipped=skipped)
    print(f"evaluation: {out} and {fig}/ written in {seconds:.0f} s (evaluation {t_eval:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
