"""The catalog as a Python object: publish versions atomically, resolve, query, tag, load.

Publishing protocol (why a version is never lost or half-visible)
----------------------------------------------------------------
1. Workers write the version's tiles into ``assets/.staging/<id>-<uuid>.<pid>.zarr`` (the pid of
   the process that created it; :meth:`Catalog.create_staging` first removes the folders of
   processes that died).
2. :meth:`Catalog.publish` seals it (meta, fsync, ``complete``), outside any lock.
3. In one ``BEGIN IMMEDIATE`` transaction: read the asset's highest version N, reserve N + 1,
   insert the painting / capture revision / version rows, ``os.rename`` the staging folder to
   ``assets/<id>/v<N+1>.zarr`` (atomic on one filesystem), fsync the folders, ``COMMIT``.
   The write lock serialises publishers across processes: two can never both take N + 1.
4. Readers resolve versions only through committed rows, and check the uuid in the folder's attrs
   against the row. A crash after the rename but before the commit leaves an unregistered
   ``v<N+1>.zarr`` that no reader can reach; the next publisher of that asset moves it aside to
   ``assets/.orphaned/`` (never deleting user data) and takes the number.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
import sqlite3
import uuid as uuidlib
from pathlib import Path

from catalog import db, integrity, store
from catalog.query import compile_where
from catalog.records import METRIC_COLUMNS, RECORD_SCHEMA_VERSION, VersionRecord, canonical_json, json_safe
from paintlight.asset import Asset
from paintlight.errors import CatalogError

#: asset ids become folder names: one safe path component, no leading dot
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
#: tag names must not read as a version number ("3", "v3") nor as "latest"
TAG_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9._-]{0,63}")
_VERSION_SPEC = re.compile(r"[vV]?([0-9]{1,9})")
RESERVED_TAGS = frozenset({"latest"})

_SELECT = """
SELECT v.*, c.inputs_json AS inputs_json
FROM asset_versions v
JOIN paintings p ON p.id = v.painting_id
LEFT JOIN capture_revisions c ON c.painting_id = v.painting_id AND c.revision = v.capture_revision
"""
_UPSERT_PAINTING = """
INSERT INTO paintings (id, title, artist, year, medium, width_mm, height_mm, metadata_json, created, updated)
VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
ON CONFLICT(id) DO UPDATE SET title = excluded.title, artist = excluded.artist, year = excluded.year,
    medium = excluded.medium, width_mm = excluded.width_mm, height_mm = excluded.height_mm,
    metadata_json = excluded.metadata_json, updated = excluded.updated
"""
_INSERT_REVISION = """
INSERT OR IGNORE INTO capture_revisions (painting_id, revision, inputs_json, created) VALUES (?, ?, ?, ?)
"""
# the metric columns are in METRIC_COLUMNS order
_INSERT_VERSION = """
INSERT INTO asset_versions (painting_id, version, created, model, components, settings_json, settings_hash,
    capture_revision, fit_rms, heldout_rms, heldout_psnr, heldout_ssim, bytes_per_pixel, fit_seconds,
    metrics_json, provenance_json, metadata_json, record_schema, path, data_uuid, content_hash)
VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
"""
_LATEST = "v.version = (SELECT MAX(w.version) FROM asset_versions w WHERE w.painting_id = v.painting_id)"


def check_id(asset_id) -> str:
    """Return ``asset_id`` if it is a safe asset id, else raise CatalogError naming it.

    A safe id is one path component: ``[A-Za-z0-9][A-Za-z0-9._-]{0,127}`` (so no ``/``, no ``..``
    as a component, no NUL, no leading dot). Capture folder names already follow it.
    """
    if not isinstance(asset_id, str) or not ID_PATTERN.fullmatch(asset_id):
        raise CatalogError(
            f"invalid asset id {asset_id!r}: use letters, digits, '.', '_' and '-' "
            "(first character a letter or digit, at most 128)"
        )
    return asset_id


def check_tag(name) -> str:
    """Return ``name`` if it can be a tag name, else raise CatalogError."""
    if not isinstance(name, str) or not TAG_PATTERN.fullmatch(name):
        raise CatalogError(
            f"invalid tag name {name!r}: start with a letter, then letters, digits, '.', '_' or '-' "
            "(at most 64)"
        )
    if name.lower() in RESERVED_TAGS or _VERSION_SPEC.fullmatch(name):
        raise CatalogError(f"invalid tag name {name!r}: it reads as a version (reserved)")
    return name


def utc_now() -> str:
    """ISO-8601 UTC with microseconds and a ``Z``: sorts as text in time order."""
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def settings_hash(settings: dict) -> str:
    """sha256 of the canonical JSON of the settings."""
    return hashlib.sha256(canonical_json(settings).encode()).hexdigest()


def _package_version() -> str:
    import paintlight

    return getattr(paintlight, "__version__", "unknown")


def _year(value):
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _real(value):
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


class Catalog:
    """The catalog in ``home`` (``$PAINTLIGHT_HOME``): opens, creates and migrates the database.

    Parameters
    ----------
    home : path-like
        Holds ``catalog.sqlite`` and ``assets/``; created if absent.
    create : bool
        If False, a home without a database is an error (read-only commands use this, so a typo in
        ``--home`` says so instead of creating an empty catalog).
    """

    def __init__(self, home: str | Path, *, create: bool = True):
        self.home = Path(home)
        self.db_path = self.home / db.DB_NAME
        if not create and not self.db_path.exists():
            raise CatalogError(
                "no catalog here (no catalog.sqlite): run `workflow run` first", path=str(self.home)
            )
        if self.home.exists() and not self.home.is_dir():
            raise CatalogError("the catalog home is not a folder", path=str(self.home))
        self.assets_dir = self.home / "assets"
        self.staging_dir = self.assets_dir / ".staging"
        self.orphan_dir = self.assets_dir / ".orphaned"
        try:
            self.staging_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CatalogError(
                f"cannot create the catalog folders ({exc.strerror})", path=str(self.home)
            ) from None
        self.conn = db.connect(self.db_path)

    # ------------------------------------------------------------------ plumbing
    def close(self) -> None:
        self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _rows(self, sql: str, params=()) -> list[sqlite3.Row]:
        try:
            return self.conn.execute(sql, params).fetchall()
        except sqlite3.Error as exc:
            raise db._translate(exc, self.db_path) from None

    def _tags_for(self, asset_id: str | None = None) -> dict[tuple[str, int], list[str]]:
        if asset_id is None:
            rows = self._rows("SELECT painting_id, name, version FROM tags")
        else:
            rows = self._rows(
                "SELECT painting_id, name, version FROM tags WHERE painting_id = ?", (asset_id,)
            )
        out: dict[tuple[str, int], list[str]] = {}
        for r in rows:
            out.setdefault((r["painting_id"], r["version"]), []).append(r["name"])
        return out

    def _records(self, where: str, params=(), order: str = "v.painting_id, v.version") -> list[VersionRecord]:
        rows = self._rows(f"{_SELECT} WHERE {where} ORDER BY {order}", params)
        tags = self._tags_for()
        return [
            VersionRecord.from_row(r, tuple(tags.get((r["painting_id"], r["version"]), ()))) for r in rows
        ]

    def integrity_check(self) -> str:
        """``"ok"`` or the problems SQLite finds (page structure and foreign keys)."""
        return db.integrity_check(self.conn)

    # ------------------------------------------------------------------ reading
    def ids(self) -> list[str]:
        """Every asset id with at least one version, sorted."""
        rows = self._rows("SELECT DISTINCT painting_id FROM asset_versions ORDER BY painting_id")
        return [r[0] for r in rows]

    def _require_asset(self, asset_id: str) -> None:
        check_id(asset_id)
        if not self._rows("SELECT 1 FROM asset_versions WHERE painting_id = ? LIMIT 1", (asset_id,)):
            known = self.ids()
            shown = ", ".join(known[:10]) + (", ..." if len(known) > 10 else "")
            raise CatalogError(
                f"no asset {asset_id!r} in the catalog at {self.home}"
                + (f" (assets: {shown})" if known else " (it is empty)")
            )

    def versions(self, asset_id: str) -> list[int]:
        """The version numbers of an asset, ascending (empty if unknown)."""
        check_id(asset_id)
        rows = self._rows(
            "SELECT version FROM asset_versions WHERE painting_id = ? ORDER BY version", (asset_id,)
        )
        return [r[0] for r in rows]

    def resolve_version(self, asset_id: str, spec=None) -> int:
        """The version number meant by ``spec``: None or ``"latest"``, an int, ``"3"``, ``"v3"``, or a tag.

        Raises
        ------
        CatalogError
            Unknown asset, version or tag (the message lists what exists).
        """
        self._require_asset(asset_id)
        versions = self.versions(asset_id)
        if spec is None or (isinstance(spec, str) and spec.strip().lower() == "latest"):
            return versions[-1]
        if isinstance(spec, bool):
            raise CatalogError(f"invalid version {spec!r}")
        if isinstance(spec, int):
            number = spec
        else:
            spec = str(spec).strip()
            m = _VERSION_SPEC.fullmatch(spec)
            if m:
                number = int(m.group(1))
            else:
                # any other string is a tag name, looked up as a plain value
                rows = self._rows(
                    "SELECT version FROM tags WHERE painting_id = ? AND name = ?", (asset_id, spec)
                )
                if not rows:
                    tags = sorted(
                        r[0] for r in self._rows("SELECT name FROM tags WHERE painting_id = ?", (asset_id,))
                    )
                    raise CatalogError(
                        f"asset {asset_id!r} has no version or tag {spec!r} "
                        f"(versions 1-{versions[-1]}" + (f"; tags: {', '.join(tags)})" if tags else ")")
                    )
                return int(rows[0][0])
        if number not in versions:
            raise CatalogError(f"asset {asset_id!r} has no version {number} (versions 1-{versions[-1]})")
        return number

    def get(self, asset_id: str, version=None) -> VersionRecord:
        """The record of one version (``version`` as in :meth:`resolve_version`)."""
        n = self.resolve_version(asset_id, version)
        return self._records("v.painting_id = ? AND v.version = ?", (asset_id, n))[0]

    def latest(self, asset_id: str) -> VersionRecord:
        return self.get(asset_id, None)

    def history(self, asset_id: str) -> list[VersionRecord]:
        """Every version of an asset, oldest first."""
        self._require_asset(asset_id)
        return self._records("v.painting_id = ?", (asset_id,))

    def list(self) -> list[VersionRecord]:
        """The latest version of every asset, by id."""
        return self._records(_LATEST)

    def query(self, conditions=(), *, all_versions: bool = False) -> list[VersionRecord]:
        """Versions matching every ``(field, op, value)`` (see :mod:`catalog.query`).

        Only each asset's latest version is considered unless ``all_versions``.
        """
        where, params = compile_where(conditions)
        if not all_versions:
            where = f"{_LATEST} AND {where}"
        return self._records(where, params)

    def find_version(self, asset_id: str, capture_revision: str | None, settings_hash: str) -> int | None:
        """Latest version fitted from this capture revision with these settings, or None.

        The pipeline calls this to skip captures whose inputs and settings did not change.
        """
        check_id(asset_id)
        rows = self._rows(
            "SELECT MAX(version) FROM asset_versions WHERE painting_id = ? AND capture_revision IS ? "
            "AND settings_hash = ?",
            (asset_id, capture_revision, settings_hash),
        )
        if rows[0][0] is None:
            return None
        n = int(rows[0][0])
        # a damaged version does not count as done: the run publishes a new one from the capture
        if self.damage(asset_id, n) is not None:
            return None
        problem = self.quick_check(asset_id, n)
        if problem is not None:
            self.record_damage(asset_id, n, problem)
            return None
        return n

    def version_path(self, asset_id: str, version=None) -> Path:
        """The zarr folder of a registered version."""
        return self.home / self.get(asset_id, version).path

    def _version_row(self, asset_id: str, n: int):
        row = self._rows(
            "SELECT path, data_uuid, content_hash FROM asset_versions WHERE painting_id = ? AND version = ?",
            (asset_id, n),
        )[0]
        expected = f"assets/{asset_id}/v{n}.zarr"
        if row["path"] != expected:
            # the layout is fixed; a row pointing elsewhere (e.g. edited to "../..") is not followed
            raise CatalogError(
                f"corrupt catalog row: {asset_id} v{n} points at {row['path']!r}, not {expected!r}",
                path=str(self.db_path),
            )
        return row

    def open_version(self, asset_id: str, version=None) -> store.VersionReader:
        """A registered version opened for checked, window-by-window reading.

        Every array read through it refuses damaged or missing chunks
        (:class:`catalog.integrity.DamagedError`); a version whose folder is gone, or whose metadata
        no longer matches the content hash recorded at publish, is refused here. Damage found is
        recorded (:meth:`damage`), so ``catalog show`` marks the version.
        """
        n = self.resolve_version(asset_id, version)
        row = self._version_row(asset_id, n)
        path = self.home / row["path"]
        try:
            reader = store.open_version(path, expect_uuid=row["data_uuid"])
            if row["content_hash"] is not None and integrity.content_hash(path) != row["content_hash"]:
                raise integrity.DamagedError(
                    f"asset {asset_id} v{n}: its metadata differs from what was published (content hash); "
                    "nothing is served from it: re-run `workflow run` to publish a new version from its "
                    "capture (or restore the folder from a backup)",
                    path=str(path),
                    asset_id=asset_id,
                    version=n,
                )
        except CatalogError as exc:
            if isinstance(exc, integrity.DamagedError) or not path.is_dir():
                self.record_damage(asset_id, n, exc.message.split(": ", 1)[-1])
            raise
        return _RecordingReader(self, asset_id, n, reader)

    def load_asset(self, asset_id: str, version=None) -> Asset:
        """The asset of a version (``None`` = latest, an int, ``"v3"`` or a tag name), every chunk checked."""
        n = self.resolve_version(asset_id, version)
        self.open_version(asset_id, n)  # folder, uuid and content hash
        row = self._version_row(asset_id, n)
        try:
            return store.load_asset(self.home / row["path"], expect_uuid=row["data_uuid"])
        except integrity.DamagedError as exc:
            self.record_damage(asset_id, n, exc.problems[0].describe() if exc.problems else exc.message)
            raise

    # ------------------------------------------------------------------ integrity
    def damage(self, asset_id: str, version: int) -> dict | None:
        """``{"found": time, "detail": str}`` if damage was recorded for this version, else None."""
        rows = self._rows(
            "SELECT found, detail FROM damaged_versions WHERE painting_id = ? AND version = ?",
            (asset_id, int(version)),
        )
        return None if not rows else {"found": rows[0]["found"], "detail": rows[0]["detail"]}

    def damaged(self) -> dict[tuple[str, int], dict]:
        """Every recorded damage: ``{(asset_id, version): {"found", "detail"}}``."""
        rows = self._rows("SELECT painting_id, version, found, detail FROM damaged_versions")
        return {(r[0], r[1]): {"found": r[2], "detail": r[3]} for r in rows}

    def record_damage(self, asset_id: str, version: int, detail: str) -> None:
        """Mark a version damaged (the first finding is kept). Never fails the caller's refusal."""
        try:
            with db.write_transaction(self.conn, self.db_path):
                self.conn.execute(
                    "INSERT OR IGNORE INTO damaged_versions (painting_id, version, found, detail) "
                    "VALUES (?, ?, ?, ?)",
                    (asset_id, int(version), utc_now(), str(detail)),
                )
        except (CatalogError, sqlite3.Error):
            pass  # a read-only or locked database: the read is refused all the same

    def clear_damage(self, asset_id: str, version: int) -> None:
        """Forget recorded damage (a verification found the version whole again, e.g. restored)."""
        with db.write_transaction(self.conn, self.db_path):
            self.conn.execute(
                "DELETE FROM damaged_versions WHERE painting_id = ? AND version = ?", (asset_id, int(version))
            )

    def quick_check(self, asset_id: str, version: int) -> str | None:
        """What is wrong with a version without reading its chunks (folder, metadata, chunk sizes)."""
        row = self._version_row(asset_id, int(version))
        path = self.home / row["path"]
        if not path.is_dir():
            return "the version folder is missing"
        if row["content_hash"] is not None and integrity.content_hash(path) != row["content_hash"]:
            return "its metadata differs from what was published (content hash)"
        try:
            attrs = store.read_attrs(path)
        except CatalogError as exc:
            return exc.message
        manifest = attrs.get(integrity.INTEGRITY_ATTR) or {}
        for name, chunks in manifest.get("arrays", {}).items():
            for key, (size, crc) in chunks.items():
                bad = integrity.check_chunk(path / name / key, size, crc, read=False)
                if bad is not None:
                    return integrity.Problem(name, key, *bad).describe()
        return None

    def open_asset(self, asset_id: str, version=None) -> Asset:
        """The asset of a version with its per-pixel maps left on disk, read window by window.

        The same checks and values as :meth:`load_asset` (every window read checks its chunks:
        ``catalog.store.open_asset``); what every command that renders, exports or publishes uses,
        so that memory is bounded by the window it works on and not by the painting.
        """
        n = self.resolve_version(asset_id, version)
        self.open_version(asset_id, n)  # folder, uuid and content hash
        row = self._version_row(asset_id, n)
        return store.open_asset(self.home / row["path"], expect_uuid=row["data_uuid"])

    def diff(self, asset_id: str, v1, v2) -> dict:
        """What changed from version ``v1`` to ``v2``: settings, metrics, inputs, model.

        Returns
        -------
        dict
            ``id``, ``from``, ``to`` (version numbers); ``changes``: {field: {"from": a, "to": b}}
            for ``model``, ``components``, ``capture_revision``, ``settings.<key>``,
            ``metadata.<key>``; ``metrics``: {name: {"from", "to", "delta"}} for every metric that
            differs; ``inputs``: {"added": [...], "removed": [...], "changed": [...]} file names.
        """
        a, b = self.get(asset_id, v1), self.get(asset_id, v2)
        changes: dict[str, dict] = {}
        for key in ("model", "components", "capture_revision", "settings_hash"):
            if getattr(a, key) != getattr(b, key):
                changes[key] = {"from": getattr(a, key), "to": getattr(b, key)}
        for prefix, da, dbb in (("settings", a.settings, b.settings), ("metadata", a.metadata, b.metadata)):
            for key in sorted(set(da) | set(dbb)):
                if da.get(key) != dbb.get(key):
                    changes[f"{prefix}.{key}"] = {"from": da.get(key), "to": dbb.get(key)}
        metrics: dict[str, dict] = {}
        ma, mb = a.metrics.to_dict(), b.metrics.to_dict()
        for key in sorted(set(ma) | set(mb)):
            x, y = ma.get(key), mb.get(key)
            if x != y:
                delta = y - x if isinstance(x, int | float) and isinstance(y, int | float) else None
                metrics[key] = {"from": x, "to": y, "delta": delta}
        ia, ib = a.inputs, b.inputs
        inputs = {
            "added": sorted(set(ib) - set(ia)),
            "removed": sorted(set(ia) - set(ib)),
            "changed": sorted(k for k in set(ia) & set(ib) if ia[k] != ib[k]),
        }
        return {
            "id": asset_id,
            "from": a.version,
            "to": b.version,
            "changes": changes,
            "metrics": metrics,
            "inputs": inputs,
        }

    # ------------------------------------------------------------------ writing
    def create_staging(self, asset_id: str, **kwargs) -> Path:
        """A fresh staging version folder (see :func:`catalog.store.create_staging` for kwargs).

        Staging folders left by dead processes (:func:`catalog.store.clean_dead_stagings`) are
        removed first: they can never be published.
        """
        check_id(asset_id)
        store.clean_dead_stagings(self.staging_dir)
        return store.create_staging(self.staging_dir, asset_id, **kwargs)

    def tag(self, asset_id: str, version, name: str, *, force: bool = False) -> int:
        """Point tag ``name`` of an asset at a version; returns the version number.

        Re-tagging the same version is a no-op; moving an existing tag needs ``force``.
        """
        check_tag(name)
        with db.write_transaction(self.conn, self.db_path):
            n = self.resolve_version(asset_id, version)
            rows = self._rows("SELECT version FROM tags WHERE painting_id = ? AND name = ?", (asset_id, name))
            if rows and rows[0][0] != n and not force:
                raise CatalogError(
                    f"tag {name!r} of {asset_id!r} already names version {rows[0][0]} "
                    "(use --force to move it)"
                )
            if not rows:
                self.conn.execute(
                    "INSERT INTO tags (painting_id, name, version, created) VALUES (?, ?, ?, ?)",
                    (asset_id, name, n, utc_now()),
                )
            elif rows[0][0] != n:
                self.conn.execute(
                    "UPDATE tags SET version = ?, created = ? WHERE painting_id = ? AND name = ?",
                    (n, utc_now(), asset_id, name),
                )
        return n

    def _normalise_record(self, record: dict, attrs: dict) -> dict:
        record = dict(record or {})
        unknown = sorted(
            set(record)
            - {"settings", "settings_hash", "capture_revision", "metrics", "provenance", "metadata", "inputs"}
        )
        if unknown:
            raise CatalogError(f"unknown record keys {unknown}")
        settings = json_safe(record.get("settings") or {})
        if not isinstance(settings, dict):
            raise CatalogError("record['settings'] must be a dict")
        metrics = dict(json_safe(record.get("metrics") or {}))
        # the store is the authority on storage size
        metrics["bytes_per_pixel"] = float(attrs["bytes_per_pixel"])
        for key in ("fit_rms", "fit_seconds"):
            metrics.setdefault(key, None)
        provenance = dict(json_safe(record.get("provenance") or {}))
        inputs = dict(json_safe(record.get("inputs") or provenance.get("inputs") or {}))
        provenance.setdefault("inputs", inputs)
        provenance.setdefault("package_version", _package_version())
        provenance.setdefault("published_by", {"host": os.uname().nodename, "pid": os.getpid()})
        metadata = dict(json_safe(record.get("metadata") or attrs.get("metadata") or {}))
        capture_revision = record.get("capture_revision")
        return {
            "settings": settings,
            "settings_hash": str(record.get("settings_hash") or settings_hash(settings)),
            "capture_revision": None if capture_revision is None else str(capture_revision),
            "metrics": metrics,
            "provenance": provenance,
            "inputs": inputs,
            "metadata": metadata,
        }

    def _before_commit(self, asset_id: str, version: int, target: Path) -> None:
        """Hook between the rename into place and the COMMIT (tests simulate a crash here)."""

    def publish(self, asset_id: str, staging: str | Path, meta: dict, record: dict) -> int:
        """Seal a staging version and make it the asset's next version; returns its number.

        Parameters
        ----------
        asset_id : str
        staging : path-like
            From :meth:`create_staging`, tiles written.
        meta : dict
            The non-tile asset fields (:func:`catalog.store.finish_staging`). Ignored if the
            staging folder is already sealed.
        record : dict
            ``settings``, ``settings_hash`` (computed if absent), ``capture_revision``, ``metrics``
            (``fit_rms``, ``fit_seconds``, ``heldout_*``; ``bytes_per_pixel`` is computed from the
            stored dtypes), ``provenance`` (``inputs``, ``package_version`` added if absent),
            ``metadata`` (capture.toml).

        Returns
        -------
        int
            The version number N (1 for a new asset).
        """
        check_id(asset_id)
        staging = Path(staging)
        try:
            inside = staging.resolve().parent == self.staging_dir.resolve()
        except OSError:
            inside = False
        if not inside or not staging.is_dir():
            raise CatalogError(
                "publish needs a folder made by create_staging in this catalog", path=str(staging)
            )
        attrs = store.read_attrs(staging)
        if attrs.get("asset_id") != asset_id:
            raise CatalogError(f"staging folder belongs to asset {attrs.get('asset_id')!r}, not {asset_id!r}")
        if not attrs.get("complete"):
            attrs = store.finish_staging(staging, meta)
        rec = self._normalise_record(record, attrs)
        md = rec["metadata"]
        # sealed: the folder never changes again; its hash binds every chunk's size and crc32c
        chash = integrity.content_hash(staging)
        asset_dir = self.assets_dir / asset_id
        asset_dir.mkdir(exist_ok=True)
        renamed: list[Path] = []

        def put_back():
            # not committed: move the data back (still under the lock) so the caller can retry
            if renamed and renamed[0].exists() and not staging.exists():
                os.rename(renamed[0], staging)

        with db.write_transaction(self.conn, self.db_path, on_abort=put_back):
            row = self.conn.execute(
                "SELECT MAX(version) FROM asset_versions WHERE painting_id = ?", (asset_id,)
            ).fetchone()
            n = (row[0] or 0) + 1
            now = utc_now()  # under the lock: creation times sort in version order
            target = asset_dir / f"v{n}.zarr"
            if target.exists():
                # left by a publisher that crashed between its rename and its commit: it was
                # never visible; keep it for inspection, out of the way
                self.orphan_dir.mkdir(exist_ok=True)
                os.rename(target, self.orphan_dir / f"{asset_id}-v{n}-{uuidlib.uuid4().hex[:8]}.zarr")
            self.conn.execute(
                _UPSERT_PAINTING,
                (
                    asset_id,
                    md.get("title"),
                    md.get("artist"),
                    _year(md.get("year")),
                    md.get("medium"),
                    _real(md.get("width_mm", attrs.get("width_mm"))),
                    _real(md.get("height_mm", attrs.get("height_mm"))),
                    canonical_json(md),
                    now,
                    now,
                ),
            )
            if rec["capture_revision"] is not None:
                self.conn.execute(
                    _INSERT_REVISION,
                    (asset_id, rec["capture_revision"], canonical_json(rec["inputs"]), now),
                )
            m = rec["metrics"]
            self.conn.execute(
                _INSERT_VERSION,
                (
                    asset_id,
                    n,
                    now,
                    attrs["model"],
                    # light-basis versions: their coefficient planes are what "components" counts
                    int(attrs["params"]["planes"]["trailing"][0]) if attrs.get("light_model")
                    else int(attrs["n_components"]),
                    canonical_json(rec["settings"]),
                    rec["settings_hash"],
                    rec["capture_revision"],
                    *(_real(m.get(k)) for k in METRIC_COLUMNS),
                    canonical_json(m),
                    canonical_json(rec["provenance"]),
                    canonical_json(md),
                    RECORD_SCHEMA_VERSION,
                    f"assets/{asset_id}/v{n}.zarr",
                    attrs["uuid"],
                    chash,
                ),
            )
            os.rename(staging, target)
            renamed.append(target)
            store._fsync_dir(asset_dir)
            store._fsync_dir(self.staging_dir)
            self._before_commit(asset_id, n, target)
        return n

    def write_asset(self, asset_id: str, asset: Asset, record: dict, *, tile: int = 256) -> int:
        """Publish an in-memory asset as the next version (small assets; tests; the web viewer)."""
        check_id(asset_id)
        staging = self.create_staging(asset_id, **store.staging_args(asset, tile))
        try:
            store.write_arrays(store.open_staging(staging), asset)
            return self.publish(asset_id, staging, store.asset_meta(asset), record)
        except BaseException:
            if staging.exists():
                store.discard(staging)
            raise

    def to_json(self, records) -> str:
        """Records as the stable JSON list (``--json`` of list, history, query)."""
        return json.dumps([r.to_dict() for r in records], indent=2)


class _RecordingReader:
    """A :class:`catalog.store.VersionReader` that records damage in the catalog when a read is refused."""

    def __init__(self, cat: Catalog, asset_id: str, version: int, reader: store.VersionReader):
        self._cat, self._id, self._n, self._reader = cat, asset_id, version, reader

    def __getattr__(self, name):
        return getattr(self._reader, name)

    def __contains__(self, name: str) -> bool:
        return name in self._reader

    def array(self, name: str):
        cat, asset_id, n = self._cat, self._id, self._n
        inner = self._reader.array(name)

        class _Recording:
            shape, dtype, chunks = inner.shape, inner.dtype, inner.chunks

            def __getitem__(self, selection):
                try:
                    return inner[selection]
                except integrity.DamagedError as exc:
                    detail = exc.problems[0].describe() if exc.problems else exc.message
                    cat.record_damage(asset_id, n, detail)
                    raise

        return _Recording()
