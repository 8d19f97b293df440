"""``make evaluate``: regenerate docs/evaluation.md, the evidence behind paintlight's claims.

Runs the held-out evaluation (:mod:`workflow.evaluate`) on the synthetic collection
(``paintlight.synth.make_collection``) and on the real captures in ``../shared/data/realrti``
(results only: the photographs never enter the repository), then the stress sweeps
(:mod:`workflow.evaluate_stress`), and writes

- ``docs/figures/evaluation/``: ``results.json``, ``results.csv``, ``stress.json``, ``stress.csv``,
  ``psnr_vs_bytes.png``, ``psnr_vs_time.png``, ``fig12_components.png``, ``stress_<sweep>.png``;
- ``docs/evaluation.md``: the tables, the charts, the command, the machine, and a reading of the
  numbers generated from them (every sentence that states a number or an ordering is computed
  from this run's results, so the page cannot drift from the data).

Usage: ``python -m bench.evaluation_record [--quick] [--max-pixels N] [--no-real] [--no-stress]``
"""

from __future__ import annotations

import argparse
import os
import sys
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


def _best(rows, pred=lambda r: True):
    ok = [r for r in rows if r["heldout_psnr"] is not None and pred(r)]
    return max(ok, key=lambda r: r["heldout_psnr"]) if ok else None


