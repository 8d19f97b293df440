"""Kernel benchmark: pixels per second of every model on a synthetic tile, against scipy.

The tile is ``paintlight.synth.make_oil`` (43 lights on the paper's arc, positions in mm, so the
light directions are per pixel, RGB, about 2 % of the samples saturated), 256 x 256 pixels
(``quick``: 96 x 96), fitted on one numba thread (rates per core). In the same run,
``scipy.optimize.least_squares`` fits a sample of the same pixels one at a time with the same
objective (``paintlight._kernel_reference``), from several starts (the accuracy reference) and
from one start; the report gives both rates, the ratios, and how our cost compares with the
reference's on the sample.

Machines are shared: each of our fits is timed ``REPEATS`` times and the fastest kept; besides
wall-clock rates, rates per CPU-second of this process are given (``pixels_per_cpu_s``), and the
load average at the start. The paper model is also timed on all of numba's threads
(``paper_all_threads``: what one process of a run can use). Also recorded: the residual of the
paper fit at its parameters, fused (``Model.residuals``, numba) against the generic numpy
evaluation, and the numba compile time of ``python -m paintlight.warm`` (what ``make install``
pays) from an empty cache and from a full one, each in a fresh process.

Usage: ``python -m bench.kernel -o DIR [--quick]`` (writes ``DIR/kernel.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

#: each of our fits is timed this many times and the fastest kept: on a shared machine the other
#: tenants only ever slow a run down, so the minimum is the best estimate of the code's own cost
REPEATS = 3


def _timed(fn, repeats: int = 1):
    """``(result, wall seconds, CPU seconds)`` of ``fn()``, the fastest of ``repeats`` runs."""
    best = None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if best is None or wall < best[1]:
            best = (out, wall, cpu)
    return best


def _tile(quick: bool):
    from paintlight import geometry, synth

    W, H = (96, 96) if quick else (256, 256)
    cap = synth.make_oil(width=W, height=H, seed=0)
    K, H, W, C = cap.images.shape
    stack = np.ascontiguousarray(cap.images.transpose(1, 2, 0, 3).reshape(H * W, K, C))
    sat = np.ascontiguousarray(cap.truth["saturated"].transpose(1, 2, 0, 3).reshape(H * W, K, C))
    xy = geometry.pixel_positions_mm(slice(0, H), slice(0, W), H, W, cap.width_mm, cap.height_mm)
    L = geometry.light_directions(cap.lights, cap.light_kind, xy)
    V = geometry.view_directions(cap.camera_mm, xy) if cap.camera_mm is not None else None
    return cap, stack, sat, L, V


def _pipeline_paper_dome(quick: bool, n_threads: int) -> tuple[dict, dict]:
    """The tile and the rates of ``workflow run --model paper``'s model on a synthetic dome tile."""
    from paintlight import _kernel, synth
    from paintlight.models import get_model
    from workflow.stages import PEAK_MARGIN

    W, H = (96, 96) if quick else (256, 256)
    cap = synth.make_dome(width=W, height=H, seed=0)
    K, H, W, C = cap.images.shape
    stack = np.ascontiguousarray(cap.images.transpose(1, 2, 0, 3).reshape(H * W, K, C))
    sat = np.ascontiguousarray(cap.truth["saturated"].transpose(1, 2, 0, 3).reshape(H * W, K, C))
    model = get_model("auto", rig="dome", peak_margin=PEAK_MARGIN)
    model.fit(stack[:64], cap.lights, saturated=sat[:64])
    fit, wall, cpu = _timed(lambda: model.fit(stack, cap.lights, saturated=sat), REPEATS)
    row = {
        "model": f"auto, rig dome, peak_margin {PEAK_MARGIN}",
        "pixels_per_s": len(stack) / wall,
        "pixels_per_cpu_s": len(stack) / max(cpu, 1e-9),
        "seconds": wall,
        "median_fit_rms": float(np.median(fit.diagnostics["fit_rms"])),
        "lobe_fraction": float(np.mean(fit.params["lobe"] > 0)),
    }
    nb = _kernel.NUMBA
    if nb is not None and n_threads > 1:
        nb.numba.set_num_threads(n_threads)
        _, wall, _ = _timed(lambda: model.fit(stack, cap.lights, saturated=sat), REPEATS)
        nb.numba.set_num_threads(1)
        row["all_threads_pixels_per_s"] = len(stack) / wall
    tile = {"pixels": len(stack), "lights": K, "channels": C, "source": "paintlight.synth.make_dome",
            "saturated_fraction": float(sat.mean()), "per_pixel_lights": False}
    return tile, row


def _compile_seconds() -> dict:
    """Wall seconds of ``python -m paintlight.warm`` with an empty numba cache, then a full one."""
    import subprocess
    import sys
    import tempfile

    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold_s", "warm_s"):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "paintlight.warm"], check=True, env=env)
            out[label] = time.perf_counter() - t0
    return out


