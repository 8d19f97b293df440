"""The evaluation's summaries and files: margins, the Pareto front, results.json / results.csv.

The rows are :data:`workflow.evaluate.RESULT_FIELDS` dicts (one per capture and method).
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points not dominated in (fewer bytes, higher PSNR), by increasing bytes.

    A point is on the front when no other point has bytes <= and PSNR >= with one strict.
    """
    order = sorted(range(len(points)), key=lambda i: (points[i][0], -points[i][1]))
    front: list[int] = []
    best = -math.inf
    for i in order:
        if points[i][1] > best:
            front.append(i)
            best = points[i][1]
    return front


def _scored(rows: Sequence[dict]) -> list[dict]:
    return [r for r in rows if r.get("heldout_psnr") is not None and r.get("bytes_per_pixel") is not None]


def _best(rows: Sequence[dict]) -> dict | None:
    return max(rows, key=lambda r: r["heldout_psnr"]) if rows else None


def margins(
    rows: Sequence[dict], budgets: Sequence[float] | None = None, classic: Sequence[str] | None = None
) -> list[dict]:
    """The default against the best classic at each byte budget, for one capture's rows.

    For a budget ``B``: the best of the classic methods (``ptm``, ``hsh2``, ``hsh3``, ``rbf``,
    whichever the pipeline has) storing at most ``B`` bytes per pixel, and ``margin_db`` = the
    default's held-out PSNR minus that one's. ``default_within`` says whether the default itself
    stores at most ``B``.
    """
    from workflow.evaluate import BUDGETS, CLASSIC

    budgets = BUDGETS if budgets is None else budgets
    classic = CLASSIC if classic is None else classic
    ok = _scored(rows)
    default = next((r for r in ok if r["method"] == "default"), None)
    out = []
    for b in budgets:
        bc = _best([r for r in ok if r["method"] in classic and r["bytes_per_pixel"] <= b + 1e-9])
        e = {
            "budget": float(b),
            "best_classic": None,
            "best_classic_psnr": None,
            "best_classic_bytes_per_pixel": None,
            "margin_db": None,
            "default_psnr": None if default is None else default["heldout_psnr"],
            "default_bytes_per_pixel": None if default is None else default["bytes_per_pixel"],
            "default_within": None if default is None else bool(default["bytes_per_pixel"] <= b + 1e-9),
        }
        if bc is not None:
            e.update(
                best_classic=bc["method"],
                best_classic_psnr=bc["heldout_psnr"],
                best_classic_bytes_per_pixel=bc["bytes_per_pixel"],
            )
            if default is not None:
                e["margin_db"] = default["heldout_psnr"] - bc["heldout_psnr"]
        out.append(e)
    return out


def summarise(rows: Sequence[dict]) -> list[dict]:
    """Per capture: the best method, the default, and the default's margins at each budget."""
    out = []
    for cap in dict.fromkeys(r["capture"] for r in rows):
        rs = [r for r in rows if r["capture"] == cap]
        ok = _scored(rs)
        if not ok:
            continue
        best = _best(ok)
        front = pareto_front([(r["bytes_per_pixel"], r["heldout_psnr"]) for r in ok])
        default = next((r for r in ok if r["method"] == "default"), None)
        out.append(
            {
                "capture": cap,
                "source": rs[0]["source"],
                "best_method": best["method"],
                "best_psnr": best["heldout_psnr"],
                "best_rms": best["heldout_rms"],
                "best_bytes_per_pixel": best["bytes_per_pixel"],
                "default_psnr": None if default is None else default["heldout_psnr"],
                "default_bytes_per_pixel": None if default is None else default["bytes_per_pixel"],
                "pareto": [ok[i]["method"] for i in front],
                "margins": margins(rs),
            }
        )
    return out


def machine_info() -> dict:
    """Where the numbers were measured: CPU, cores, memory, Python and library versions."""
    import scipy

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    info = {
        "platform": platform.platform(),
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "memory_gb": mem_gb,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "load_average_1min_at_start": load,
    }
    try:
        import numba

        info["numba"] = numba.__version__
    except ImportError:
        info["numba"] = None
    return info


def jsonable(x):
    """``x`` with numpy scalars and arrays as Python values and non-finite floats as None."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    return x


def write_json(obj: dict, path: Path) -> Path:
    path = Path(path)
    path.write_text(json.dumps(jsonable(obj), indent=1) + "\n")
    return path


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}" if math.isfinite(float(v)) else ""
    return v


def write_csv(rows: Sequence[dict], fields: Sequence[str], path: Path) -> Path:
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in fields})
    return path


def write_outputs(result: dict, out: Path) -> dict[str, Path]:
    """results.json, results.csv, psnr_vs_bytes.png, psnr_vs_time.png and (if any) fig12_components.png."""
    from workflow import evaluate_charts as ch
    from workflow.evaluate import RESULT_FIELDS

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "json": write_json(result, out / "results.json"),
        "csv": write_csv(result["results"], RESULT_FIELDS, out / "results.csv"),
        "psnr_vs_bytes": ch.chart_psnr_vs(
            result["results"],
            "bytes_per_pixel",
            "bytes per pixel (catalog record)",
            out / "psnr_vs_bytes.png",
            title="held-out PSNR against storage (black line and rings: Pareto front)",
        ),
        "psnr_vs_time": ch.chart_psnr_vs(
            result["results"],
            "fit_seconds_per_mp",
            "fit seconds per megapixel (record, log)",
            out / "psnr_vs_time.png",
            logx=True,
            title="held-out PSNR against fit time (black line and rings: Pareto front)",
        ),
    }
    if result.get("fig12"):
        files["fig12"] = ch.chart_fig12(result["fig12"], out / "fig12_components.png")
    return files