def reading(result: dict, stress: dict | None) -> list[str]:
    """The honest reading: sentences computed from the numbers of this run."""
    from workflow.evaluate import CLASSIC

    out: list[str] = []
    caps = result["captures"]
    wins, losses = [], []
    for c in caps:
        rows = _rows_of(result, c["id"])
        classic = _best(rows, lambda r: r["model"] in CLASSIC and r["components"] == 0)
        if classic is None:
            continue
        ours = _best(
            rows,
            lambda r, b=classic["bytes_per_pixel"]: r["model"] not in CLASSIC and r["bytes_per_pixel"] <= b,
        )
        if ours is None:
            continue
        d = ours["heldout_psnr"] - classic["heldout_psnr"]
        (wins if d > 0 else losses).append((c, ours, classic, d))
    if wins:
        out.append(
            "**Where the paper's model family wins.** At no more bytes per pixel than the best classic "
            "fit (PTM or HSH, no residual), a paper-family method (`paper`, `auto`, `diffuse`, with or "
            "without residual components) is more accurate on held-out lights on "
            + ", ".join(
                f"`{c['id']}` ({o['method']} {d:+.2f} dB over {k['method']}, "
                f"{o['bytes_per_pixel']:.0f} vs {k['bytes_per_pixel']:.0f} B/px)"
                for c, o, k, d in wins
            )
            + "."
        )
    if losses:
        out.append(
            "**Where it loses.** On "
            + ", ".join(
                f"`{c['id']}` ({o['method']} {d:+.2f} dB against {k['method']})" for c, o, k, d in losses
            )
            + " the best paper-family method at no more bytes per pixel is *less* accurate than the "
            "best classic fit."
        )
        for c, o, k, _d in losses:
            why = _why_lose(result, c, o, k)
            if why:
                out.append(why)
    out += _absolute(result)
    out += _overfit(result)
    errs = [r for r in result["results"] if r["error"]]
    if errs:
        out.append(
            "**Fits that failed outright** (no asset, no score): "
            + "; ".join(f"`{cap}` {', '.join(ms)}: {err}" for (cap, err), ms in _group_errors(errs).items())
            + "."
        )
    # residual components on held-out lights
    parts, poor = [], []
    for e in result["fig12"]:
        ks, held, train = e["components"], e["heldout_rms"], e["train_rms"]
        if len(ks) < 2:
            continue
        j = ks.index(13) if 13 in ks else len(ks) - 1
        gain_tr, gain_ho = train[0] - train[j], held[0] - held[j]
        parts.append(
            f"`{e['capture']}` training {train[0]:.2f} -> {train[j]:.2f}, held-out {held[0]:.2f} -> "
            f"{held[j]:.2f} (selected {e['selected']})"
        )
        if gain_tr > 0 and gain_ho < 0.5 * gain_tr:
            poor.append(f"`{e['capture']}`")
    if parts:
        out.append(
            "**Residual components, 0 -> 13, paper model (RMS grey levels):** "
            + "; ".join(parts)
            + "."
            + (
                " On " + ", ".join(poor) + " less than half of what the residual gains at the captured "
                "lights carries over to the held-out lights between them: the residual basis is known "
                "only at the captured directions and is interpolated, so the paper's training-image "
                "Figure 12 overstates what the residual buys for a light that was never captured."
                if poor
                else ""
            )
        )
    under4_tr = [
        e["capture"]
        for e in result["fig12"]
        if 13 in e["components"] and e["train_rms"][e["components"].index(13)] < 4
    ]
    under4_ho = [
        e["capture"]
        for e in result["fig12"]
        if 13 in e["components"] and e["heldout_rms"][e["components"].index(13)] < 4
    ]
    if result["fig12"]:
        out.append(
            "**The paper's Figure 12 claim** (under 4 grey levels RMS with 13 components, on the images "
            "fitted): met on the training lights of "
            + (", ".join(f"`{c}`" for c in under4_tr) or "no capture")
            + "; on held-out lights of "
            + (", ".join(f"`{c}`" for c in under4_ho) or "no capture")
            + "."
        )
    # cost
    per_model = {}
    for r in result["results"]:
        if r["components"] == 0 and r.get("fit_cpu_seconds_per_mp") is not None:
            per_model.setdefault(r["model"], []).append(r["fit_cpu_seconds_per_mp"])
    if per_model:
        import numpy as np

        med = {m: float(np.median(v)) for m, v in per_model.items()}
        order = sorted(med, key=med.get)
        out.append(
            "**What it costs.** Median fit CPU time per megapixel over the captures (model fit plus "
            "residual PCA; CPU seconds of this process, which on a shared machine vary less than wall "
            "time): " + ", ".join(f"`{m}` {med[m]:.0f} s" for m in order) + "."
        )
    if stress:
        fr = stress["failure_rates"]
        parts = []
        for sweep, rates in fr.items():
            bad = sorted(((m, r) for m, r in rates.items() if r > 0), key=lambda t: -t[1])
            parts.append(
                f"{sweep}: " + (", ".join(f"`{m}` {r:.0%}" for m, r in bad) if bad else "no failures")
            )
        out.append(
            "**Stress (failure rate = share of a sweep's conditions failed).** " + "; ".join(parts) + "."
        )
        best_parts = []
        for sweep in fr:
            rs = [r for r in stress["conditions"] if r["sweep"] == sweep and r["heldout_psnr"] is not None]
            xs = list(dict.fromkeys(r["x"] for r in stress["conditions"] if r["sweep"] == sweep))
            winners = []
            for x in xs:
                b = _best([r for r in rs if r["x"] == x])
                winners.append("fit error" if b is None else f"{b['method']} {b['heldout_psnr']:.1f}")
            best_parts.append(f"{sweep}: " + ", ".join(winners))
        out.append(
            "A failure is a drop from the method's *own* clean score, so the most accurate method on the "
            "clean capture has the most to lose. The best method at each condition of each sweep "
            "(held-out PSNR dB, in the tables' order): " + "; ".join(best_parts) + "."
        )
    return out


def _group_errors(errs):
    groups: dict = {}
    for r in errs:
        groups.setdefault((r["capture"], r["error"]), []).append(r["method"])
    return groups