def run(out_dir, quick: bool = False) -> dict:
    """Run the benchmark, write ``out_dir/kernel.json``, print one line, return the record."""
    from paintlight import _kernel, _kernel_reference, geometry
    from paintlight.fit import censored_cost
    from paintlight.models import get_model
    from paintlight.models.base import Model
    from paintlight.models.paper import lobe_vectors

    nb = _kernel.NUMBA
    n_threads = 1 if nb is None else nb.threads()
    if nb is not None:
        nb.numba.set_num_threads(1)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    cap, stack, sat, L, V = _tile(quick)
    P, K, C = stack.shape
    rec = {
        "tile": {
            "pixels": P,
            "lights": K,
            "channels": C,
            "source": "paintlight.synth.make_oil",
            "saturated_fraction": float(sat.mean()),
            "per_pixel_lights": L.ndim == 3,
        },
        "load_average_1min": load,
        "repeats": REPEATS,
        "numba": {"available": nb is not None, "threads": 0 if nb is None else nb.threads()},
        "models": {},
    }
    # warm the numba cache (compilation is not fitting)
    for name in ("paper", "diffuse", "auto", "ptm"):
        m64 = get_model(name)
        f64 = m64.fit(stack[:64], L[:64], V=None if V is None else V[:64], saturated=sat[:64])
        m64.residuals(f64.params, stack[:64], L[:64], None if V is None else V[:64], sat[:64])
    fits = {}
    runs = [
        ("paper", {}),
        ("paper_uncensored", {"censor": False}),
        ("diffuse", {}),
        ("auto", {}),
        ("ptm", {}),
        ("hsh2", {}),
        ("hsh3", {}),
    ]
    for label, opts in runs:
        name = label.split("_")[0]
        model = get_model(name, **opts)
        fit, wall, cpu = _timed(lambda model=model: model.fit(stack, L, V=V, saturated=sat), REPEATS)
        fits[label] = (model, fit)
        rec["models"][label] = {
            "pixels_per_s": P / wall,
            "pixels_per_cpu_s": P / max(cpu, 1e-9),
            "seconds": wall,
            "median_fit_rms": float(np.median(fit.diagnostics["fit_rms"])),
            "converged": float(fit.diagnostics["converged"].mean()),
        }
    if nb is not None and n_threads > 1:
        nb.numba.set_num_threads(n_threads)
        model = get_model("paper")
        _, wall, cpu = _timed(lambda: model.fit(stack, L, V=V, saturated=sat), REPEATS)
        nb.numba.set_num_threads(1)
        rec["models"]["paper_all_threads"] = {
            "threads": n_threads,
            "pixels_per_s": P / wall,
            "pixels_per_cpu_s": P / max(cpu, 1e-9),
            "seconds": wall,
        }
    # the pipeline's paper model (``workflow run --model paper``: auto, capped lobe) on a dome
    # tile (one set of light directions, a two-angle normal): the end-to-end benchmark's case
    rec["dome_tile"], rec["models"]["pipeline_paper_dome"] = _pipeline_paper_dome(quick, n_threads)
    # the pure-numpy engine on part of the tile (same algorithm, same answers)
    n_np = min(P, 5000 if quick else 20000)
    sl = slice(0, n_np)
    model_np = get_model("paper", engine="numpy")
    fit_np, wall, cpu = _timed(
        lambda: model_np.fit(stack[sl], L[sl], V=None if V is None else V[sl], saturated=sat[sl])
    )
    rec["models"]["paper_numpy_engine"] = {
        "pixels_per_s": n_np / wall,
        "pixels_per_cpu_s": n_np / max(cpu, 1e-9),
        "pixels": n_np,
    }
    model, fit = fits["paper"]
    c_nb = censored_cost(
        model,
        {k: v[sl] for k, v in fit.params.items()},
        stack[sl],
        L[sl],
        None if V is None else V[sl],
        sat[sl],
    )
    c_np = censored_cost(model, fit_np.params, stack[sl], L[sl], None if V is None else V[sl], sat[sl])
    rec["engines_agree_fraction"] = float(np.mean(np.abs(c_nb / np.maximum(c_np, 1e-15) - 1) < 1e-3))
    ang = np.degrees(
        np.arccos(np.clip(np.sum(fit.params["normal"][sl] * fit_np.params["normal"], axis=1), -1.0, 1.0))
    )
    rec["engines_normal_within_0.1deg_fraction"] = float(np.mean(ang < 0.1))
    # the linear baselines: numba normal equations against the numpy ones, same pixels
    if nb is not None:
        lin = {}
        for name in ("ptm", "hsh2", "hsh3"):
            m_lin, f_lin = fits[name]
            numpy_model = get_model(name, engine="numpy")
            f_ref, wall_ref, _ = _timed(lambda numpy_model=numpy_model: numpy_model.fit(stack[sl], L[sl]))
            ref = f_ref.params["coef"]
            lin[name] = {
                "max_coef_diff_relative": float(
                    np.abs(f_lin.params["coef"][sl] - ref).max() / max(np.abs(ref).max(), 1e-12)
                ),
                "max_fit_rms_diff": float(
                    np.abs(f_lin.diagnostics["fit_rms"][sl] - f_ref.diagnostics["fit_rms"]).max()
                ),
                "numpy_pixels_per_s": n_np / wall_ref,
            }
        rec["linear_engines_agree"] = lin
    # the residual at the fitted parameters: fused (what the pipeline uses) against numpy
    r_fused, w_fused, _ = _timed(lambda: model.residuals(fit.params, stack, L, V, sat), REPEATS)
    r_numpy, w_numpy, _ = _timed(lambda: Model.residuals(model, fit.params, stack, L, V, sat), REPEATS)
    rec["paper_residual"] = {
        "fused_pixels_per_s": P / w_fused,
        "numpy_pixels_per_s": P / w_numpy,
        "max_abs_diff": float(np.abs(r_fused - r_numpy).max()),
    }

    # scipy per pixel on a sample, same objective (shadow flags as the kernel found none/any)
    rng = np.random.default_rng(0)
    n_ref = 20 if quick else 100
    sample = np.sort(rng.choice(P, n_ref, replace=False))
    rig = geometry.rig_kind(L)
    geo = _kernel.Geometry(rig, geometry.arc_axis(L.mean(axis=0)), model.max_tilt)
    Vv = np.float32([0, 0, 1]) if V is None else V
    X = lobe_vectors(L, Vv, model.lobe)
    keep = np.ones(K, bool)
    ours = censored_cost(model, fit.params, stack, L, V, sat)[sample]

    def scipy_multi():
        return np.array(
            [
                _kernel_reference.fit_pixel(
                    stack[p], sat[p], keep, L[p].astype(np.float64), X[p].astype(np.float64), geo
                )[1]
                for p in sample
            ]
        )

    def scipy_single():
        return np.array(
            [
                _kernel_reference.fit_pixel(
                    stack[p],
                    sat[p],
                    keep,
                    L[p].astype(np.float64),
                    X[p].astype(np.float64),
                    geo,
                    starts=_kernel_reference.default_starts(stack[p], geo, slopes=(0.0,), shininess=(30.0,)),
                )[1]
                for p in sample
            ]
        )

    ref_multi, w_multi, _ = _timed(scipy_multi)
    ref_single, w_single, _ = _timed(scipy_single)
    ratio = ours / np.maximum(ref_multi, 1e-15)
    paper_rate = rec["models"]["paper"]["pixels_per_s"]
    rec["scipy"] = {
        "sample_pixels": n_ref,
        "multistart_starts": len(_kernel_reference.default_starts(stack[0], geo)),
        "multistart_pixels_per_s": n_ref / w_multi,
        "single_start_pixels_per_s": n_ref / w_single,
        "speedup_vs_multistart": paper_rate / (n_ref / w_multi),
        "speedup_vs_single_start": paper_rate / (n_ref / w_single),
        "our_cost_over_reference": {
            "median": float(np.median(ratio)),
            "p99": float(np.percentile(ratio, 99)),
            "fraction_within_1pct": float(np.mean(ratio <= 1.01)),
            "single_start_fraction_within_1pct": float(np.mean(ref_single <= 1.01 * ref_multi)),
        },
    }
    if nb is not None and not quick:
        rec["numba"]["compile"] = _compile_seconds()
    (out_dir / "kernel.json").write_text(json.dumps(rec, indent=2, default=float))
    m = rec["models"]
    print(
        f"kernel: paper {m['paper']['pixels_per_s']:,.0f} px/s "
        f"({m['paper']['pixels_per_cpu_s']:,.0f} per CPU-s; censored, {P:,} px, {K} lights, "
        f"{rec['numba']['threads']} threads, load {load if load is None else round(load, 1)}), "
        + (f"paper on {n_threads} threads {m['paper_all_threads']['pixels_per_s']:,.0f}, "
           if "paper_all_threads" in m else "")
        + f"pipeline paper on a dome tile {m['pipeline_paper_dome']['pixels_per_s']:,.0f}, "
        + f"diffuse {m['diffuse']['pixels_per_s']:,.0f}, auto {m['auto']['pixels_per_s']:,.0f}, "
        f"ptm {m['ptm']['pixels_per_s']:,.0f}; "
        f"{rec['scipy']['speedup_vs_multistart']:,.0f}x scipy multistart "
        f"({rec['scipy']['speedup_vs_single_start']:,.0f}x single start); cost within 1% of scipy on "
        f"{100 * rec['scipy']['our_cost_over_reference']['fraction_within_1pct']:.0f}% of the sample"
    )
    return rec


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results", help="output folder")
    parser.add_argument("--quick", action="store_true", help="small tile (smoke run)")
    args = parser.parse_args(argv)
    run(args.out, quick=args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
