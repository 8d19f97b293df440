"""Writing to the catalog: staging folders, publishing a version atomically, tags.

Publishing protocol (why a version is never lost or half-visible)
----------------------------------------------------------------
1. Workers write the version's tiles into ``assets/.staging/<id>-<uuid>.<pid>.zarr`` (the pid of
   the process that created it; :meth:`Publishing.create_staging` first removes the folders of
   processes that died).
2. :meth:`Publishing.publish` seals it (meta, fsync, ``complete``), outside any lock.
3. In one ``BEGIN IMMEDIATE`` transaction: read the asset's highest version N, reserve N + 1,
   insert the painting / capture revision / version rows, ``os.rename`` the staging folder to
   ``assets/<id>/v<N+1>.zarr`` (atomic on one filesystem), fsync the folders, ``COMMIT``.
   The write lock serialises publishers across processes: two can never both take N + 1.
4. Readers resolve versions only through committed rows, and check the uuid in the folder's attrs
   against the row. A crash after the rename but before the commit leaves an unregistered
   ``v<N+1>.zarr`` that no reader can reach; the next publisher of that asset moves it aside to
   ``assets/.orphaned/`` (never deleting user data) and takes the number.

:class:`Publishing` is part of :class:`catalog.api.Catalog`, which provides ``home``,
``assets_dir``, ``staging_dir``, ``orphan_dir``, ``db_path``, ``conn`` and ``_rows``.
"""

from __future__ import annotations

import os
import uuid as uuidlib
from pathlib import Path

from catalog import db, integrity, store
from catalog.keys import check_id, check_tag, settings_hash, utc_now
from catalog.records import METRIC_COLUMNS, RECORD_SCHEMA_VERSION, canonical_json, json_safe
from paintlight.asset import Asset
from paintlight.errors import CatalogError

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
_RECORD_KEYS = frozenset(
    {"settings", "settings_hash", "capture_revision", "metrics", "provenance", "metadata", "inputs"}
)


class Publishing:
    """Staging, publishing and tagging versions of one catalog."""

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
        staging = self._own_staging(asset_id, staging)
        attrs = store.read_attrs(staging)
        if attrs.get("asset_id") != asset_id:
            raise CatalogError(f"staging folder belongs to asset {attrs.get('asset_id')!r}, not {asset_id!r}")
        if not attrs.get("complete"):
            attrs = store.finish_staging(staging, meta)
        rec = normalise_record(record, attrs)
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
            n, target = self._reserve_number(asset_id, asset_dir)
            self._insert_rows(asset_id, n, attrs, rec, chash)
            os.rename(staging, target)
            renamed.append(target)
            store._fsync_dir(asset_dir)
            store._fsync_dir(self.staging_dir)
            self._before_commit(asset_id, n, target)
        return n

    def _own_staging(self, asset_id: str, staging: str | Path) -> Path:
        """``staging`` as a Path if it is a folder of this catalog's staging root, else CatalogError."""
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
        return staging

    def _reserve_number(self, asset_id: str, asset_dir: Path) -> tuple[int, Path]:
        """The next version number and its folder, under the write lock; an orphan there moves aside."""
        row = self.conn.execute(
            "SELECT MAX(version) FROM asset_versions WHERE painting_id = ?", (asset_id,)
        ).fetchone()
        n = (row[0] or 0) + 1
        target = asset_dir / f"v{n}.zarr"
        if target.exists():
            # left by a publisher that crashed between its rename and its commit: it was
            # never visible; keep it for inspection, out of the way
            self.orphan_dir.mkdir(exist_ok=True)
            os.rename(target, self.orphan_dir / f"{asset_id}-v{n}-{uuidlib.uuid4().hex[:8]}.zarr")
        return n, target

    def _insert_rows(self, asset_id: str, n: int, attrs: dict, rec: dict, chash: str) -> None:
        """The painting, capture revision and version rows of version ``n`` (inside the transaction)."""
        md = rec["metadata"]
        now = utc_now()  # under the lock: creation times sort in version order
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
        self.conn.execute(_INSERT_VERSION, _version_values(asset_id, n, now, attrs, rec, chash))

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


def _version_values(asset_id: str, n: int, now: str, attrs: dict, rec: dict, chash: str) -> tuple:
    """The ``asset_versions`` row of version ``n``, in ``_INSERT_VERSION``'s column order."""
    m = rec["metrics"]
    return (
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
        canonical_json(rec["metadata"]),
        RECORD_SCHEMA_VERSION,
        f"assets/{asset_id}/v{n}.zarr",
        attrs["uuid"],
        chash,
    )


def normalise_record(record: dict, attrs: dict) -> dict:
    """The record a version is published with: every key present, JSON-safe, sizes from the store.

    ``attrs`` are the sealed staging folder's: the store is the authority on ``bytes_per_pixel``,
    and its ``metadata`` stands in when the record has none.
    """
    record = dict(record or {})
    unknown = sorted(set(record) - _RECORD_KEYS)
    if unknown:
        raise CatalogError(f"unknown record keys {unknown}")
    settings = json_safe(record.get("settings") or {})
    if not isinstance(settings, dict):
        raise CatalogError("record['settings'] must be a dict")
    metrics = dict(json_safe(record.get("metrics") or {}))
    metrics["bytes_per_pixel"] = float(attrs["bytes_per_pixel"])
    for key in ("fit_rms", "fit_seconds"):
        metrics.setdefault(key, None)
    provenance = dict(json_safe(record.get("provenance") or {}))
    inputs = dict(json_safe(record.get("inputs") or provenance.get("inputs") or {}))
    provenance.setdefault("inputs", inputs)
    provenance.setdefault("package_version", _package_version())
    provenance.setdefault("published_by", {"host": os.uname().nodename, "pid": os.getpid()})
    capture_revision = record.get("capture_revision")
    return {
        "settings": settings,
        "settings_hash": str(record.get("settings_hash") or settings_hash(settings)),
        "capture_revision": None if capture_revision is None else str(capture_revision),
        "metrics": metrics,
        "provenance": provenance,
        "inputs": inputs,
        "metadata": dict(json_safe(record.get("metadata") or attrs.get("metadata") or {})),
    }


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
