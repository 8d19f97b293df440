"""Scale benchmark: wall time and peak memory of every command against the painting's size.

Two parts, each command timed in a fresh process (``bench.peak``: its own ``ru_maxrss``), the fit
first (it is the shorter part at the default sizes):

- **consumers**: a 24-light paper-model asset with 8 residual components (smooth known fields,
  ``bench.pipeline.painting_params``) is written straight into a catalog tile by tile at each size,
  then ``catalog render`` (PNG and EXR), ``catalog export`` (EXR, PNG previews; PTM up to
  ``--ptm-max-mp``) and ``catalog publish`` run on it.
- **fit**: a 24-light capture store (``bench.pipeline.write_capture_store``) is fitted by the real
  pipeline on a local cluster of 2 workers (``bench.pipeline._pipeline_run``), recording the main
  process's peak and each worker's (sampled from ``/proc/self/statm``).

Usage: ``python -m bench.scale -o DIR [--sizes-mp 1 4 16 64 100] [--fit-sizes-mp 1 4 16] [--quick]``
Writes ``DIR/scale.json`` and ``DIR/scale.png`` after every size (a long run keeps what it did).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.charts import finish_time_memory_chart, plot_commands, save_record, two_panels

N_LIGHTS = 24
N_COMPONENTS = 8
#: the memory target of every process (issue 13)
RSS_TARGET_MB = 1536.0
LIGHT = "0.3,0.1,0.95"


def size_for(mp: float) -> tuple[int, int]:
    """(H, W) of a 3:2 landscape painting of about ``mp`` megapixels."""
    W = int(round(math.sqrt(mp * 1e6 * 1.5)))
    return int(round(mp * 1e6 / W)), W


def write_asset(home: Path, asset_id: str, H: int, W: int, *, tile: int = 256) -> float:
    """Write a paper-model asset of ``H x W`` pixels tile by tile; returns the seconds it took."""
    from bench.pipeline import arc_directions, painting_params
    from catalog import store
    from catalog.api import Catalog

    t0 = time.perf_counter()
    K, M = N_LIGHTS, N_COMPONENTS
    dirs = arc_directions(K, step_deg=5.0)
    with Catalog(home) as cat:
        staging = cat.create_staging(
            asset_id, shape=(H, W), model="paper",
            param_shapes={"kd": (3,), "ks": (3,), "normal": (3,), "shininess": (), "lobe": ()},
            param_dtypes={"lobe": np.uint8}, channels=3, n_lights=K, n_components=M, coeff_bits=8,
            tile=tile,
        )
        group = store.open_staging(staging)
        m = np.arange(M)
        for r0 in range(0, H, tile):
            for c0 in range(0, W, tile):
                r1, c1 = min(H, r0 + tile), min(W, c0 + tile)
                h, w = r1 - r0, c1 - c0
                p = painting_params(r0, r1, c0, c1, H, W)
                for name, v in p.items():
                    tile_values = v.reshape(h, w, *v.shape[1:])
                    store.write_param_tile(group, name, slice(r0, r1), slice(c0, c1), tile_values)
                y = np.arange(r0, r1)[:, None, None] / H
                x = np.arange(c0, c1)[None, :, None] / W
                q = 127.5 + 120.0 * np.sin((m + 1) * 9.0 * x + (m + 2) * 5.0 * y + m)
                group["coeffs"][r0:r1, c0:c1] = q.astype(np.uint8)
        rng = np.random.default_rng(0)
        meta = {
            "model": "paper", "light_dirs": dirs, "light_kind": "directions", "rig": "arc",
            "width_mm": 600.0, "height_mm": 400.0, "colorspace": "srgb",
            "residual_mean": rng.normal(0, 0.005, (K, 3)), "residual_basis": rng.normal(0, 0.05, (M, K, 3)),
            "coeff_scale": np.full(M, 0.1 / 255), "coeff_bias": np.full(M, -0.05),
            "metadata": {"title": f"scale {H}x{W}", "medium": "oil"},
        }
        record = {"settings": {"model": "paper", "components": M, "bench": "scale"},
                  "metrics": {"fit_rms": None}}
        cat.publish(asset_id, staging, meta, record)
    return time.perf_counter() - t0


def _peak_run(out_json: Path, *args: str, env=None) -> dict:
    cmd = [sys.executable, "-m", "bench.peak", str(out_json), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode != 0 or not out_json.exists():
        raise RuntimeError(f"{' '.join(args)} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    return json.loads(out_json.read_text())


def consumer_commands(asset_id: str, work: Path, mp: float, ptm_max_mp: float) -> dict[str, list[str]]:
    """The commands measured on an asset: {label: argv after ``bench.peak OUT``}."""
    cmds = {
        "render_png": ["catalog", "render", asset_id, "--light", LIGHT, "-o", str(work / "r.png")],
        "render_exr": ["catalog", "render", asset_id, "--light", LIGHT, "-o", str(work / "r.exr")],
        "export_exr": ["catalog", "export", asset_id, "--format", "exr", "-o", str(work / "maps.exr")],
        "export_png": ["catalog", "export", asset_id, "--format", "png", "-o", str(work / "previews")],
        "publish": ["catalog", "publish", asset_id, "-o", str(work / "bundle")],
    }
    if mp <= ptm_max_mp:
        cmds["export_ptm"] = ["catalog", "export", asset_id, "--format", "ptm", "-o", str(work / "a.ptm")]
    return cmds


def _fit_child(home: str, out: str) -> None:
    # runs in its own process: the pipeline on 2 local workers; own peak and the workers'
    from bench.peak import peak_rss_mb
    from bench.pipeline import _pipeline_run
    from workflow.plan import Settings

    r = _pipeline_run(Path(home), 2, Settings(model="paper", components=N_COMPONENTS))
    r["main_peak_rss_mb"] = peak_rss_mb()
    Path(out).write_text(json.dumps(r, default=float))


def run(out_dir, *, sizes_mp, fit_sizes_mp, ptm_max_mp: float = 4.0, tile: int = 256) -> dict:
    """Run both parts; write ``scale.json`` and ``scale.png`` into ``out_dir``; return the report."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {"lights": N_LIGHTS, "components": N_COMPONENTS, "tile": tile, "cpus": os.cpu_count(),
              "rss_target_mb": RSS_TARGET_MB, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "consumers": [], "fit": []}
    root = Path(tempfile.mkdtemp(prefix="paintlight-scale-"))
    env = dict(os.environ, PAINTLIGHT_HOME=str(root / "home"))
    try:
        for mp in fit_sizes_mp:
            from bench.pipeline import arc_directions, painting_fill, write_capture_store

            H, W = size_for(mp)
            home = root / "fit-home"
            shutil.rmtree(home, ignore_errors=True)
            lights = arc_directions(N_LIGHTS, step_deg=5.0)
            t0 = time.perf_counter()
            write_capture_store(home, "scale", height=H, width=W, lights=lights, tile=tile,
                                fill=painting_fill(H, W, lights, variants=8), metadata={"medium": "oil"})
            gen = time.perf_counter() - t0
            out = root / "fit.json"
            child = [sys.executable, "-m", "bench.scale", "--fit-child", str(home), str(out)]
            subprocess.run(child, check=True)
            r = json.loads(out.read_text())
            r.update(megapixels=H * W / 1e6, height=H, width=W, write_capture_seconds=gen,
                     seconds_per_mp=r["wall_seconds"] / (H * W / 1e6))
            report["fit"].append(r)
            print(f"scale: fit {mp} MP: {r['wall_seconds']:.1f} s, main {r['main_peak_rss_mb']:.0f} MB, "
                  f"workers {[round(x) for x in r['worker_peak_rss_mb']]} MB", flush=True)
            save_record(report, out_dir, "scale", _summary, _chart)
            shutil.rmtree(home, ignore_errors=True)
        for mp in sizes_mp:
            H, W = size_for(mp)
            home = root / "home"
            shutil.rmtree(home, ignore_errors=True)
            entry = {"megapixels": H * W / 1e6, "height": H, "width": W,
                     "write_asset_seconds": write_asset(home, "scale", H, W, tile=tile), "commands": {}}
            work = root / "out"
            for label, args in consumer_commands("scale", work, mp, ptm_max_mp).items():
                shutil.rmtree(work, ignore_errors=True)
                work.mkdir()
                r = _peak_run(root / "peak.json", *args, "--silent", env=env)
                r["seconds_per_mp"] = r["seconds"] / entry["megapixels"]
                entry["commands"][label] = r
                print(f"scale: {mp} MP {label}: {r['seconds']:.1f} s, peak {r['peak_rss_mb']:.0f} MB",
                      flush=True)
            report["consumers"].append(entry)
            save_record(report, out_dir, "scale", _summary, _chart)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    save_record(report, out_dir, "scale", _summary, _chart, finished=True)
    return report


