"""Chain benchmark: a synthetic capture through every command a user runs, from 1 to 100 megapixels.

For each size, ``workflow synth --size W H --lights 24`` writes one 24-light dome capture of 8-bit
TIFF photographs (band by band; not timed as part of the chain, its time is recorded apart), then
these commands run one after the other, each in its own process as on the command line, with
default settings:

``workflow ingest`` -> ``workflow run`` -> ``catalog render`` (PNG) -> ``catalog export --format
exr`` -> ``catalog publish``.

``workflow run`` is run without flags, as a new user runs it: a collection under 2 MP is fitted in
the run's own process, a larger one on a local cluster of 2 workers. A sampler polls ``/proc``
(``bench.throughput.TreeSampler``) and keeps the peak resident set (``VmHWM``) of each command's
main process and of every process it starts (the Dask scheduler's nanny and workers).

The record gives, per size and command, seconds, seconds per megapixel and that figure divided by
the same command's at 4 MP (the time target: within 1.5x), and the peaks (the memory target:
every process under 1.5 GB). Writes ``DIR/chain.json`` and ``DIR/chain.png`` after every size, so
a long run keeps what it did.

Usage: ``python -m bench.chain -o DIR [--sizes-mp 1 4 16 100] [--keep-synth DIR]``.
The 100 MP size needs about 25 GB of temporary disk (photographs, ingest staging, store).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from bench.charts import finish_time_memory_chart, plot_commands, save_record, two_panels
from bench.throughput import timed

N_LIGHTS = 24
SIZES_MP = (1, 4, 16, 100)
QUICK_SIZES_MP = (0.25, 1)
RSS_TARGET_MB = 1536.0
TIME_TARGET = 1.5
LIGHT = "0.3,0.1,0.95"


def size_for(mp: float) -> tuple[int, int]:
    """(W, H) of a 3:2 landscape painting of about ``mp`` megapixels (W a multiple of 8)."""
    W = int(round(math.sqrt(mp * 1e6 * 1.5) / 8)) * 8
    return W, int(round(mp * 1e6 / W))


def _bin(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def commands(collection: Path, home: Path, out: Path) -> dict[str, list[str]]:
    """The chain, in order: {label: argv}."""
    h = ["--home", str(home)]
    return {
        "ingest": [_bin("workflow"), "ingest", str(collection), *h],
        "run": [_bin("workflow"), "run", *h, "--silent"],
        "render_png": [_bin("catalog"), "render", "painting", "--light", LIGHT, "-o", str(out / "relit.png"),
                       *h, "--silent"],
        "export_exr": [_bin("catalog"), "export", "painting", "--format", "exr", "-o", str(out / "maps.exr"),
                       *h, "--silent"],
        "publish": [_bin("catalog"), "publish", "painting", "-o", str(out / "bundle"), *h, "--silent"],
    }


def synth(root: Path, mp: float, env: dict) -> tuple[Path, float]:
    """The collection for ``mp`` under ``root`` (reused when a previous run left it); its seconds."""
    W, H = size_for(mp)
    collection = root / f"synth-{W}x{H}"
    done = collection / ".complete"
    if done.exists():
        return collection, float(done.read_text())
    shutil.rmtree(collection, ignore_errors=True)
    r = timed([_bin("workflow"), "synth", str(collection), "--size", str(W), str(H),
               "--lights", str(N_LIGHTS), "--truth", str(root / f"truth-{W}x{H}"), "--silent"], env)
    done.write_text(repr(r["seconds"]))
    return collection, r["seconds"]


def run(out_dir, *, sizes_mp=SIZES_MP, keep_synth: Path | None = None) -> dict:
    """Run the chain at every size; write ``chain.json`` and ``chain.png``; return the report."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {"lights": N_LIGHTS, "cpus": os.cpu_count(), "rss_target_mb": RSS_TARGET_MB,
              "time_target_vs_4mp": TIME_TARGET,
              "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "sizes": []}
    env = {k: v for k, v in os.environ.items() if k != "PAINTLIGHT_HOME"}
    root = Path(tempfile.mkdtemp(prefix="paintlight-chain-"))
    synth_root = Path(keep_synth) if keep_synth else root
    synth_root.mkdir(parents=True, exist_ok=True)
    try:
        for mp in sizes_mp:
            collection, synth_seconds = synth(synth_root, mp, env)
            W, H = size_for(mp)
            home, out = root / "home", root / "out"
            shutil.rmtree(home, ignore_errors=True)
            shutil.rmtree(out, ignore_errors=True)
            out.mkdir()
            entry = {"megapixels": W * H / 1e6, "width": W, "height": H, "synth_seconds": synth_seconds,
                     "commands": {}}
            for label, cmd in commands(collection, home, out).items():
                r = timed(cmd, env)
                r.pop("stdout", None)
                r["seconds_per_mp"] = r["seconds"] / entry["megapixels"]
                entry["commands"][label] = r
                print(f"chain: {mp:g} MP {label}: {r['seconds']:.1f} s, main {r['main_peak_mb']:.0f} MB, "
                      f"others {[round(x) for x in r['worker_peaks_mb'][:3]]} MB", flush=True)
            entry["store_bytes"] = _tree_bytes(home / "captures")
            entry["asset_bytes"] = _tree_bytes(home / "assets")
            report["sizes"].append(entry)
            save_record(report, out_dir, "chain", summary, _chart)
            shutil.rmtree(home, ignore_errors=True)
            shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    save_record(report, out_dir, "chain", summary, _chart, finished=True)
    return report


