"""The benchmarks' charts: what more than one record draws, defined once.

The Agg ``pyplot`` and the figure writer (layout, 110 dpi, close) are the evaluation's
(``workflow.evaluate_charts.plt`` / ``save_figure``), so every chart in ``docs/benchmarks`` is
written the same way.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from workflow.evaluate_charts import plt, save_figure

__all__ = ["plt", "save_figure", "two_panels", "plot_commands", "finish_time_memory_chart", "save_record"]


def two_panels(figsize: tuple[float, float]):
    """A figure with two axes side by side, on the Agg backend: ``(fig, (left, right))``."""
    return plt().subplots(1, 2, figsize=figsize)


def plot_commands(ax_t, ax_m, entries: Sequence[dict], labels: Sequence[str],
                  peak_mb: Callable[[dict], float]) -> None:
    """One curve per command against megapixels: seconds per MP on ``ax_t``, ``peak_mb`` on ``ax_m``.

    ``entries`` are a record's sizes, each ``{"megapixels": mp, "commands": {label: record}}``
    with ``record["seconds_per_mp"]``; a command missing at a size is left out of that size.
    """
    for label in labels:
        pts = [(e["megapixels"], e["commands"][label]) for e in entries if label in e["commands"]]
        mp = [p[0] for p in pts]
        ax_t.plot(mp, [r["seconds_per_mp"] for _, r in pts], "o-", label=label)
        ax_m.plot(mp, [peak_mb(r) for _, r in pts], "o-", label=label)


def finish_time_memory_chart(fig, ax_t, ax_m, rss_target_mb: float, path: Path, title: str,
                             memory_label: str = "peak RSS (MB)") -> None:
    """Axes, target line, legends and title of a seconds-per-MP / peak-memory chart; saves it."""
    ax_m.axhline(rss_target_mb, color="r", lw=0.8, label="1.5 GB target")
    for ax, ylabel in ((ax_t, "seconds per megapixel"), (ax_m, memory_label)):
        ax.set_xscale("log")
        ax.set_xlabel("megapixels")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
    ax_m.set_ylim(0, max(rss_target_mb * 1.1, ax_m.get_ylim()[1]))
    ax_t.legend(fontsize=7)
    ax_m.legend(fontsize=7)
    fig.suptitle(title)
    save_figure(fig, path)


def save_record(report: dict, out_dir: Path, name: str, summary: Callable[[dict], dict],
                chart: Callable[[dict, Path], None], *, finished: bool = False) -> None:
    """Set ``report["summary"]``, write ``out_dir/<name>.json`` and draw ``out_dir/<name>.png``.

    Called after every size of a long run, so what was measured is kept if the run stops;
    ``finished`` (the run's last call) first stamps ``report["finished"]`` with the UTC time.
    """
    if finished:
        report["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    report["summary"] = summary(report)
    (out_dir / f"{name}.json").write_text(json.dumps(report, indent=2, default=float))
    chart(report, out_dir / f"{name}.png")