def _why_lose(result, c, ours, classic) -> str | None:
    """What the numbers say about a loss (the reasons we can measure, not guesses)."""
    rows = _rows_of(result, c["id"])

    def psnr(method):
        r = next((r for r in rows if r["method"] == method and r["heldout_psnr"] is not None), None)
        return None if r is None else r["heldout_psnr"]

    got = {m: psnr(m) for m in ("paper", "auto", "diffuse", "ptm", "hsh2", "hsh3")}
    facts = ", ".join(f"{m} {v:.2f}" for m, v in got.items() if v is not None)
    note = ""
    if got["paper"] is not None and got["diffuse"] is not None and got["paper"] < got["diffuse"]:
        note += (
            " The specular lobe does not help here (paper below diffuse-only): likely because the "
            "relief's shading and cast shadows, not gloss, are what changes with the light."
        )
    if c.get("medium") == "metal":
        note += (
            " The coin is bare metal: no Lambertian base, mirror-like highlights and "
            "interreflection inside the relief. The paper's model spends its parameters on a "
            "diffuse colour the coin does not have and one lobe around one normal; that is the "
            "likely reason, not a measured one."
        )
    return (
        f"On `{c['id']}` ({c.get('title') or c.get('medium') or ''}), held-out PSNR without "
        f"residual: {facts} dB." + note
    )


def _absolute(result) -> list[str]:
    """Captures no method reproduces well, whatever the ranking says."""
    out = []
    for c in result["captures"]:
        best = _best(_rows_of(result, c["id"]))
        if best is not None and best["heldout_rms"] > 10:
            out.append(
                f"**No method is good on `{c['id']}`** ({c.get('title') or ''}): the best held-out RMS is "
                f"{best['heldout_rms']:.1f} grey levels ({best['method']}, {best['heldout_psnr']:.1f} dB). "
                "Winning the ranking there means being less wrong."
            )
    return out


def _overfit(result) -> list[str]:
    """Where forcing the lobe (``paper``) is worse than letting ``auto`` drop it."""
    out = []
    for c in result["captures"]:
        rows = _rows_of(result, c["id"])
        p = next((r for r in rows if r["method"] == "paper" and r["heldout_psnr"] is not None), None)
        a = next((r for r in rows if r["method"] == "auto" and r["heldout_psnr"] is not None), None)
        if p and a and a["heldout_psnr"] - p["heldout_psnr"] > 0.5:
            out.append(
                f"**Model no more than the scene needs:** on `{c['id']}` `auto` keeps the lobe on "
                f"{a['lobe_frac']:.0%} of pixels and is {a['heldout_psnr'] - p['heldout_psnr']:.2f} dB "
                "better "
                "on held-out lights than `paper`, which forces it everywhere (a lobe fitted to noise "
                "predicts highlights that are not there), at the same bytes per pixel."
            )
    return out