def _tree_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def summary(report: dict) -> dict:
    """Per command: the worst peak of any process, and seconds per MP against the 4 MP value."""
    out = {}
    sizes = report["sizes"]
    labels = list(dict.fromkeys(k for e in sizes for k in e["commands"]))
    ref_entry = [e for e in sizes if abs(e["megapixels"] - 4.0) < 0.5]
    for label in labels:
        pts = [(e["megapixels"], e["commands"][label]) for e in sizes if label in e["commands"]]
        ref = ref_entry[0]["commands"][label]["seconds_per_mp"] if ref_entry else None
        ratios = [r["seconds_per_mp"] / ref for _, r in pts] if ref else None
        peak = max(max([r["main_peak_mb"], *r["worker_peaks_mb"]]) for _, r in pts)
        out[label] = {
            "megapixels": [mp for mp, _ in pts],
            "seconds": [r["seconds"] for _, r in pts],
            "seconds_per_mp_vs_4mp": ratios,
            "max_peak_mb": peak,
            "memory_target_met": peak <= report["rss_target_mb"],
            "time_target_met": (None if ratios is None
                                else all(x <= report["time_target_vs_4mp"] for x in ratios)),
        }
    return out


def _chart(report: dict, path: Path) -> None:
    fig, (ax_t, ax_m) = two_panels((11, 4.2))
    sizes = report["sizes"]
    labels = list(dict.fromkeys(k for e in sizes for k in e["commands"]))
    plot_commands(ax_t, ax_m, sizes, labels, lambda r: max([r["main_peak_mb"], *r["worker_peaks_mb"]]))
    finish_time_memory_chart(fig, ax_t, ax_m, report["rss_target_mb"], path,
                             f"{report['lights']}-light synthetic capture, ingest to publish, default "
                             f"settings, {report['cpus']} cores: each command in its own process",
                             memory_label="peak RSS of any process (MB)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results", help="output folder")
    parser.add_argument("--sizes-mp", type=float, nargs="+", default=list(SIZES_MP))
    parser.add_argument("--keep-synth", type=Path, help="keep (and reuse) the synthetic collections here")
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    args = parser.parse_args(argv)
    run(args.out, sizes_mp=QUICK_SIZES_MP if args.quick else args.sizes_mp, keep_synth=args.keep_synth)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
