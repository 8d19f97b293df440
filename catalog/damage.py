"""The catalog's damage log: versions found damaged, and the cheap check that finds most damage.

:class:`DamageLog` is part of :class:`catalog.api.Catalog`. A read that meets a damaged or missing
chunk is refused (``catalog.integrity``) and the finding kept in ``damaged_versions``, so that
``catalog show`` marks the version and ``workflow run`` publishes a new one from the capture
instead of treating the damaged one as done. ``catalog verify`` (``catalog.verify``) reads every
chunk and clears the mark of a version found whole again.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

from catalog import db, integrity, store
from catalog.keys import utc_now
from paintlight.errors import CatalogError


class DamageLog:
    """Recorded damage of a catalog's versions, and :meth:`quick_check`."""

    def integrity_check(self) -> str:
        """``"ok"`` or the problems SQLite finds (page structure and foreign keys)."""
        return db.integrity_check(self.conn)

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
        return _chunk_sizes_problem(path, attrs)


def _chunk_sizes_problem(path: Path, attrs: dict) -> str | None:
    """The first chunk whose file is missing or of another size than sealed, described; else None."""
    manifest = attrs.get(integrity.INTEGRITY_ATTR) or {}
    for name, chunks in manifest.get("arrays", {}).items():
        for key, (size, crc) in chunks.items():
            bad = integrity.check_chunk(path / name / key, size, crc, read=False)
            if bad is not None:
                return integrity.Problem(name, key, *bad).describe()
    return None
