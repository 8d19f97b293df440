"""``catalog verify``: check every chunk of every asset version, and the catalog database.

What is checked
---------------
- The database: ``PRAGMA integrity_check`` and its foreign keys (:func:`catalog.db.integrity_check`).
  A database SQLite cannot open is reported (the version folders are still checked on their own).
- Rows against folders: a version row whose ``assets/<id>/v<N>.zarr`` is gone, and a version
  folder no row registers (an aborted publish leaves one; it is never served).
- Each version's content hash recorded at publish (:func:`catalog.integrity.content_hash`) and
  its folder's ``uuid`` against the row.
- Every chunk against the sealed chunk list and its crc32c (:func:`catalog.integrity.verify_store`).
  Versions published before checksums existed are reported as ``unchecked``.

Damage found is recorded in the catalog (``damaged_versions``), so ``catalog show`` marks the
version and ``workflow run`` publishes a new one from the capture; a version found whole again (a
folder restored from a backup) has its mark cleared. Exit status 1 when anything is damaged.

``--json`` output
-----------------
``{"ok": bool, "database": {"ok", "detail"}, "versions": [{"id", "version", "path", "status"
("ok" | "damaged" | "missing" | "unchecked"), "checksums", "chunks", "bytes", "problems": [{"array",
"chunk" (grid index list or null), "key", "kind", "detail"}]}], "unregistered": [folder paths],
"summary": {"versions", "damaged", "unchecked", "chunks", "bytes", "seconds", "mb_per_s"}}``.
"""

from __future__ import annotations

import json
import re
import sqlite3
import sys
import time
from pathlib import Path

import click

from catalog import integrity
from catalog.cliutil import home_option, resolve_home
from paintlight.errors import CatalogError

_VERSION_DIR = re.compile(r"v([0-9]{1,9})\.zarr")


class Progress:
    """Bytes checked so far, drawn on standard error at most twice a second (or not at all)."""

    def __init__(self, total: int, enabled: bool, label: str = "verify"):
        self.total, self.done, self.enabled, self.label = max(int(total), 1), 0, enabled, label
        self._last = 0.0

    def __call__(self, nbytes: int) -> None:
        self.done += int(nbytes)
        now = time.monotonic()
        if self.enabled and (now - self._last >= 0.5 or self.done >= self.total):
            self._last = now
            click.echo(
                f"\r{self.label}: {self.done / 1e6:,.1f} of {self.total / 1e6:,.1f} MB "
                f"({100 * self.done / self.total:.0f}%)",
                err=True,
                nl=False,
            )

    def close(self) -> None:
        if self.enabled:
            click.echo("", err=True)


def _version_entry(asset_id, version, rel, status, report=None, problems=()):
    probs = [p.to_dict() if isinstance(p, integrity.Problem) else p for p in problems]
    return {
        "id": asset_id,
        "version": version,
        "path": rel,
        "status": status,
        "checksums": bool(report and report.checksummed),
        "chunks": report.chunks if report else 0,
        "bytes": report.bytes_read if report else 0,
        "problems": probs,
    }


def _problem(kind: str, detail: str) -> dict:
    return {"array": "", "chunk": None, "key": None, "kind": kind, "detail": detail}


