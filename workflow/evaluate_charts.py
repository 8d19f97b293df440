"""The evaluation's charts: PSNR against bytes and fit time (Pareto front), Figure 12, stress sweeps.

Every method gets one colour and marker for the whole figure, named in one legend below the
panels: no text is written next to points, so no label can overprint another.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h", "*", "p")


def plt():
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


def save_figure(fig, path: Path, rect=(0, 0, 1, 1)) -> Path:
    """Lay out ``fig`` within ``rect`` (figure fraction), write it at 110 dpi, close it; ``path``."""
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=110)
    plt().close(fig)
    return Path(path)


def styles(methods: Sequence[str]) -> dict[str, tuple]:
    """A (colour, marker) per method name, stable for a given list of names."""
    cmap = plt().get_cmap("tab10" if len(methods) <= 10 else "tab20")
    n = cmap.N
    return {m: (cmap(i % n), _MARKERS[(i // n + i) % len(_MARKERS)]) for i, m in enumerate(methods)}


def _grid(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return int(math.ceil(n / cols)), cols


def chart_psnr_vs(
    rows: Sequence[dict], xkey: str, xlabel: str, path: Path, *, logx: bool = False, title: str = ""
) -> Path:
    """One panel per capture: held-out PSNR against ``xkey``, one point per method, Pareto front.

    The front (no other method has fewer ``xkey`` and a higher PSNR) is a step line with ringed
    points; the methods are told apart by the legend.
    """
    from workflow.evaluate_report import pareto_front

    pyplot = plt()
    caps = list(dict.fromkeys(r["capture"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    st = styles(methods)
    nr, nc = _grid(max(1, len(caps)))
    fig, axes = pyplot.subplots(nr, nc, figsize=(4.6 * nc, 3.6 * nr + 0.8), squeeze=False)
    for ax in axes.ravel()[len(caps) :]:
        ax.axis("off")
    for ax, cap in zip(axes.ravel(), caps, strict=False):
        rs = [
            r
            for r in rows
            if r["capture"] == cap
            and r.get(xkey) is not None
            and r.get("heldout_psnr") is not None
            and (not logx or r[xkey] > 0)
        ]
        for r in rs:
            colour, marker = st[r["method"]]
            # later methods drawn smaller and on top: two methods at one point both stay visible
            i = methods.index(r["method"])
            ax.scatter(
                r[xkey],
                r["heldout_psnr"],
                color=colour,
                marker=marker,
                s=max(12, 64 - 8 * i),
                zorder=3 + i / len(methods),
            )
        if rs:
            idx = pareto_front([(r[xkey], r["heldout_psnr"]) for r in rs])
            fx = [rs[i][xkey] for i in idx]
            fy = [rs[i]["heldout_psnr"] for i in idx]
            ax.step(fx, fy, where="post", color="k", lw=0.8, alpha=0.6, zorder=2)
            ax.scatter(fx, fy, facecolors="none", edgecolors="k", s=110, lw=0.8, zorder=4)
        if logx:
            ax.set_xscale("log")
        ax.set_title(cap, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel("held-out PSNR (dB)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    handles = [pyplot.Line2D([], [], color=st[m][0], marker=st[m][1], ls="none", label=m) for m in methods]
    handles.append(pyplot.Line2D([], [], color="k", marker="o", mfc="none", lw=0.8, label="Pareto front"))
    ncol = min(len(handles), 8)
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    legend_rows = int(math.ceil(len(handles) / ncol))
    return save_figure(fig, path, rect=(0, 0.03 + 0.03 * legend_rows / max(nr, 1), 1, 1))


def chart_fig12(fig12: Sequence[dict], path: Path) -> Path:
    """The paper's Figure 12, extended: RMS grey levels against residual components kept.

    One panel per source. Solid: held-out lights (the protocol); dashed: training lights (what the
    paper plotted); star: the count the default target chose.
    """
    pyplot = plt()
    sources = list(dict.fromkeys(e["source"] for e in fig12)) or ["synthetic"]
    fig, axes = pyplot.subplots(1, len(sources), figsize=(5.6 * len(sources), 4.2), squeeze=False)
    cmap = pyplot.get_cmap("tab10")
    model = fig12[0]["model"] if fig12 else "paper"
    for ax, src in zip(axes[0], sources, strict=True):
        for i, e in enumerate(e for e in fig12 if e["source"] == src):
            c = cmap(i % 10)
            ax.plot(e["components"], e["heldout_rms"], "-o", color=c, ms=3, label=f"{e['capture']} held-out")
            tr = [np.nan if v is None else v for v in e["train_rms"]]
            ax.plot(e["components"], tr, "--", color=c, lw=0.9, alpha=0.8, label=f"{e['capture']} training")
            if e.get("selected") in e["components"]:
                j = e["components"].index(e["selected"])
                ax.scatter([e["selected"]], [e["heldout_rms"][j]], marker="*", s=110, color=c, zorder=5)
        ax.axhline(4.0, color="k", lw=0.7, ls=":", label="4 grey levels (paper: 13 components)")
        ax.set_xlabel("residual components kept", fontsize=9)
        ax.set_ylabel("RMS error (8-bit grey levels)", fontsize=9)
        ax.set_title(f"{src} captures", fontsize=9)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.suptitle(
        f"Figure 12 reproduced: {model} model + residual PCA, published assets\n"
        "solid held-out, dashed training, star = selected",
        fontsize=9,
    )
    return save_figure(fig, path)


def chart_sweep(rows: Sequence[dict], sweep: str, path: Path, fail_drop_db: float) -> Path:
    """Held-out PSNR against a stress sweep's knob, one line per method; failures marked with x."""
    pyplot = plt()
    rs = [r for r in rows if r["sweep"] == sweep]
    methods = list(dict.fromkeys(r["method"] for r in rs))
    st = styles(methods)
    fig, ax = pyplot.subplots(figsize=(6.0, 4.0))
    for m in methods:
        mine = sorted((r for r in rs if r["method"] == m), key=lambda r: r["x"])
        colour, marker = st[m]
        xs = [r["x"] for r in mine]
        ys = [np.nan if r["heldout_psnr"] is None else r["heldout_psnr"] for r in mine]
        ax.plot(xs, ys, "-", marker=marker, ms=3, color=colour, label=m)
        fx = [r["x"] for r in mine if r["failed"] and r["heldout_psnr"] is not None]
        fy = [r["heldout_psnr"] for r in mine if r["failed"] and r["heldout_psnr"] is not None]
        ax.scatter(fx, fy, marker="x", s=50, color=colour, zorder=5)
        for r in mine:
            if r["heldout_psnr"] is None:  # no asset: marked at the bottom of the axes
                ax.annotate(
                    "fit error",
                    (r["x"], 0.02),
                    xycoords=("data", "axes fraction"),
                    fontsize=6,
                    rotation=90,
                    color=colour,
                )
    ax.set_xlabel(rs[0]["x_label"] if rs else sweep, fontsize=9)
    ax.set_ylabel("held-out PSNR (dB)", fontsize=9)
    ax.set_title(
        f"stress: {sweep} (x = failed: non-finite, non-converged, or > {fail_drop_db:g} dB drop)", fontsize=8
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    return save_figure(fig, path)