def _summary(report: dict) -> dict:
    # the targets: every peak under RSS_TARGET_MB; time per MP within 1.5x of the 4 MP value
    out = {}
    runs = report["consumers"]
    labels = sorted({k for e in runs for k in e["commands"]})
    for label in labels:
        pts = [(e["megapixels"], e["commands"][label]) for e in runs if label in e["commands"]]
        ref = [r["seconds_per_mp"] for mp, r in pts if abs(mp - 4.0) < 0.5]
        out[label] = {
            "max_peak_rss_mb": max(r["peak_rss_mb"] for _, r in pts),
            "seconds_per_mp_vs_4mp": ([r["seconds_per_mp"] / ref[0] for _, r in pts] if ref else None),
        }
    if report["fit"]:
        fits = report["fit"]
        ref = [f["seconds_per_mp"] for f in fits if abs(f["megapixels"] - 4.0) < 0.5]
        out["fit"] = {
            "max_main_peak_rss_mb": max(f["main_peak_rss_mb"] for f in fits),
            "max_worker_peak_rss_mb": max(max(f["worker_peak_rss_mb"]) for f in fits),
            "seconds_per_mp_vs_4mp": [f["seconds_per_mp"] / ref[0] for f in fits] if ref else None,
        }
    return out


def _chart(report: dict, path: Path) -> None:
    fig, (ax_t, ax_m) = two_panels((11, 4.2))
    runs = report["consumers"]
    labels = sorted({k for e in runs for k in e["commands"]})
    plot_commands(ax_t, ax_m, runs, labels, lambda r: r["peak_rss_mb"])
    if report["fit"]:
        mp = [f["megapixels"] for f in report["fit"]]
        ax_t.plot(mp, [f["seconds_per_mp"] for f in report["fit"]], "s--k", label="fit (2 workers)")
        ax_m.plot(mp, [f["main_peak_rss_mb"] for f in report["fit"]], "s--k", label="fit: main")
        ax_m.plot(mp, [max(f["worker_peak_rss_mb"]) for f in report["fit"]], "^:k", label="fit: worst worker")
    finish_time_memory_chart(fig, ax_t, ax_m, report["rss_target_mb"], path,
                             f"{report['lights']}-light paper asset, {report['components']} components, "
                             f"{report['cpus']} cores: each command in its own process")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--fit-child"]:
        _fit_child(argv[1], argv[2])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results", help="output folder")
    parser.add_argument("--sizes-mp", type=float, nargs="+", default=[1, 4, 16, 64, 100])
    parser.add_argument("--fit-sizes-mp", type=float, nargs="*", default=[1, 4, 16])
    parser.add_argument("--ptm-max-mp", type=float, default=4.0, help="largest size exported as PTM")
    parser.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes_mp, args.fit_sizes_mp = [0.25, 1], [0.25]
    run(args.out, sizes_mp=args.sizes_mp, fit_sizes_mp=args.fit_sizes_mp, ptm_max_mp=args.ptm_max_mp)
    print(f"bench: results in {args.out}/ (scale.json, scale.png)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
