"""Stability where methods fail: synthetic sweeps that break methods on purpose.

Each sweep turns one ``paintlight.synth`` knob away from the clean capture and scores every method
on every condition with the held-out protocol of :mod:`workflow.evaluate`:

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
fraction of its pixels that did not converge is more than :data:`workflow.evaluate.FAIL_NONCONVERGED`
above that on the clean capture (the kernel flags a few pixels even on clean data), when its held-out
PSNR is more than :data:`workflow.evaluate.FAIL_DROP_DB` below its PSNR on the clean capture, or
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


def _stress_rows(cap, specs, holdout_every: int, test_capture=None) -> list[dict]:
    """``evaluate_capture`` rows as every stress condition is scored (errors kept as rows, no
    figure 12, 5000 sampled pixels, every method run even when two coincide)."""
    rows, _ = ev.evaluate_capture(
        cap,
        specs,
        holdout_every=holdout_every,
        fig12_model=None,
        record_errors=True,
        sample_pixels=5000,
        dedupe=False,
        test_capture=test_capture,
    )
    return rows


def _condition_rows(
    sweep: Sweep, value, x, cap, specs, clean: dict, holdout_every: int, clean_cap
) -> list[dict]:
    rows = _stress_rows(cap, specs, holdout_every, clean_cap if sweep.test_on_clean else None)
    sat_frac = float(np.mean(cap.saturated))
    shadowed = cap.metadata.get("_shadowed_frac")
    out = []
    for r in rows:
        psnr = r["heldout_psnr"]
        # a "+sel" method is compared with the same rule on the clean capture (the count it
        # selects may differ under stress); a fixed method with itself
        key = ("sel", r["model"]) if r["selected"] else ("fixed", r["method"])
        c, c_nonconv = clean.get(key, (None, None))
        drop = None if (psnr is None or c is None) else c - psnr
        # the kernel flags some pixels not converged even on clean data: what fails is a rise
        more_nonconv = (r["nonconverged_frac"] or 0.0) - (c_nonconv or 0.0)
        failed = (
            r["error"] is not None
            or (r["nonfinite_frac"] or 0.0) > 0.0
            or more_nonconv > ev.FAIL_NONCONVERGED
            or (drop is not None and drop > ev.FAIL_DROP_DB)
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
                "saturated_frac": sat_frac,
                "shadowed_frac": shadowed,
                "failed": bool(failed),
                "error": r["error"],
                "selected": r["selected"],
                "tested_on": "clean" if sweep.test_on_clean else "own",
            }
        )
    return out


def _capture(base, width, height, seed, **knobs):
    sc = _make(base, width, height, seed, **knobs)
    cap = ev.from_synth(sc)
    sh = sc.truth.get("shadowed") if isinstance(sc.truth, dict) else None
    cap.metadata["_shadowed_frac"] = None if sh is None else float(np.mean(sh))
    cap.id = f"{base}:" + (
        ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in knobs.items()) or "clean"
    )
    return cap


def run_stress(
    specs: Sequence[ev.MethodSpec],
    *,
    base: str = "dome",
    width: int = 64,
    height: int = 48,
    seed: int = 0,
    sweeps: Sequence[str] | None = None,
    quick: bool = False,
    holdout_every: int = 6,
    progress: ev.Progress = ev._noop,
) -> dict:
    """Run the sweeps; the dict ``stress.json`` holds.

    Returns
    -------
    dict
        ``conditions`` (one row per sweep x value x method, keys :data:`workflow.evaluate.STRESS_FIELDS`),
        ``clean`` (method -> PSNR on the clean capture), ``failure_rates`` (sweep -> method ->
        fraction of conditions failed), ``settings``.
    """
    chosen = [s for s in SWEEPS if sweeps is None or s.name in sweeps]
    clean_cap = _capture(base, width, height, seed)
    clean_rows = _stress_rows(clean_cap, specs, holdout_every)
    ok = [r for r in clean_rows if r["heldout_psnr"] is not None]
    clean = {_rule_name(r): r["heldout_psnr"] for r in ok}
    clean_lookup = {}
    for r in ok:
        key = ("sel", r["model"]) if r["selected"] else ("fixed", r["method"])
        clean_lookup[key] = (r["heldout_psnr"], r["nonconverged_frac"])
    rows: list[dict] = []
    total = sum(len(QUICK_VALUES[s.name] if quick else s.values) for s in chosen)
    done = 0
    for sw in chosen:
        values = QUICK_VALUES[sw.name] if quick else sw.values
        for v in values:
            progress(f"stress {sw.name} {sw.knob}={v}", done, total)
            if sw.target_saturation:
                e = exposure_for_saturation(float(v), base, width, height, seed)
                cap = _capture(base, width, height, seed, exposure=float(e))
                value, x = float(e), float(np.mean(cap.saturated))
            else:
                kn = {sw.knob: (int(v) if sw.knob == "n_lights" else float(v))}
                cap = _capture(base, width, height, seed, **kn)
                value, x = kn[sw.knob], kn[sw.knob]
            rows.extend(_condition_rows(sw, value, x, cap, specs, clean_lookup, holdout_every, clean_cap))
            done += 1
    progress("stress done", total, total)
    rates: dict[str, dict[str, float]] = {}
    for sw in chosen:
        rs = [r for r in rows if r["sweep"] == sw.name]
        rates[sw.name] = {}
        for m in dict.fromkeys(_rule_name(r) for r in rs):
            mine = [r for r in rs if _rule_name(r) == m]
            rates[sw.name][m] = float(np.mean([r["failed"] for r in mine]))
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
            "fail_drop_db": ev.FAIL_DROP_DB,
            "fail_nonconverged": ev.FAIL_NONCONVERGED,
            "sweeps": {
                s.name: {
                    "knob": s.knob,
                    "values": list(QUICK_VALUES[s.name] if quick else s.values),
                    "x_label": s.x_label,
                }
                for s in chosen
            },
        },
        "fields": list(ev.STRESS_FIELDS),
        "clean": clean,
        "conditions": rows,
        "failure_rates": rates,
    }


def _rule_name(r: dict) -> str:
    """A method's name stable across conditions: ``paper+sel`` for the selected count."""
    if r.get("selected"):
        return f"{r['model']}+sel"
    return r["method"]