def write_markdown(result: dict, stress: dict | None, path: Path, *, argv, seconds: float) -> Path:
    from workflow.evaluate import CLASSIC

    m = result["machine"]
    lines = [
        "# Evaluation: accuracy on held-out lights, storage, fit time, stability",
        "",
        "Generated by `make evaluate` (`.venv/bin/python -m bench.evaluation_record"
        + (" " + " ".join(argv) if argv else "")
        + "`); do not edit by hand.",
        f"Run {result['started']} in {seconds:.0f} s on {m['cpu']} ({m['cpus']} cores, "
        f"{m['memory_gb']} GB, shared with other jobs; load {_f(m.get('load_average_1min_at_start'))} "
        f"at start), {m['platform']}, Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, "
        f"numba {m.get('numba') or 'absent'}.",
        "",
        "Data: JSON and CSV beside the charts in [`figures/evaluation/`](figures/evaluation/). The real "
        "captures are read from `../shared/data/realrti/` (RealRTI, University of Verona; no licence "
        "stated, so only these numbers are in the repository, never the photographs).",
        "",
        "## Protocol",
        "",
        f"- Held-out lights: `{result['protocol']['holdout']}`: indices 2, 8, 14, ...; every method is "
        "fitted on the other lights.",
        "- The held-out directions are rendered from the in-memory asset exactly as `workflow run` stores "
        "it (parameter maps rounded to their storage dtypes, residual mean, k residual components "
        f"quantised to {result['protocol']['coeff_bits']} bits with plane ranges from a pixel sample; the "
        "residual is kept in float32 between fit and PCA, where the pipeline's work area keeps float16) by "
        "`paintlight.render.relight`, the renderer `catalog render` uses: the residual, known only at the "
        "captured lights, is interpolated between them.",
        "- Scores (`paintlight.metrics`): RMS in 8-bit grey levels after encoding (sRGB for the JPEG/PNG "
        "captures), PSNR = 20 log10(255 / RMS), SSIM averaged over the held-out images.",
        f"- Bytes per pixel: {result['protocol']['bytes_per_pixel']}.",
        "- Fit seconds per megapixel: model fit + residuals + PCA + component selection + projection + "
        "quantisation, one process (numba may use both cores), no I/O; CPU seconds (charted) and wall "
        "seconds (tables; inflated by other jobs on the shared machine).",
        f"- Methods as `--model` names them; `+k<M>` keeps M residual components; the selected M is the "
        f"fewest meeting {result['protocol']['target_rms']:g} grey levels RMS on the training lights "
        "(`choose_components`, default target, at most 16).",
        "",
    ]
    notes = [f"`{c['id']}`: {c['note']}" for c in result["captures"] if c.get("note")]
    if notes:
        lines += [
            "Subsampled for time (every s-th row and column, so each kept sample is an unmodified "
            "photograph pixel): " + "; ".join(notes) + ".",
            "",
        ]
    lines += ["## Summary: best method per capture", ""]
    srows = []
    for s in result["summary"]:
        srows.append(
            [
                f"`{s['capture']}`",
                s["source"],
                f"{s['best_method']}",
                _f(s["best_psnr"]),
                _f(s["best_bytes_per_pixel"], 0),
                s.get("best_classic", "-"),
                _f(s.get("best_classic_psnr")),
                _f(s.get("best_classic_bytes_per_pixel"), 0),
                s.get("best_at_classic_bytes", "-"),
                _f(s.get("best_at_classic_bytes_psnr")),
                _f(s.get("margin_at_classic_bytes_db")),
            ]
        )
    lines += [
        _table(
            [
                "capture",
                "source",
                "best method",
                "PSNR dB",
                "B/px",
                "best classic",
                "PSNR dB",
                "B/px",
                "best ours at <= classic B/px",
                "PSNR dB",
                "margin dB",
            ],
            srows,
        ),
        "",
    ]
    lines += [
        "'Classic' = PTM or HSH without residual (what RTI tools ship). 'Ours' = `paper`, `auto` or "
        "`diffuse`, with or without residual components, using no more bytes per pixel than that "
        "classic fit. A negative margin is a loss.",
        "",
    ]
    lines += ["## Reading", ""]
    lines += [f"- {s}" for s in reading(result, stress)]
    lines += [
        "",
        "## Accuracy against storage and time",
        "",
        "![held-out PSNR against bytes per pixel](figures/evaluation/psnr_vs_bytes.png)",
        "",
        "![held-out PSNR against fit time](figures/evaluation/psnr_vs_time.png)",
        "",
        "## Figure 12 of the paper, reproduced and extended",
        "",
        "Held-out (solid) and training-light (dashed) RMS against residual components kept, "
        "for the paper model. The paper reports under 4 grey levels with 13 components on its "
        "training images.",
        "",
        "![RMS against residual components](figures/evaluation/fig12_components.png)",
        "",
    ]
    f12rows = []
    for e in result["fig12"]:
        for k, h, t in zip(e["components"], e["heldout_rms"], e["train_rms"], strict=True):
            f12rows.append([f"`{e['capture']}`", k, _f(h), _f(t)])
    if f12rows:
        lines += [_table(["capture", "components", "held-out RMS", "training RMS"], f12rows), ""]
    lines += ["## Every method on every capture", ""]
    for c in result["captures"]:
        lines += [
            f"### `{c['id']}` ({c['source']}; {c.get('medium') or c.get('title') or ''}; "
            f"{c['width']} x {c['height']} px, {c['n_lights']} lights, {c['light_kind']}, "
            f"{c['saturated_frac']:.1%} of samples saturated)",
            "",
        ]
        trows = []
        for r in _rows_of(result, c["id"]):
            if r["error"]:
                trows.append([r["method"], "-", "-", "-", "-", "-", "-", "-", "-", f"error: {r['error']}"])
                continue
            trows.append(
                [
                    r["method"] + (" (sel)" if r["selected"] else ""),
                    _f(r["heldout_rms"]),
                    _f(r["heldout_psnr"]),
                    _f(r["heldout_ssim"], 3),
                    _f(r["train_rms"]),
                    _f(r["bytes_per_pixel"], 0),
                    _f(r["fit_cpu_seconds_per_mp"], 0),
                    _f(r["fit_seconds_per_mp"], 0),
                    _f(r["nonconverged_frac"], 3),
                    "" if r["lobe_frac"] is None else f"lobe on {r['lobe_frac']:.0%} of pixels",
                ]
            )
        lines += [
            _table(
                [
                    "method",
                    "held-out RMS",
                    "PSNR dB",
                    "SSIM",
                    "train RMS",
                    "B/px",
                    "fit CPU s/MP",
                    "fit wall s/MP",
                    "not converged",
                    "notes",
                ],
                trows,
            ),
            "",
        ]
    if stress:
        st = stress["settings"]
        lines += [
            "## Stability where methods fail (stress sweeps)",
            "",
            f"Synthetic `{st['base']}` capture, {st['width']} x {st['height']} px, seed {st['seed']}; "
            "one knob turned per sweep, every other knob at its default. A method *fails* a "
            f"condition on a fit error, any non-finite render, a non-converged fraction more than "
            f"{st['fail_nonconverged']:.0%} above the clean capture's, or a held-out PSNR more than "
            f"{st['fail_drop_db']:g} dB below the clean capture's.",
            "The noise, lights and spread sweeps are scored against the *clean* capture's held-out "
            "photographs (same painting, default rig and noise): a fit from few lights, or from lights "
            "all near the axis, must still relight the painting from everywhere the full rig lights it "
            "(scored on its own near-axis held-out lights, a narrow-spread fit looks better, not worse).",
            "",
        ]
        lines += [_table(["method", "clean PSNR dB"], [[m, _f(v)] for m, v in stress["clean"].items()]), ""]
        for sweep, spec in st["sweeps"].items():
            rs = [r for r in stress["conditions"] if r["sweep"] == sweep]
            xs = list(dict.fromkeys(r["x"] for r in rs))
            methods = list(dict.fromkeys(_rule(r) for r in rs))
            trows = []
            for mth in methods:
                cells = []
                for x in xs:
                    r = next((r for r in rs if _rule(r) == mth and r["x"] == x), None)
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
    lines += [
        "## How to read the classic baselines",
        "",
        f"The classic models ({', '.join(CLASSIC)}) are fitted by the same kernel interface and scored "
        "through the same renderer; like every asset they keep the mean residual at the captured "
        "lights (per-painting data, 0 bytes per pixel). Their coefficient maps are stored as "
        "float32 (`catalog.store.storage_dtype`), which is why they cost more bytes per pixel than "
        "the paper model's float16 colours.",
        "",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def _rule(r):
    from workflow.evaluate_stress import _rule_name

    return _rule_name(r)


def load_real(root: Path) -> list:
    """The real captures, read by ``workflow.capture`` / ``workflow.imageio`` as ingest reads them.

    One RealRTI capture (item7) lists a grazing light a hair below the horizon (z = -0.0012, a
    calibration wobble of 0.07 degrees), which ``workflow ingest`` refuses by default; it is read
    here as ``workflow ingest --drop-below-horizon`` reads it: that light is left out, and the
    capture's note (and so docs/evaluation.md) says which.
    """
    from workflow import evaluate as ev

    caps = [
        ev.load_folder(folder, source="real", drop_below_horizon=True)
        for folder in sorted(p for p in root.iterdir() if p.is_dir() and any(p.glob("*.lp")))
    ]
    for cap in caps:
        title, medium = REAL_TITLES.get(cap.id, (None, None))
        cap.metadata.setdefault("title", title)
        cap.metadata.setdefault("medium", medium)
    return caps


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, few methods (smoke run)")
    parser.add_argument("--max-pixels", type=int, default=None, help="subsample real captures above this")
    parser.add_argument(
        "--synth-max-pixels", type=int, default=30000, help="subsample the synthetic captures above this"
    )
    parser.add_argument("--synth-size", type=int, nargs=2, default=(384, 288), metavar=("W", "H"))
    parser.add_argument("--no-real", action="store_true")
    parser.add_argument("--no-stress", action="store_true")
    parser.add_argument("--docs", default=str(DOCS), help="docs folder to write (default the repository's)")
    parser.add_argument(
        "--from-json",
        action="store_true",
        help="only rewrite evaluation.md from the results.json and stress.json already in the docs",
    )
    args = parser.parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    if args.from_json:
        import json

        fig = Path(args.docs) / "figures" / "evaluation"
        result = json.loads((fig / "results.json").read_text())
        sp = fig / "stress.json"
        stress = json.loads(sp.read_text()) if sp.is_file() else None
        run = result.get("record", {})
        out = write_markdown(
            result,
            stress,
            Path(args.docs) / "evaluation.md",
            argv=run.get("argv", []),
            seconds=run.get("seconds", result["seconds"]),
        )
        print(f"evaluation: {out} rewritten from {fig}/results.json")
        return 0

    from paintlight import synth
    from workflow import evaluate as ev
    from workflow import evaluate_stress as st

    docs = Path(args.docs)
    fig = docs / "figures" / "evaluation"
    fig.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def progress(stage, done, total):
        print(f"  [{time.perf_counter() - t0:6.1f} s] {stage} ({done}/{total})", file=sys.stderr, flush=True)

    if args.quick:
        specs = ev.parse_methods(["ptm", "hsh3", "paper", "auto"], [0, "sel"])
        size, max_px = (96, 72), args.max_pixels or 96 * 72
    else:
        specs = ev.parse_methods(None, ev.DEFAULT_COMPONENTS)
        size, max_px = tuple(args.synth_size), args.max_pixels
    synth_px = max_px if args.quick else args.synth_max_pixels
    captures = [ev.from_synth(c).subsample(synth_px) for c in synth.make_collection(*size)]
    if not args.no_real:
        if REALRTI.is_dir():
            captures += load_real(REALRTI)
        else:
            print(f"note: {REALRTI} not found; real captures skipped", file=sys.stderr)
    result = ev.run_evaluation(captures, specs, max_pixels=max_px, progress=progress)
    result["command"] = "make evaluate  # = .venv/bin/python -m bench.evaluation_record " + " ".join(argv)
    ev.write_outputs(result, fig)
    stress = None
    if not args.no_stress:
        sspecs = ev.parse_methods(None, [0, "sel"])
        size_st = (48, 36) if args.quick else (64, 48)
        stress = st.run_stress(
            sspecs, quick=args.quick, width=size_st[0], height=size_st[1], progress=progress
        )
        st.write_stress(stress, fig)
    seconds = time.perf_counter() - t0
    # how the record was made, so --from-json can rewrite the page without rerunning
    result["record"] = {"argv": argv, "seconds": seconds}
    ev.write_json(result, fig / "results.json")
    out = write_markdown(result, stress, docs / "evaluation.md", argv=argv, seconds=seconds)
    print(f"evaluation: {out} and {fig}/ written in {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
