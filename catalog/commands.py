"""The ``catalog`` subcommands: list, show, history, diff, query, tag, render, export.

Every command takes ``--home`` (default ``$PAINTLIGHT_HOME``, then ``./paintlight-data``). Bad usage,
an unknown asset id, version or tag, or a database that is not a catalog: one line on standard error,
exit status 2. Files are written atomically (temporary name, then rename): a failed render or export
leaves nothing behind.

JSON output (stable; docs/catalog.md)
-------------------------------------
``show --json``     one version record object: ``schema_version``, ``id``, ``version``, ``created``,
                    ``model``, ``components``, ``metrics`` {``fit_rms``, ``bytes_per_pixel``,
                    ``fit_seconds``, and ``heldout_rms`` / ``heldout_psnr`` / ``heldout_ssim`` when
                    measured}, ``inputs``, ``capture_revision``, ``settings``, ``settings_hash``,
                    ``provenance``, ``metadata``, ``tags``, ``path`` (see ``catalog.records``).
``list --json``     a list of such records, the latest version of each asset, each with
                    ``n_versions`` added.
``history --json``  a list of records, oldest first.
``query --json``    a list of records matching every ``--where``.
``diff --json``     ``{"id", "from", "to", "changes", "metrics", "inputs"}`` (``Catalog.diff``).
``query --csv``     a header row and one row per match: ``catalog.records.SUMMARY_FIELDS``.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import sys
import uuid as uuidlib
from pathlib import Path

import click
import numpy as np

from catalog.cliutil import home_option, resolve_home, version_option
from paintlight.errors import CatalogError, InputError

#: ``--silent``: no progress lines (progress goes to standard error, with the time left)
silent_option = click.option("--silent", is_flag=True, help="Report no progress on standard error.")


def _catalog(home):
    from catalog.api import Catalog

    return Catalog(resolve_home(home), create=False)


def _fmt(value, digits=3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    if isinstance(value, list | tuple) and len(value) > 6:
        # long series (e.g. rms_by_components) stay readable in a table; --json has them whole
        head = ", ".join(_fmt(v, digits) for v in value[:3])
        return f"[{head}, ... {len(value)} values]"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_fmt(v, digits) for v in value) + "]"
    return str(value)


def _table(rows: list[dict], columns: list[str]) -> None:
    widths = {c: max([len(c)] + [len(_fmt(r.get(c))) for r in rows]) for c in columns}
    click.echo("  ".join(c.ljust(widths[c]) for c in columns).rstrip())
    for r in rows:
        click.echo("  ".join(_fmt(r.get(c)).ljust(widths[c]) for c in columns).rstrip())


def _echo_json(obj) -> None:
    click.echo(json.dumps(obj, indent=2, sort_keys=False))


TABLE_COLUMNS = [
    "id",
    "version",
    "model",
    "components",
    "fit_rms",
    "heldout_rms",
    "bytes_per_pixel",
    "medium",
    "title",
    "tags",
]


@click.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of version records.")
@home_option
def list_cmd(as_json, home):
    """List assets: one row per asset, its latest version.

    \b
    --json: a list of version records (as `show --json`) with n_versions added.
    """
    with _catalog(home) as cat:
        records = cat.list()
        counts = {i: len(cat.versions(i)) for i in cat.ids()}
    if as_json:
        _echo_json([{**r.to_dict(), "n_versions": counts[r.id]} for r in records])
        return
    if not records:
        click.echo("the catalog is empty")
        return
    _table(
        [{**r.summary(), "versions": counts[r.id]} for r in records],
        ["id", "version", "versions", *TABLE_COLUMNS[2:]],
    )


#: ``--version V`` of the commands that read one version of an asset
@click.command("show")
@click.argument("asset_id")
@click.option(
    "--version", "version", default=None, metavar="V", help="Version number, vN, or tag (default latest)."
)
@click.option("--json", "as_json", is_flag=True, help="Print the version record as JSON.")
@home_option
def show(asset_id, version, as_json, home):
    """Show one asset version: metadata, settings, metrics and provenance.

    \b
    --json fields: schema_version, id, version, created, model, components,
    metrics {fit_rms, bytes_per_pixel, fit_seconds, heldout_rms, heldout_psnr, heldout_ssim
    (held-out only when measured)}, inputs, capture_revision, settings, settings_hash,
    provenance, metadata, tags, path, damaged (null, or {found, detail} when
    `catalog verify` or a refused read found the version's data damaged).
    """
    with _catalog(home) as cat:
        rec = cat.get(asset_id, version)
        damage = cat.damage(rec.id, rec.version)
    d = rec.to_dict()
    if as_json:
        _echo_json({**d, "damaged": damage})
        return
    click.echo(
        f"{rec.id} v{rec.version}  created {rec.created}"
        + (f"  tags: {', '.join(d['tags'])}" if d["tags"] else "")
    )
    if damage is not None:
        click.echo(
            f"  DAMAGED (found {damage['found']}): {damage['detail']}; not served: re-run `workflow run` "
            "to publish a new version from the capture"
        )
    click.echo(f"  model {rec.model}, {rec.components} residual components, data {rec.path}")
    for section in ("metadata", "metrics", "settings"):
        click.echo(f"  {section}:")
        for k, v in d[section].items():
            click.echo(f"    {k}: {_fmt(v, 4)}")
    click.echo(f"  capture revision: {rec.capture_revision or '-'}")
    click.echo(f"  inputs: {len(rec.inputs)} files")
    for k, v in sorted(rec.inputs.items()):
        click.echo(f"    {k}: {v}")
    click.echo("  provenance:")
    for k, v in d["provenance"].items():
        if k != "inputs":
            click.echo(f"    {k}: {v if not isinstance(v, dict | list) else json.dumps(v)}")


@click.command("history")
@click.argument("asset_id")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of version records, oldest first.")
@home_option
def history(asset_id, as_json, home):
    """List every version of an asset, oldest first."""
    with _catalog(home) as cat:
        records = cat.history(asset_id)
    if as_json:
        _echo_json([r.to_dict() for r in records])
        return
    _table(
        [r.summary() for r in records],
        ["version", "created", "model", "components", "fit_rms", "heldout_rms", "bytes_per_pixel", "tags"],
    )


@click.command("diff")
@click.argument("asset_id")
@click.argument("v1")
@click.argument("v2")
@click.option("--json", "as_json", is_flag=True, help="Print the differences as JSON.")
@home_option
def diff(asset_id, v1, v2, as_json, home):
    """Settings and metric changes from version V1 to V2 (numbers, vN or tags)."""
    with _catalog(home) as cat:
        d = cat.diff(asset_id, v1, v2)
    if as_json:
        _echo_json(d)
        return
    click.echo(f"{asset_id}: v{d['from']} -> v{d['to']}")
    if not (d["changes"] or d["metrics"] or any(d["inputs"].values())):
        click.echo("  no differences in settings, metrics or inputs")
    for k, c in d["changes"].items():
        click.echo(f"  {k}: {_fmt(c['from'])} -> {_fmt(c['to'])}")
    for k, c in d["metrics"].items():
        delta = "" if c["delta"] is None else f"  ({c['delta']:+.4g})"
        click.echo(f"  metrics.{k}: {_fmt(c['from'], 4)} -> {_fmt(c['to'], 4)}{delta}")
    for kind in ("added", "removed", "changed"):
        for name in d["inputs"][kind]:
            click.echo(f"  input {kind}: {name}")


@click.command("query")
@click.option(
    "--where",
    "conditions",
    multiple=True,
    nargs=3,
    metavar="FIELD OP VALUE",
    help="Filter, e.g. --where medium = oil --where fit_rms '<' 4 (repeat: all must hold).",
)
@click.option("--all-versions", is_flag=True, help="Search every version, not only each asset's latest.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of version records.")
@click.option("--csv", "as_csv", is_flag=True, help="Print CSV (header + one row per match).")
@home_option
def query(conditions, all_versions, as_json, as_csv, home):
    """Filter assets on metadata and metrics.

    \b
    Fields: id title artist medium year model components version created
            fit_rms heldout_rms heldout_psnr heldout_ssim bytes_per_pixel fit_seconds
    Operators: = != < <= > >= like   (quote < and > for the shell)
    Values are bound as parameters, never pasted into SQL.
    """
    if as_json and as_csv:
        raise InputError("--json and --csv are exclusive: choose one")
    from catalog.records import SUMMARY_FIELDS

    with _catalog(home) as cat:
        records = cat.query(conditions, all_versions=all_versions)
    if as_json:
        _echo_json([r.to_dict() for r in records])
    elif as_csv:
        writer = csv.DictWriter(sys.stdout, fieldnames=list(SUMMARY_FIELDS), lineterminator="\n")
        writer.writeheader()
        for r in records:
            writer.writerow({k: ("" if v is None else v) for k, v in r.summary().items()})
    elif records:
        _table([r.summary() for r in records], TABLE_COLUMNS)
    else:
        click.echo("no matching assets")


@click.command("tag")
@click.argument("asset_id")
@click.argument("version")
@click.argument("name")
@click.option("--force", is_flag=True, help="Move the tag if it already names another version.")
@home_option
def tag(asset_id, version, name, force, home):
    """Name version VERSION of an asset NAME; then --version NAME works everywhere."""
    with _catalog(home) as cat:
        n = cat.tag(asset_id, version, name, force=force)
    click.echo(f"{asset_id}: {name} -> v{n}")


# ---------------------------------------------------------------------------- output files
@contextlib.contextmanager
def _atomic_file(out: Path):
    """Yield a temporary sibling of ``out``; rename it onto ``out`` only if the block succeeds."""
    from catalog.exr import temp_sibling

    out = Path(out)
    if out.is_dir():
        raise InputError("the output is an existing folder; give a file name", path=str(out))
    if not out.parent.is_dir():
        raise InputError("the output folder does not exist", path=str(out.parent))
    tmp = temp_sibling(out)
    try:
        yield tmp
        if not tmp.exists():
            raise CatalogError("nothing was written", path=str(out))
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def _atomic_dir(out: Path):
    """Yield a temporary sibling folder; rename it onto ``out`` (absent or empty) on success."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError("the output exists and is not an empty folder", path=str(out))
    if not out.parent.is_dir():
        raise InputError("the output's parent folder does not exist", path=str(out.parent))
    tmp = out.with_name(f".{out.name}.tmp-{uuidlib.uuid4().hex[:12]}")
    tmp.mkdir()
    try:
        yield tmp
        if out.exists():
            out.rmdir()  # empty (checked above); rename cannot replace it on every platform
        os.rename(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def _atomic_siblings(folder: Path):
    """Yield a temporary folder; on success move each file in it into ``folder`` (none may exist)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("the output folder does not exist", path=str(folder))
    tmp = folder / f".export.tmp-{uuidlib.uuid4().hex[:12]}"
    tmp.mkdir()
    try:
        yield tmp
        names = sorted(p.name for p in tmp.iterdir())
        clash = [n for n in names if (folder / n).exists()]
        if clash:
            raise InputError(f"would overwrite {len(clash)} existing file(s); remove them or choose "
                             "another name", path=str(folder / clash[0]))
        for n in names:
            os.replace(tmp / n, folder / n)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def png_export_layout(output: Path) -> tuple[bool, str]:
    """How ``export --format png -o OUTPUT`` names its files: ``(into a folder?, file prefix)``.

    ``-o DIR`` (no ``.png`` suffix) makes the folder DIR holding ``<map>.png``; ``-o NAME.png``
    writes ``NAME.<map>.png`` (and ``NAME.index.json``) next to it, since a folder named
    ``NAME.png`` is never what was meant.
    """
    if Path(output).suffix.lower() == ".png":
        return False, f"{Path(output).stem}."
    return True, ""


def _write_png(path: Path, image_u8: np.ndarray) -> None:
    from PIL import Image

    img = np.asarray(image_u8, dtype=np.uint8)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    Image.fromarray(img).save(path, format="PNG")


def parse_light(text: str) -> np.ndarray:
    """``"X,Y,Z"`` -> float64 (3,); InputError naming the value if it is not three finite numbers."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise InputError(f"--light needs three numbers X,Y,Z, got {text!r}")
    v = np.asarray(values, dtype=np.float64)
    if not np.any(v):
        raise InputError("--light 0,0,0 is not a light direction or position")
    return v


def _renderer():
    try:
        from paintlight import render
        from paintlight.models import get_model  # noqa: F401  (render needs it; fail here, clearly)
    except ImportError as exc:
        raise CatalogError(f"rendering is not available in this installation ({exc})") from None
    return render


def check_light(asset_id: str, asset, light: np.ndarray) -> None:
    """Refuse a light that cannot light the asset (exit 2); one warning line for a far one."""
    from paintlight.lightcheck import check_render_light

    warning = check_render_light(light, asset.light_kind, asset.light_dirs, asset.light_positions_mm,
                                 asset_id=asset_id)
    if warning:
        click.echo(f"warning: {warning}", err=True)


@click.command("render")
@click.argument("asset_id")
@click.option(
    "--light",
    required=True,
    metavar="X,Y,Z",
    help="Light in the capture's convention: a direction, or a position in mm.",
)
@version_option
@click.option(
    "-o",
    "--output",
    "output",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="OUT.png (8-bit, encoded for the capture's colour space) or OUT.exr (linear float).",
)
@silent_option
@home_option
def render(asset_id, light, version, output, silent, home):
    """Relight an asset at any light and write PNG or EXR (same pixels as paintlight.render).

    The painting is rendered and written band by band, so memory does not grow with its size.
    """
    suffix = output.suffix.lower()
    if suffix not in (".png", ".exr"):
        raise InputError("the output must end in .png or .exr", path=str(output))
    L = parse_light(light)
    _renderer()
    from catalog.tiled import BandProgress, render_file

    with _catalog(home) as cat:
        n = cat.resolve_version(asset_id, version)
        asset = cat.open_asset(asset_id, n)
    check_light(asset_id, asset, L)
    attributes = {
        "paintlight_asset": asset_id,
        "paintlight_version": str(n),
        "paintlight_light": ",".join(f"{x:g}" for x in L),
    }
    with _atomic_file(output) as tmp, BandProgress(silent) as progress:
        render_file(asset, L, tmp, suffix[1:], attributes=attributes, progress=progress)
    click.echo(f"{output}: {asset_id} v{n} lit from {','.join(f'{x:g}' for x in L)}")


def _preview_ranges(asset, progress) -> dict[str, tuple[float, float]]:
    """The whole-map ranges the previews are scaled by, gathered band by band (a first pass)."""
    from catalog.tiled import bands

    H, W = asset.shape
    need = [
        name for name, value in asset.params.items()
        if not ((name in ("kd", "ks") and value.ndim == 3) or (name == "normal" and value.ndim == 3)
                or (name == "lobe" and value.ndim == 2))
    ]
    ranges: dict[str, tuple[float, float]] = {}
    for r0, r1 in bands(H, W):
        for name in need:
            v = np.asarray(asset.params[name][r0:r1], dtype=np.float32)
            if v.size:
                lo, hi = float(v.min()), float(v.max())
                old = ranges.get(name, (lo, hi))
                ranges[name] = (min(lo, old[0]), max(hi, old[1]))
        progress("preview ranges", r1, H)
    return ranges


def _preview_band(asset, name: str, value, ranges) -> list[tuple[str, np.ndarray, str]]:
    """8-bit previews of rows of map ``name``: ``[(file stem, uint8 rows, how it was scaled)]``."""
    from paintlight.color import encode, to_uint8

    v = np.asarray(value, dtype=np.float32)
    if name in ("kd", "ks") and v.ndim == 3:
        img = to_uint8(encode(np.clip(v, 0, 1), asset.colorspace))
        return [(name, img, f"colour encoded {asset.colorspace}")]
    if name == "normal" and v.ndim == 3 and v.shape[2] == 3:
        return [(name, to_uint8((v + 1.0) / 2.0), "(n + 1) / 2 per axis (x->R, y->G, z->B)")]
    if name == "lobe" and v.ndim == 2:
        return [(name, to_uint8(v > 0), "255 = specular lobe kept, 0 = diffuse only")]
    lo, hi = ranges.get(name, (0.0, 1.0))
    if name == "shininess" and v.ndim == 2:
        top = hi
        scale = np.log1p(max(top, 1e-6))
        return [(name, to_uint8(np.log1p(np.maximum(v, 0)) / scale), f"log(1 + n) / log(1 + {top:.4g})")]
    planes = v.reshape(v.shape[0], v.shape[1], -1)
    span = hi - lo if hi > lo else 1.0
    norm = (planes - lo) / span
    how = f"min {lo:.4g} -> 0, max {hi:.4g} -> 255"
    if planes.shape[2] in (1, 3):
        return [(name, to_uint8(norm), how)]
    return [(f"{name}.{i}", to_uint8(norm[..., i]), how) for i in range(planes.shape[2])]


def _export_previews(asset, folder: Path, progress, prefix: str = "") -> dict[str, str]:
    """Write ``<prefix><map>.png`` for every map and ``<prefix>relit.png``, band by band;
    returns {file name: how it was scaled}."""
    from catalog.tiled import PngStripWriter, bands, render_file

    H, W = asset.shape
    ranges = _preview_ranges(asset, progress)
    writers: dict[str, PngStripWriter] = {}
    files: dict[str, str] = {}
    try:
        for r0, r1 in bands(H, W):
            for name, value in asset.params.items():
                for stem, img, how in _preview_band(asset, name, value[r0:r1], ranges):
                    if stem not in writers:
                        channels = 1 if img.ndim == 2 or img.shape[2] == 1 else 3
                        writers[stem] = PngStripWriter(folder / f"{prefix}{stem}.png", W, H, channels)
                        files[f"{prefix}{stem}.png"] = how
                    writers[stem].write_rows(img)
            progress("previews", r1, H)
        for w in writers.values():
            w.close()
    finally:
        for w in writers.values():
            w.abort()
    try:
        _renderer()
    except CatalogError:
        return files
    L = _head_on_light(asset)
    render_file(asset, L, folder / f"{prefix}relit.png", "png", progress=progress)
    files[f"{prefix}relit.png"] = f"render_display at light {L.tolist()}"
    return files


def _head_on_light(asset) -> np.ndarray:
    """The light straight from the camera axis, in the asset's own convention."""
    if asset.light_kind == "positions" and asset.light_positions_mm is not None:
        dist = float(np.median(np.linalg.norm(asset.light_positions_mm, axis=1)))
        return np.array([0.0, 0.0, dist])
    return np.array([0.0, 0.0, 1.0])


@click.command("export")
@click.argument("asset_id")
@click.option(
    "--format",
    "fmt",
    required=True,
    type=click.Choice(["exr", "png", "ptm"]),
    help="exr: one file of named float channels; png: a folder of 8-bit previews; ptm: a PTM file.",
)
@version_option
@click.option(
    "-o",
    "--output",
    "output",
    required=True,
    type=click.Path(path_type=Path),
    help="OUT.exr, OUT.ptm; for png a new (or empty) folder DIR, or NAME.png for NAME.<map>.png files.",
)
@silent_option
@home_option
def export(asset_id, fmt, version, output, silent, home):
    """Export parameter maps (exr: named float channels; png: 8-bit previews) or a PTM file.

    \b
    exr channels: kd.R kd.G kd.B ks.R ks.G ks.B normal.X normal.Y normal.Z shininess lobe
    (paper-family models; other models: <map>.<i>.R/G/B ...); header attributes
    paintlight_model, paintlight_colorspace, paintlight_asset, paintlight_version.
    png: <map>.png per map, relit.png (lit from the camera axis) and index.json (how each is
    scaled), in the folder DIR; with -o NAME.png, NAME.<map>.png ... next to NAME.png instead.
    The formats are described in docs/catalog.md, section Exports.
    """
    from catalog.tiled import BandProgress

    with _catalog(home) as cat:
        n = cat.resolve_version(asset_id, version)
        asset = cat.open_asset(asset_id, n)
    if fmt == "exr":
        from catalog.tiled import export_exr

        with _atomic_file(output) as tmp, BandProgress(silent) as progress:
            export_exr(
                asset,
                tmp,
                {
                    "paintlight_model": asset.model,
                    "paintlight_colorspace": asset.colorspace,
                    "paintlight_asset": asset_id,
                    "paintlight_version": str(n),
                },
                progress=progress,
            )
    elif fmt == "png":
        into_folder, prefix = png_export_layout(output)
        with (
            _atomic_dir(output) if into_folder else _atomic_siblings(output.parent)
        ) as tmp, BandProgress(silent) as progress:
            index = {"id": asset_id, "version": n, "model": asset.model, "files": {}}
            index["files"] = _export_previews(asset, tmp, progress, prefix)
            (tmp / f"{prefix}index.json").write_text(json.dumps(index, indent=2))
        if not into_folder:
            output = output.parent / f"{prefix}<map>.png"
    else:
        family = (asset.light_model or {}).get("family")
        if family is not None and family != "ptm":
            # a light-basis function of higher order than PTM's biquadratic cannot be written as one
            # without losing what it fitted; the PTM refit stays for the paper model, documented
            raise InputError(
                f"{asset_id} v{n} is a {family} asset ({asset.light_model['basis']['kind']} basis): not "
                "PTM-expressible; export it as exr or png, or publish it (catalog publish), or fit it "
                "with `workflow run --model ptm` for a PTM"
            )
        try:
            from catalog.ptm import export_ptm
        except ImportError as exc:
            raise CatalogError(f"PTM export is not available in this installation ({exc})") from None
        with _atomic_file(output) as tmp, BandProgress(silent) as progress:
            info = export_ptm(asset, tmp, progress=progress)
        if isinstance(info, dict) and "quantisation_rms" in info:
            click.echo(
                f"{output}: {asset_id} v{n} exported as ptm "
                f"(8-bit quantisation costs {info['quantisation_rms']:.3g} RMS)"
            )
            return
    click.echo(f"{output}: {asset_id} v{n} exported as {fmt}")