def chart_sweep(result: dict, sweep: str, path: Path) -> Path:
    """Held-out PSNR against the sweep's knob, one line per method; failures marked with x."""
    plt = ev._plt()
    rs = [r for r in result["conditions"] if r["sweep"] == sweep]
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for m in dict.fromkeys(_rule_name(r) for r in rs):
        mine = sorted((r for r in rs if _rule_name(r) == m), key=lambda r: r["x"])
        model = mine[0]["model"]
        xs = [r["x"] for r in mine]
        ys = [np.nan if r["heldout_psnr"] is None else r["heldout_psnr"] for r in mine]
        ls = "-" if mine[0]["components"] == 0 and not mine[0].get("selected") else "--"
        ax.plot(xs, ys, ls, marker="o", ms=3, color=ev._COLOURS.get(model, "k"), label=m)
        fx = [r["x"] for r in mine if r["failed"]]
        fy = [np.nan if r["heldout_psnr"] is None else r["heldout_psnr"] for r in mine if r["failed"]]
        # a method that could not be fitted has no PSNR: mark it at the bottom of the axes
        fy = [y if np.isfinite(y) else np.nan for y in fy]
        ax.scatter(fx, fy, marker="x", s=50, color=ev._COLOURS.get(model, "k"), zorder=5)
        for r in mine:
            if r["heldout_psnr"] is None:
                ax.annotate(
                    "fit error",
                    (r["x"], 0.02),
                    xycoords=("data", "axes fraction"),
                    fontsize=6,
                    rotation=90,
                    color=ev._COLOURS.get(model, "k"),
                )
    ax.set_xlabel(rs[0]["x_label"] if rs else sweep, fontsize=9)
    ax.set_ylabel("held-out PSNR (dB)", fontsize=9)
    ax.set_title(
        f"stress: {sweep} (x = failed: non-finite, non-converged, or > {ev.FAIL_DROP_DB:g} dB drop)",
        fontsize=8,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    return ev.save_figure(fig, path)


def write_stress(result: dict, out: Path) -> dict[str, Path]:
    """stress.json, stress.csv and stress_<sweep>.png into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "stress_json": ev.write_json(result, out / "stress.json"),
        "stress_csv": ev.write_csv(result["conditions"], ev.STRESS_FIELDS + ("error",), out / "stress.csv"),
    }
    for sweep in result["settings"]["sweeps"]:
        files[f"stress_{sweep}"] = chart_sweep(result, sweep, out / f"stress_{sweep}.png")
    return files
