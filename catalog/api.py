"""The catalog as a Python object: publish versions atomically, resolve, query, tag, load.

:class:`Catalog` opens (creating and migrating) the database of a home and joins the four jobs
done on it, each in its own module:

- ``catalog.reading``: resolve a version spec, fetch records, open a version's data checked;
- ``catalog.publishing``: staging folders, the atomic publish protocol, tags;
- ``catalog.damage``: the damage log and the cheap check that feeds it;
- ``catalog.queries``: the latest of every asset, filtered queries, diffs, incremental runs.

Asset ids, tag names and settings hashes are defined in ``catalog.keys`` (and importable from here).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

from catalog import db
from catalog.damage import DamageLog
from catalog.keys import check_id, check_tag, settings_hash, utc_now
from catalog.publishing import Publishing
from catalog.queries import Queries
from catalog.reading import VersionReading
from paintlight.errors import CatalogError

__all__ = ["Catalog", "check_id", "check_tag", "settings_hash", "utc_now"]


class Catalog(VersionReading, Publishing, DamageLog, Queries):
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
