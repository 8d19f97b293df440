"""Stability where methods fail: synthetic sweeps that break methods on purpose.

Each sweep turns one ``paintlight.synth`` knob away from the clean capture, writes the capture as
``workflow synth`` writes it, and scores every method on every condition on the path of
:mod:`workflow.evaluate` (ingest, ``run_home``, render of the published asset):

=============  ==============  ==========================================================
sweep          knob            what it breaks
=============  ==============  ==========================================================
saturation     ``exposure``    clipped highlights (0 to 30 % of samples at the clip level)
shadows        ``relief``      cast shadows from a higher height field
noise          ``noise``       sensor noise (std, linear units)
lights         ``n_lights``    6 to 48 lights (fewer lights than parameters: a fit error)
spread         ``spread_deg``  every light within this angle of the view axis
metallic       ``metallic``    coloured specular, no diffuse (a coin, gold leaf)
=============  ==============  ==========================================================

The noise, lights and spread sweeps are scored against the *clean* capture's held-out
photographs (same painting and pixels, the default rig and noise): a fit from six lights, or from
lights all within 30 degrees of the axis, must still relight the painting from everywhere the
full rig lights it, and a noisy fit is judged against the painting, not against more noise. Held
out from the narrow rig itself, a narrow-spread fit looks better, not worse (its own held-out
lights are as close to the axis as its training lights).

A method *fails* on a condition when its held-out render is not finite anywhere, when the
fraction of its pixels that did not converge is more than :data:`FAIL_NONCONVERGED`
above that on the clean capture (the kernel flags a few pixels even on clean data), when its held-out
PSNR is more than :data:`FAIL_DROP_DB` below its PSNR on the clean capture, or
when it cannot be fitted at all. The failure rate of a method in a sweep is the fraction of the
sweep's conditions it fails.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workflow import evaluate as ev
from workflow.progress import ProgressCallback, no_progress

FAIL_DROP_DB = 3.0
FAIL_NONCONVERGED = 0.05

STRESS_FIELDS = (
    "sweep",  # saturation | shadows | noise | lights | spread | metallic
    "knob",  # the paintlight.synth knob the sweep turns
    "value",  # the knob's value
    "x",  # what the chart's x axis shows (e.g. the measured saturated fraction)
    "x_label",
    "method",
    "model",
    "components",
    "heldout_psnr",
    "heldout_rms",
    "clean_psnr",  # the same method on the clean capture
    "psnr_drop_db",  # clean_psnr - heldout_psnr
    "nonfinite_frac",
    "nonconverged_frac",
    "saturated_frac",  # fraction of samples at the clip level in the capture
    "shadowed_frac",  # fraction of samples in cast shadow (synthetic truth)
    "tested_on",  # "own" held-out lights, or the "clean" capture's (noise, lights, spread sweeps)
    "failed",  # fit error, nonfinite > 0, nonconverged > clean + FAIL_NONCONVERGED, drop > FAIL_DROP_DB
    "error",  # why the method has no asset (null when it has)
)


@dataclass(frozen=True)
class Sweep:
    name: str
    knob: str
    values: tuple
    x_label: str
    #: for "saturation": the values are target saturated fractions, reached by searching exposure
    target_saturation: bool = False
    #: score against the clean capture's held-out photographs (same painting, default rig and
    #: noise) instead of the condition's own: a narrow-spread or few-light fit must relight the
    #: whole rig, and a noisy fit is judged against what the painting looks like
    test_on_clean: bool = False


SWEEPS = (
    Sweep("saturation", "exposure", (0.0, 0.05, 0.10, 0.20, 0.30), "saturated samples (fraction)", True),
    Sweep("shadows", "relief", (0.0, 1.0, 2.0, 4.0, 8.0), "relief (height scale; 1 = default)"),
    Sweep(
        "noise",
        "noise",
        (0.0, 0.003, 0.01, 0.02, 0.04),
        "noise std (linear; 0.003 = default)",
        test_on_clean=True,
    ),
    Sweep("lights", "n_lights", (6, 9, 12, 24, 36, 48), "number of lights", test_on_clean=True),
    Sweep(
        "spread",
        "spread_deg",
        (75.0, 60.0, 45.0, 30.0, 15.0),
        "max light angle from the axis (deg)",
        test_on_clean=True,
    ),
    Sweep("metallic", "metallic", (0.0, 0.15, 0.5, 1.0), "fraction of the area gilded (metal)"),
)
QUICK_VALUES = {
    "saturation": (0.0, 0.15, 0.30),
    "shadows": (0.0, 4.0),
    "noise": (0.0, 0.02),
    "lights": (6, 12, 48),
    "spread": (60.0, 30.0),
    "metallic": (0.0, 1.0),
}


def _make(base: str, width: int, height: int, seed: int, **knobs):
    from paintlight import synth

    maker = {"oil": synth.make_oil, "dome": synth.make_dome, "watercolour": synth.make_watercolour}[base]
    return maker(width=width, height=height, seed=seed, **knobs)


def exposure_for_saturation(
    target: float, base: str, width: int, height: int, seed: int, tol: float = 0.01
) -> float:
    """The synth ``exposure`` at which about ``target`` of the samples are at the clip level.

    The saturated fraction grows monotonically with exposure, so a bisection on log exposure
    finds it (tolerance ``tol`` in fraction) in a dozen small renders. ``target = 0`` gives the
    exposure (halving from 1) at which nothing saturates.
    """

    def frac(e):
        sc = _make(base, width, height, seed, exposure=e)
        return float(np.mean(np.asarray(sc.images) >= 1.0))

    if target <= 0:
        e = 1.0
        while frac(e) > 0 and e > 1e-3:
            e *= 0.5
        return e
    lo, hi = math.log(0.25), math.log(2.0)
    while frac(math.exp(lo)) > target and lo > math.log(1e-3):
        lo -= math.log(4.0)
    while frac(math.exp(hi)) < target and hi < math.log(1e4):
        hi += math.log(4.0)
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        f = frac(math.exp(mid))
        if abs(f - target) <= tol:
            return math.exp(mid)
        lo, hi = (mid, hi) if f < target else (lo, mid)
    return math.exp(0.5 * (lo + hi))


def _stress_rows(src, methods, holdout_every: int, test_source=None) -> tuple[list[dict], dict]:
    """The rows of one condition, as ``workflow.evaluate.evaluate_capture`` scores it (errors kept as
    rows, no Figure 12, every pixel scored)."""
    info, rows, _ = ev.evaluate_capture(
        src,
        methods,
        holdout_every=holdout_every,
        sample_pixels=None,
        fig12_components=None,
        record_errors=True,
        test_source=test_source,
    )
    return rows, info


def _condition_rows(
    sweep: Sweep, value, x, src, methods, clean: dict, holdout_every: int, clean_src, saturated_frac: float
) -> list[dict]:
    rows, _ = _stress_rows(src, methods, holdout_every, clean_src if sweep.test_on_clean else None)
    out = []
    for r in rows:
        psnr = r["heldout_psnr"]
        c, c_nonconv = clean.get(r["method"], (None, None))
        drop = None if (psnr is None or c is None) else c - psnr
        # the kernel flags some pixels not converged even on clean data: what fails is a rise
        more_nonconv = (r["nonconverged_frac"] or 0.0) - (c_nonconv or 0.0)
        failed = (
            r["error"] is not None
            or (r["nonfinite_frac"] or 0.0) > 0.0
            or more_nonconv > FAIL_NONCONVERGED
            or (drop is not None and drop > FAIL_DROP_DB)
        )
        out.append(
            {
                "sweep": sweep.name,
                "knob": sweep.knob,
                "value": value,
                "x": x,
                "x_label": sweep.x_label,
                "method": r["method"],
                "model": r["model"],
                "components": r["components"],
                "heldout_psnr": psnr,
                "heldout_rms": r["heldout_rms"],
                "clean_psnr": c,
                "psnr_drop_db": drop,
                "nonfinite_frac": r["nonfinite_frac"],
                "nonconverged_frac": r["nonconverged_frac"],
                "saturated_frac": saturated_frac,
                "shadowed_frac": src.info.get("shadowed_frac"),
                "tested_on": "clean" if sweep.test_on_clean else "own",
                "failed": bool(failed),
                "error": r["error"],
            }
        )
    return out


def _condition_id(base: str, knobs: dict) -> str:
    return f"{base}-" + (
        "-".join(f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in knobs.items()) or "clean"
    )


def _write(root: Path, base, width, height, seed, **knobs):
    """A condition's capture written as ``workflow synth`` writes it; (source, saturated fraction)."""
    sc = _make(base, width, height, seed, **knobs)
    src = ev.write_synthetic(sc, root, source="synthetic", capture_id=_condition_id(base, knobs))
    return src, float(np.mean(sc.truth["saturated"]))


