"""``workflow calibrate CAPTURE``: light directions from a reflective sphere in the frame."""

from __future__ import annotations

import json

import click

from paintlight.errors import InputError


def _circle(text: str) -> tuple[float, float, float]:
    try:
        x, y, r = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--sphere must be X,Y,R in pixels (e.g. 310,220,75), got {text!r}") from None
    return x, y, r


def _fmt(v: float, spec: str = ".2f") -> str:
    return "-" if v != v else format(v, spec)  # NaN for a missing highlight


def report_lines(cal) -> list[str]:
    """One line per photograph: highlight position(s), confidence, light, and status."""
    out = []
    for p in cal.photos:
        if p.status == "excluded":
            out.append(f"{p.name}: excluded")
            continue
        where = " ".join(f"({_fmt(h.x)}, {_fmt(h.y)})" for h in p.highlights)
        light = "-" if p.light is None else "(" + ", ".join(f"{v:.4f}" for v in p.light) + ")"
        what = "position mm" if cal.light_kind == "positions" else "direction"
        line = f"{p.name}: highlight {where}" if where else f"{p.name}:"
        line += f" confidence {p.confidence:.2f} {what} {light}"
        if p.miss_mm is not None:
            line += f" rays meet within {p.miss_mm:.1f} mm"
        line += "" if p.status == "ok" else f"  [{p.status.upper()}: {p.detail}]"
        out.append(line)
    return out


@click.command("calibrate")
@click.argument("capture", type=click.Path(file_okay=False, path_type=str))
@click.option(
    "--sphere",
    "spheres",
    multiple=True,
    metavar="X,Y,R",
    help="A sphere's circle in pixels (x = column, y = row), instead of finding it; repeat for two.",
)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="The .lp to write (default CAPTURE/<capture name>.lp).",
)
@click.option(
    "--exclude",
    multiple=True,
    metavar="NAME",
    help="Leave out this photograph (e.g. one whose highlight is flagged); repeatable.",
)
@click.option(
    "--from",
    "from_lp",
    type=click.Path(dir_okay=False, path_type=str),
    default=None,
    help="Reuse another capture's .lp taken with the same rig (count and image size must agree).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the per-photograph report as JSON.")
def calibrate(capture, spheres, output, exclude, from_lp, as_json):
    """Find the sphere(s) in CAPTURE's photographs and write the light file.

    Each photograph's highlight is located to a fraction of a pixel and turned into a light
    direction by the mirror relation N = normalize(L + V); with lights = "positions" in
    capture.toml, two spheres place each light by triangulation. Writes a standard .lp and
    records the calibration in capture.toml. A photograph whose highlight is missing, doubled
    or saturated over a large blob is named; pass --exclude NAME to drop it.
    """
    from pathlib import Path

    from workflow.calibrate import calibrate_capture, check_calibration, reuse_lp, write_calibration

    folder = Path(capture)
    if not folder.is_dir():
        raise InputError("capture folder not found", path=str(folder))
    if from_lp and spheres:
        raise InputError("--from reuses a light file; it cannot be combined with --sphere")
    if from_lp:
        cal = reuse_lp(folder, from_lp, exclude=list(exclude))
    else:
        cal = calibrate_capture(folder, spheres=[_circle(s) for s in spheres] or None, exclude=list(exclude))
    if as_json:
        doc = {
            "capture": str(folder),
            "source": cal.source,
            "light_kind": cal.light_kind,
            "spheres": [c.as_list() for c in cal.spheres],
            "photographs": [p.to_dict() for p in cal.photos],
        }
        click.echo(json.dumps(doc, indent=2))
    else:
        for c in cal.spheres:
            click.echo(f"sphere: x = {c.x:.2f}, y = {c.y:.2f}, radius {c.r:.2f} px")
        for line in report_lines(cal):
            click.echo(line)
    check_calibration(cal)
    lp, toml_path = write_calibration(cal, output)
    msg = f"wrote {lp} ({len(cal.used)} lights"
    msg += f", {len(cal.excluded)} excluded)" if cal.excluded else ")"
    if toml_path is not None:
        msg += f"; recorded in {toml_path}"
    click.echo(msg, err=as_json)