def verify_catalog(home, ids=(), version=None, progress: bool = False) -> dict:
    """Check the catalog in ``home`` (the named assets, or all); see the module docstring.

    Returns
    -------
    dict
        The ``--json`` document.
    """
    from catalog import db
    from catalog.api import Catalog, check_id

    home = Path(home)
    t0 = time.perf_counter()
    if not (home / db.DB_NAME).exists():
        raise CatalogError("no catalog here (no catalog.sqlite): run `workflow run` first", path=str(home))
    if version is not None and len(ids) != 1:
        raise CatalogError("--version needs exactly one asset id")
    for i in ids:
        check_id(i)
    database = {"ok": True, "detail": "ok"}
    cat = None
    try:
        cat = Catalog(home, create=False)
        detail = cat.integrity_check()
        database = {"ok": detail == "ok", "detail": detail}
    except (CatalogError, sqlite3.Error) as exc:
        database = {"ok": False, "detail": getattr(exc, "message", str(exc))}
    try:
        # (id, version) -> row; with a database that cannot be read, every folder stands alone
        rows: dict[tuple[str, int], sqlite3.Row] = {}
        rows_ok = False
        if cat is not None:
            try:
                if ids:
                    for i in ids:
                        if version is not None:
                            cat.resolve_version(i, version)
                        else:
                            cat.history(i)  # unknown id: the usual error
                for r in cat.conn.execute(
                    "SELECT painting_id, version, path, data_uuid, content_hash FROM asset_versions"
                ).fetchall():
                    rows[(r["painting_id"], int(r["version"]))] = r
                rows_ok = True
            except sqlite3.Error as exc:
                database = {"ok": False, "detail": f"the version rows cannot be read ({exc})"}
        wanted_ids = set(ids) if ids else None
        wanted_version = None if version is None or cat is None else cat.resolve_version(ids[0], version)

        def wanted(asset_id, n):
            return (wanted_ids is None or asset_id in wanted_ids) and (
                wanted_version is None or n == wanted_version
            )

        folders: dict[tuple[str, int], Path] = {}
        assets_dir = home / "assets"
        if assets_dir.is_dir():
            for d in sorted(assets_dir.iterdir()):
                if d.name.startswith(".") or not d.is_dir():
                    continue
                for v in sorted(d.iterdir()):
                    m = _VERSION_DIR.fullmatch(v.name)
                    if m:
                        folders[(d.name, int(m.group(1)))] = v
        keys = sorted(k for k in set(rows) | set(folders) if wanted(*k))
        bar = Progress(sum(integrity.store_size(folders[k]) for k in keys if k in folders), progress)
        versions, unregistered = [], []
        for asset_id, n in keys:
            path = folders.get((asset_id, n))
            row = rows.get((asset_id, n))
            rel = f"assets/{asset_id}/v{n}.zarr"
            if row is None and rows_ok:
                unregistered.append(rel)
                continue
            if path is None:
                missing = _problem("missing", "the version folder is missing")
                versions.append(_version_entry(asset_id, n, rel, "missing", problems=[missing]))
                continue
            report = integrity.verify_store(path, progress=bar)
            problems = list(report.problems)
            extra = []
            if row is not None:
                # the root zarr.json read directly (verify_store has parsed it; zarr is not needed)
                try:
                    attrs = json.loads((path / "zarr.json").read_bytes()).get("attributes", {})
                except (OSError, ValueError) as exc:
                    extra.append(_problem("metadata", f"zarr.json is unreadable ({exc})"))
                else:
                    if attrs.get("uuid") != row["data_uuid"]:
                        extra.append(_problem("uuid", "the folder's uuid differs from the catalog row"))
                if row["content_hash"] is not None and integrity.content_hash(path) != row["content_hash"]:
                    extra.append(_problem("content_hash", "its metadata differs from what was published"))
            status = "damaged" if problems or extra else ("ok" if report.checksummed else "unchecked")
            versions.append(_version_entry(asset_id, n, rel, status, report, [*problems, *extra]))
        bar.close()
        if cat is not None and database["ok"]:
            for v in versions:
                if v["status"] in ("damaged", "missing"):
                    first = v["problems"][0]
                    where = integrity.Problem(first["array"], first["key"], first["kind"], first["detail"])
                    cat.record_damage(v["id"], v["version"], where.describe())
                elif v["status"] == "ok" and cat.damage(v["id"], v["version"]) is not None:
                    cat.clear_damage(v["id"], v["version"])
    finally:
        if cat is not None:
            cat.close()
    seconds = time.perf_counter() - t0
    nbytes = sum(v["bytes"] for v in versions)
    bad = [v for v in versions if v["status"] in ("damaged", "missing")]
    return {
        "ok": database["ok"] and not bad and not unregistered,
        "database": database,
        "versions": versions,
        "unregistered": unregistered,
        "summary": {
            "versions": len(versions),
            "damaged": len(bad),
            "unchecked": sum(v["status"] == "unchecked" for v in versions),
            "chunks": sum(v["chunks"] for v in versions),
            "bytes": nbytes,
            "seconds": round(seconds, 4),
            "mb_per_s": round(nbytes / 1e6 / seconds, 1) if seconds > 0 else None,
        },
    }


def print_problem_lines(what: str, problems: list[dict]) -> None:
    for p in problems:
        where = integrity.Problem(p["array"], p["key"], p["kind"], p["detail"]).describe()
        click.echo(f"  DAMAGED {what}: {where}")


def print_entry(what: str, entry: dict, *, written: str, repair: str = "") -> None:
    """One store's lines of a verify report: ok, unchecked (``written`` before checksums), or damaged."""
    if entry["status"] == "ok":
        click.echo(f"{what}: ok ({entry['chunks']} chunks)")
    elif entry["status"] == "unchecked":
        click.echo(f"{what}: no checksums ({written} before checksums existed); not checked")
    else:
        click.echo(f"{what}: {entry['status'].upper()}{repair}")
        print_problem_lines(what, entry["problems"])


def print_summary(s: dict, count: int, noun: str) -> None:
    """The last line of a verify report: stores checked (``count`` ``noun``), damage, bytes and rate."""
    rate = "" if s["mb_per_s"] is None else f" at {s['mb_per_s']:.0f} MB/s"
    click.echo(
        f"{count} {noun}, {s['damaged']} damaged, {s['unchecked']} without checksums; "
        f"{s['chunks']} chunks, {s['bytes'] / 1e6:.1f} MB checked in {s['seconds']:.2f} s{rate}"
    )


#: ``--progress/--no-progress`` of both verify commands; unset means "when stderr is a terminal"
progress_option = click.option(
    "--progress/--no-progress",
    default=None,
    callback=lambda ctx, param, value: sys.stderr.isatty() if value is None else value,
    help="Progress on standard error (default: when it is a terminal).",
)


@click.command("verify")
@click.argument("asset_ids", nargs=-1)
@click.option("--version", "version", default=None, metavar="V", help="Only this version (one asset id).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@progress_option
@home_option
def verify(asset_ids, version, as_json, progress, home):
    """Check every chunk of every version (or the named ones) and the catalog database.

    \b
    Reports each damaged or missing chunk as asset, version, array and chunk; exit status 1 when
    anything is damaged, 0 when everything is whole. Damage is recorded: `catalog show` marks the
    version, and `workflow run` publishes a new version from the capture.
    """
    report = verify_catalog(resolve_home(home), asset_ids, version, progress=progress)
    if as_json:
        click.echo(json.dumps(report, indent=2))
    else:
        db_line = "ok" if report["database"]["ok"] else f"DAMAGED: {report['database']['detail']}"
        click.echo(f"database: {db_line}")
        for v in report["versions"]:
            print_entry(f"{v['id']} v{v['version']}", v, written="published")
        for rel in report["unregistered"]:
            click.echo(f"{rel}: a version folder no catalog row registers (never served)")
        print_summary(report["summary"], report["summary"]["versions"], "version(s)")
    if not report["ok"]:
        sys.exit(1)