def run_stress(
    methods: Sequence[ev.Method],
    *,
    base: str = "dome",
    width: int = 64,
    height: int = 48,
    seed: int = 0,
    sweeps: Sequence[str] | None = None,
    quick: bool = False,
    holdout_every: int = 6,
    progress: ProgressCallback = no_progress,
) -> dict:
    """Run the sweeps through the pipeline's path; the dict ``stress.json`` holds.

    Returns
    -------
    dict
        ``conditions`` (one row per sweep x value x method, keys :data:`STRESS_FIELDS`),
        ``clean`` (method -> PSNR on the clean capture), ``failure_rates`` (sweep -> method ->
        fraction of conditions failed), ``settings``.
    """
    import tempfile

    chosen = [s for s in SWEEPS if sweeps is None or s.name in sweeps]
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="paintlight-stress-") as tmp:
        root = Path(tmp)
        clean_src, _ = _write(root, base, width, height, seed)
        clean_rows, _ = _stress_rows(clean_src, methods, holdout_every)
        ok = [r for r in clean_rows if r["heldout_psnr"] is not None]
        clean = {r["method"]: r["heldout_psnr"] for r in ok}
        clean_lookup = {r["method"]: (r["heldout_psnr"], r["nonconverged_frac"]) for r in ok}
        total = sum(len(QUICK_VALUES[s.name] if quick else s.values) for s in chosen)
        done = 0
        for sw in chosen:
            for v in QUICK_VALUES[sw.name] if quick else sw.values:
                progress(f"stress {sw.name} {sw.knob}={v}", done, total)
                if sw.target_saturation:
                    e = float(exposure_for_saturation(float(v), base, width, height, seed))
                    src, sat = _write(root, base, width, height, seed, exposure=e)
                    value, x = e, sat
                else:
                    kn = {sw.knob: (int(v) if sw.knob == "n_lights" else float(v))}
                    src, sat = _write(root, base, width, height, seed, **kn)
                    value, x = kn[sw.knob], kn[sw.knob]
                rows.extend(
                    _condition_rows(sw, value, x, src, methods, clean_lookup, holdout_every, clean_src, sat)
                )
                done += 1
    progress("stress done", total, total)
    rates: dict[str, dict[str, float]] = {}
    for sw in chosen:
        rs = [r for r in rows if r["sweep"] == sw.name]
        rates[sw.name] = {
            m: float(np.mean([r["failed"] for r in rs if r["method"] == m]))
            for m in dict.fromkeys(r["method"] for r in rs)
        }
    return {
        "schema_version": ev.SCHEMA_VERSION,
        "kind": "stress",
        "settings": {
            "base": base,
            "width": width,
            "height": height,
            "seed": seed,
            "quick": quick,
            "holdout_every": holdout_every,
            "fail_drop_db": FAIL_DROP_DB,
            "fail_nonconverged": FAIL_NONCONVERGED,
            "sweeps": {
                s.name: {
                    "knob": s.knob,
                    "values": list(QUICK_VALUES[s.name] if quick else s.values),
                    "x_label": s.x_label,
                }
                for s in chosen
            },
        },
        "fields": list(STRESS_FIELDS),
        "clean": clean,
        "conditions": rows,
        "failure_rates": rates,
    }


def write_stress(result: dict, out: Path) -> dict[str, Path]:
    """stress.json, stress.csv and stress_<sweep>.png into ``out``."""
    from workflow import evaluate_charts as ch
    from workflow import evaluate_report as rep

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "stress_json": rep.write_json(result, out / "stress.json"),
        "stress_csv": rep.write_csv(result["conditions"], STRESS_FIELDS, out / "stress.csv"),
    }
    for sweep in result["settings"]["sweeps"]:
        files[f"stress_{sweep}"] = ch.chart_sweep(
            result["conditions"], sweep, out / f"stress_{sweep}.png", FAIL_DROP_DB
        )
    return files
