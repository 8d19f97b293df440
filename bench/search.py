"""The paper fit's two searches, ``fast`` (the default) and ``thorough``: held-out accuracy
against the kernel's rate, measured in the same run.

Accuracy: every capture goes through ``workflow.evaluate.evaluate_capture`` with the methods
``paper`` and ``paper+thorough`` (``workflow run --model paper [--search thorough]``, the serial
executor, the published asset rendered at the held-out lights), on

- the real captures in ``../shared/data/realrti/`` (left out, and the record says so, when absent);
- synthetic captures no paintlight model renders (a GGX lobe, rough diffuse: ``dome-ggx``,
  ``oil-ggx``, ``watercolour-rough``), which can rank the searches;
- the synthetic collection (``oil``, ``watercolour``, ``dome``), rendered with the Blinn-Phong
  lobe paintlight fits: there it shows convergence, not which search predicts better.

Rate: both searches fit the same tiles in turn (``Model.fit_residual``, what a worker calls per
tile, the model ``workflow run --model paper`` builds), on one numba thread and one BLAS thread,
``ROUNDS`` rounds alternating the two. The shared machine only ever slows a round down, so the
fastest round of each is the rate, and its ratio is taken within the run; the median round is
recorded too. Tiles: the end-to-end benchmark's capture (``bench.throughput.capture_tile``), the
matte ``watercolour-rough`` and the centre of each real capture. The fast search is also timed
without its lobe goal (``NO_GOAL``): what the stop saves where a scene needs no lobe.

Usage: ``python -m bench.search -o DIR [--quick]`` (writes ``DIR/search.json`` and ``search.png``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.evaluation_record import REALRTI, real_sources, synthetic_sources

SEARCH_NAMES = ("fast", "thorough")
#: timed besides the two searches: the fast one without its lobe goal (``Search.lobe_goal``),
#: which shows what that stop alone saves
NO_GOAL = "fast, no lobe goal"
#: alternating timing rounds of each search on every tile
ROUNDS = 5
#: synthetic captures whose truth paintlight's model does not render (they can rank the searches)
NOT_MODEL_RENDERED = ("dome-ggx", "oil-ggx", "watercolour-rough")


def real_tile(folder: Path, size: int = 256):
    """The centre ``size`` x ``size`` of a real capture (at most the image), decoded as the pipeline
    decodes it: ``(stack (P, K, 3) float32 linear, saturated, lights (K, 3))``."""
    from PIL import Image

    from workflow.stages import decode_raw

    (lp,) = sorted(folder.glob("*.lp"))
    entries = [ln.split() for ln in lp.read_text().split("\n")[1:] if ln.strip()]
    # the pipeline's horizon rule (bench.evaluation_record.real_sources reads with it)
    entries = [e for e in entries if float(e[3]) > 0]
    raws = []
    for name, *_ in entries:
        with Image.open(folder / name) as im:
            W, H = im.size
            s = min(size, W, H)
            c0, r0 = (W - s) // 2, (H - s) // 2
            raws.append(np.asarray(im.crop((c0, r0, c0 + s, r0 + s)).convert("RGB")))
    raw = np.ascontiguousarray(np.stack(raws, axis=2).reshape(s * s, len(raws), 3))
    stack, saturated = decode_raw(raw, 255.0, "srgb")
    lights = np.array([[float(v) for v in e[1:4]] for e in entries])
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    return stack, saturated, lights


def _models(lights):
    """The ``workflow run --model paper`` model of each search (and of ``NO_GOAL``), for a tile
    lit by ``lights``."""
    from dataclasses import replace

    from paintlight import _kernel
    from paintlight.geometry import rig_kind
    from paintlight.models import get_model
    from workflow.stages import PEAK_MARGIN

    rig = rig_kind(lights)
    searches = {s: s for s in SEARCH_NAMES}
    searches[NO_GOAL] = replace(_kernel.SEARCHES["fast"], name=NO_GOAL, lobe_goal=False)
    return {k: get_model("auto", rig=rig, peak_margin=PEAK_MARGIN, search=s) for k, s in searches.items()}


def time_searches(tiles: dict, rounds: int = ROUNDS) -> dict:
    """Microseconds a pixel of each search (and of ``NO_GOAL``) on each tile (fastest and median
    of ``rounds`` alternating rounds, one numba and one BLAS thread), and the share of pixels
    whose lobe the fast search keeps."""
    from threadpoolctl import threadpool_limits

    from bench.throughput import numba_threads

    out = {}
    with threadpool_limits(limits=1, user_api="blas"), numba_threads(1):
        for name, (stack, sat, lights) in tiles.items():
            models = _models(lights)
            for m in models.values():  # compiled (and warm) before timing
                m.fit_residual(stack[:64], lights, saturated=sat[:64])
            us = {s: [] for s in models}
            for _ in range(rounds):
                for s, m in models.items():
                    t0 = time.perf_counter()
                    fit = m.fit_residual(stack, lights, saturated=sat)
                    us[s].append((time.perf_counter() - t0) * 1e6 / len(stack))
                    if s == "fast":
                        lobe_frac = float(np.mean(fit.params["lobe"] > 0))
            out[name] = {
                "pixels": len(stack),
                "lights": int(lights.shape[0]),
                "us_per_px_fastest": {s: min(v) for s, v in us.items()},
                "us_per_px_median": {s: float(np.median(v)) for s, v in us.items()},
                "rounds_us_per_px": us,
                "fast_speedup_fastest": min(us["thorough"]) / min(us["fast"]),
                "fast_speedup_median": float(np.median(us["thorough"]) / np.median(us["fast"])),
                "lobe_goal_speedup_fastest": min(us[NO_GOAL]) / min(us["fast"]),
                "lobe_frac_fast": lobe_frac,
            }
    return out


def held_out(sources, sample_pixels: int | None = None) -> list[dict]:
    """``evaluate_capture`` rows of ``paper`` and ``paper+thorough`` on every source."""
    from workflow import evaluate as ev

    methods = ev.parse_methods("paper,paper+thorough")
    rows = []
    for src in sources:
        _, rs, _ = ev.evaluate_capture(src, methods, fig12_components=None,
                                       sample_pixels=sample_pixels or ev.DEFAULT_SAMPLE_PIXELS)
        for r in rs:
            r["model_rendered"] = r["source"] == "synthetic" and r["capture"] not in NOT_MODEL_RENDERED
        rows += rs
    return rows


def summarise(report: dict) -> dict:
    """Per capture the held-out PSNR of fast minus thorough; per tile the speed-up; their ranges."""
    by = {}
    for r in report["heldout"]:
        by.setdefault(r["capture"], {})["fast" if r["method"] == "paper" else "thorough"] = r
    diffs = {c: v["fast"]["heldout_psnr"] - v["thorough"]["heldout_psnr"] for c, v in by.items()
             if all(k in v and v[k]["error"] is None for k in ("fast", "thorough"))}
    ranked = {c: d for c, d in diffs.items() if not by[c]["fast"]["model_rendered"]}
    speed = {t: v["fast_speedup_fastest"] for t, v in report["timing"].items()}
    goal = {t: v["lobe_goal_speedup_fastest"] for t, v in report["timing"].items()}
    return {
        "psnr_fast_minus_thorough_db": diffs,
        "worst_db_on_data_no_model_rendered": min(ranked.values()) if ranked else None,
        "best_db_on_data_no_model_rendered": max(ranked.values()) if ranked else None,
        "fast_speedup_fastest_round": speed,
        "fast_speedup_range": [min(speed.values()), max(speed.values())] if speed else None,
        "lobe_goal_speedup_fastest_round": goal,
    }


def _chart(report: dict, path: Path) -> None:
    from bench.charts import save_figure, two_panels

    summ = report["summary"]
    fig, (a, b) = two_panels((11, 4.2))
    caps = list(summ["psnr_fast_minus_thorough_db"])
    d = [summ["psnr_fast_minus_thorough_db"][c] for c in caps]
    rendered = {r["capture"] for r in report["heldout"] if r["model_rendered"]}
    colours = ["0.6" if c in rendered else ("C0" if v >= 0 else "C3") for c, v in zip(caps, d, strict=True)]
    a.barh(range(len(caps)), d, color=colours)
    labels = [c + (" (model-rendered)" if c in rendered else "") for c in caps]
    a.set_yticks(range(len(caps)), labels, fontsize=7)
    a.axvline(0, color="k", lw=0.8)
    a.set(xlabel="held-out PSNR, fast minus thorough (dB)", title="accuracy (workflow run --model paper)")
    a.tick_params(axis="x", labelsize=7)
    tiles = list(report["timing"])
    x = np.arange(len(tiles))
    timed = [s for s in (*SEARCH_NAMES, NO_GOAL) if s in report["timing"][tiles[0]]["us_per_px_fastest"]]
    w = 0.8 / len(timed)
    for i, s in enumerate(timed):
        fastest = [report["timing"][t]["us_per_px_fastest"][s] for t in tiles]
        median = [report["timing"][t]["us_per_px_median"][s] for t in tiles]
        xs = x + (i - (len(timed) - 1) / 2) * w
        b.bar(xs, fastest, w, label=f"{s} (fastest round; tick: median)")
        b.plot(xs, median, "k_", ms=8)
    for xi, t in zip(x, tiles, strict=True):
        b.annotate(f"{report['timing'][t]['fast_speedup_fastest']:.2f}x", (xi, 0), xytext=(0, 3),
                   textcoords="offset points", ha="center", fontsize=7, color="w")
    b.set_xticks(x, tiles, fontsize=7, rotation=20)
    b.set(ylabel="microseconds a pixel, one thread", title="kernel (Model.fit_residual of a tile)")
    b.legend(fontsize=7)
    for ax in (a, b):
        ax.grid(alpha=0.3)
    save_figure(fig, path)


def run(out: Path, quick: bool = False) -> dict:
    """Measure, write ``out/search.json`` and ``out/search.png``; returns the record."""
    out.mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    t0 = time.perf_counter()
    size = (64, 48) if quick else (192, 144)
    skipped = []
    with tempfile.TemporaryDirectory(prefix="paintlight-search-") as tmp:
        tmp = Path(tmp)
        sources = synthetic_sources(tmp, size)
        from bench.throughput import capture_tile, write_collection

        coll = write_collection(tmp / "tile", 0.25 if quick else 1)
        (folder,) = [p for p in coll.iterdir() if p.is_dir()]
        tiles = {"benchmark capture": capture_tile(folder, 96 if quick else 256)}
        # a matte scene, where the lobe goal stops LM on almost every pixel (its light positions
        # as directions from the painting's centre: a timing tile)
        (matte,) = [src for src in sources if Path(src.folder).name == "watercolour-rough"]
        tiles["watercolour-rough"] = real_tile(Path(matte.folder), 96 if quick else 256)
        if REALRTI.is_dir():
            real = real_sources(REALRTI)
            sources += real
            for src in real:
                tiles[src.id] = real_tile(Path(src.folder), 96 if quick else 256)
        else:
            skipped.append(f"the real captures ({REALRTI} is absent)")
        timing = time_searches(tiles, rounds=2 if quick else ROUNDS)
        rows = held_out(sources)
    report = {
        "started": started,
        "seconds": time.perf_counter() - t0,
        "quick": quick,
        "skipped": skipped,
        "machine": _machine(),
        "searches": {s: _search_record(s) for s in SEARCH_NAMES},
        "timing": timing,
        "heldout": rows,
    }
    from bench.charts import save_record

    save_record(report, out, "search", summarise, _chart, finished=True)
    return report


def _search_record(name: str) -> dict:
    from dataclasses import asdict

    from paintlight import _kernel

    return asdict(_kernel.SEARCHES[name])


def _machine() -> dict:
    import os
    import platform

    return {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "load_average_at_start": os.getloadavg()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--chart-only", action="store_true", help="redraw search.png from search.json")
    args = parser.parse_args(argv)
    if args.chart_only:
        out = Path(args.out)
        _chart(json.loads((out / "search.json").read_text()), out / "search.png")
        return 0
    report = run(Path(args.out), quick=args.quick)
    print(json.dumps(report["summary"], indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
