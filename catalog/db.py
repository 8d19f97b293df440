"""The catalog database: SQLite in ``$PAINTLIGHT_HOME/catalog.sqlite``, schema and migrations.

Why SQLite: it is embedded (no server for a laptop install), transactional, and in WAL mode readers
never block the single writer nor see a half-written version. Every writer takes the write lock up
front (``BEGIN IMMEDIATE``) so two publishers cannot both read "latest = 3" and both insert 4; the
busy timeout makes the second one wait instead of failing.

Schema
------
``catalog_meta``      key/value: ``application`` (``paintlight-catalog``) and ``schema_version``.
``paintings``         one row per asset id: metadata from ``capture.toml`` (title, artist, year,
                      medium, width_mm, height_mm as columns for querying, all keys as JSON).
``capture_revisions`` (painting, revision hash) -> the input file hashes it was computed from.
``asset_versions``    immutable (triggers refuse UPDATE and DELETE): version N per asset, created
                      timestamp, model, components, settings JSON + hash, capture revision, metric
                      columns (fit_rms, heldout_rms, heldout_psnr, heldout_ssim [v2],
                      bytes_per_pixel, fit_seconds) + all metrics as JSON, provenance JSON, the
                      metadata as it was when published, the zarr folder relative to the home and
                      the uuid written into that folder's attrs (checked on load).
``tags``              (painting, name) -> version; ``created`` [v2].
``damaged_versions``  [v3] (painting, version) -> when damage was found and what (one line);
                      ``asset_versions.content_hash`` [v3] is the sha256 recorded at publish.

Migrations
----------
``MIGRATIONS[n]`` takes a schema at version ``n - 1`` to version ``n``; each is applied in its own
``BEGIN IMMEDIATE`` transaction together with the ``schema_version`` bump, so a crash leaves the
database at the old or the new version, never between. ``V1_DDL`` is the first schema exactly as
released; it stays in the code as the base every database is migrated from (and the tests build a
version-1 catalog from it).
"""

from __future__ import annotations

import contextlib
import random
import sqlite3
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from paintlight.errors import CatalogError

APPLICATION = "paintlight-catalog"
DB_NAME = "catalog.sqlite"
#: seconds a writer waits for another writer's lock before giving up
BUSY_TIMEOUT_S = 60.0
SQLITE_MAGIC = b"SQLite format 3\x00"

V1_DDL = """
CREATE TABLE catalog_meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE paintings (
    id            TEXT PRIMARY KEY,
    title         TEXT,
    artist        TEXT,
    year          INTEGER,
    medium        TEXT,
    width_mm      REAL,
    height_mm     REAL,
    metadata_json TEXT NOT NULL DEFAULT '{}',
    created       TEXT NOT NULL,
    updated       TEXT NOT NULL
);
CREATE TABLE capture_revisions (
    painting_id TEXT NOT NULL REFERENCES paintings(id),
    revision    TEXT NOT NULL,
    inputs_json TEXT NOT NULL DEFAULT '{}',
    created     TEXT NOT NULL,
    PRIMARY KEY (painting_id, revision)
);
CREATE TABLE asset_versions (
    painting_id      TEXT NOT NULL REFERENCES paintings(id),
    version          INTEGER NOT NULL CHECK (version >= 1),
    created          TEXT NOT NULL,
    model            TEXT NOT NULL,
    components       INTEGER NOT NULL,
    settings_json    TEXT NOT NULL,
    settings_hash    TEXT NOT NULL,
    capture_revision TEXT,
    fit_rms          REAL,
    heldout_rms      REAL,
    heldout_psnr     REAL,
    bytes_per_pixel  REAL,
    fit_seconds      REAL,
    metrics_json     TEXT NOT NULL,
    provenance_json  TEXT NOT NULL,
    metadata_json    TEXT NOT NULL DEFAULT '{}',
    record_schema    INTEGER NOT NULL,
    path             TEXT NOT NULL,
    data_uuid        TEXT NOT NULL,
    PRIMARY KEY (painting_id, version),
    FOREIGN KEY (painting_id, capture_revision) REFERENCES capture_revisions(painting_id, revision)
);
CREATE INDEX asset_versions_find ON asset_versions (painting_id, capture_revision, settings_hash);
CREATE TRIGGER asset_versions_no_update BEFORE UPDATE ON asset_versions
BEGIN SELECT RAISE(ABORT, 'asset versions are immutable'); END;
CREATE TRIGGER asset_versions_no_delete BEFORE DELETE ON asset_versions
BEGIN SELECT RAISE(ABORT, 'asset versions are immutable'); END;
CREATE TABLE tags (
    painting_id TEXT NOT NULL,
    name        TEXT NOT NULL,
    version     INTEGER NOT NULL,
    PRIMARY KEY (painting_id, name),
    FOREIGN KEY (painting_id, version) REFERENCES asset_versions(painting_id, version)
);
"""

# v2: the held-out SSIM became a queryable column (the evaluation measures it), and tags remember
# when they were set (a curator's "as published last spring" is answered by the tag date).
# Existing tags get the creation time of the version they point at: the best date we have.
V2_SQL = """
ALTER TABLE asset_versions ADD COLUMN heldout_ssim REAL;
ALTER TABLE tags ADD COLUMN created TEXT;
UPDATE tags SET created = (
    SELECT v.created FROM asset_versions v
    WHERE v.painting_id = tags.painting_id AND v.version = tags.version
);
"""

# v3: integrity. Each version records at publish time the sha256 of its folder's metadata, which
# holds every chunk's size and crc32c (catalog.integrity.content_hash); NULL for older versions.
# Damage found later (by `catalog verify` or a refused read) goes in its own table: the version
# rows stay immutable, and a version restored from a backup can be cleared by verifying it again.
V3_SQL = """
ALTER TABLE asset_versions ADD COLUMN content_hash TEXT;
CREATE TABLE damaged_versions (
    painting_id TEXT NOT NULL,
    version     INTEGER NOT NULL,
    found       TEXT NOT NULL,
    detail      TEXT NOT NULL,
    PRIMARY KEY (painting_id, version),
    FOREIGN KEY (painting_id, version) REFERENCES asset_versions(painting_id, version)
);
"""

#: MIGRATIONS[n] brings a version n-1 schema to version n (MIGRATIONS[1] creates the v1 schema).
MIGRATIONS: dict[int, str] = {1: V1_DDL, 2: V2_SQL, 3: V3_SQL}
SCHEMA_VERSION = max(MIGRATIONS)


def _translate(exc: sqlite3.Error, path: Path) -> CatalogError:
    """One-line CatalogError for a SQLite failure that means 'this file is not a usable catalog'."""
    msg = str(exc).strip() or type(exc).__name__
    if isinstance(exc, sqlite3.OperationalError) and "locked" in msg:
        return CatalogError(
            f"the catalog is busy: another process kept it locked for more than "
            f"{BUSY_TIMEOUT_S:.0f} s ({msg})",
            path=str(path),
        )
    return CatalogError(f"not a usable paintlight catalog database ({msg})", path=str(path))


def _check_header(path: Path) -> None:
    """Refuse files that are not SQLite before sqlite3 half-opens them."""
    if not path.exists():
        return
    if path.is_dir():
        raise CatalogError("the catalog database path is a folder, not a file", path=str(path))
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head and head != SQLITE_MAGIC:
        raise CatalogError(
            "not a paintlight catalog: the file is not a SQLite database "
            "(move it aside to start a new catalog)",
            path=str(path),
        )


def connect(path: str | Path) -> sqlite3.Connection:
    """Open (creating if absent) the catalog at ``path`` and bring its schema up to date.

    Parameters
    ----------
    path : path-like
        The ``catalog.sqlite`` file.

    Returns
    -------
    sqlite3.Connection
        In autocommit mode (``isolation_level=None``): transactions are explicit, see
        :func:`write_transaction`. Rows are ``sqlite3.Row``.

    Raises
    ------
    CatalogError
        The file is not SQLite, is a SQLite database of some other application, is corrupt, or
        was written by a newer paintlight (schema version above ``SCHEMA_VERSION``).
    """
    path = Path(path)
    _check_header(path)
    try:
        conn = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
    except sqlite3.Error as exc:
        raise _translate(exc, path) from None
    try:
        conn.row_factory = sqlite3.Row
        conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        conn.execute("PRAGMA foreign_keys = ON")
        # FULL: a committed version survives power loss, not just a process crash. Writes are
        # a few rows per published version, so the extra fsync costs nothing measurable.
        conn.execute("PRAGMA synchronous = FULL")
        _retry_busy(lambda: _open_wal(conn, path))
        _retry_busy(lambda: migrate(conn, path))
    except sqlite3.Error as exc:
        conn.close()
        raise _translate(exc, path) from None
    except BaseException:
        conn.close()
        raise
    return conn


def _open_wal(conn: sqlite3.Connection, path: Path) -> None:
    """Put the database in WAL mode (a no-op read when it already is)."""
    mode = conn.execute("PRAGMA journal_mode").fetchone()[0]
    if str(mode).lower() != "wal":
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
    if str(mode).lower() != "wal":
        raise CatalogError(f"could not switch the database to WAL mode (got {mode!r})", path=str(path))


def _retry_busy(step: Callable[[], object], budget_s: float = BUSY_TIMEOUT_S) -> None:
    """Run ``step``, retrying while SQLite answers "database is locked", for up to ``budget_s``.

    Some locks are refused at once, without the busy handler: switching a new database to WAL
    while another process does the same (SQLite refuses rather than risk a deadlock), and opening
    while the last connection's close checkpoints the WAL. Measured: six processes creating one
    catalog at once, 26 of 90 failed at ``PRAGMA journal_mode = WAL`` after 0.000 s. Both
    clear within milliseconds, so a short randomised back-off is enough; ``step`` must be safe to
    repeat (the WAL switch and :func:`migrate`, whose steps are transactions, are).
    """
    deadline = time.monotonic() + budget_s
    delay = 0.002
    while True:
        try:
            step()
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) and "busy" not in str(exc):
                raise
            if time.monotonic() + delay > deadline:
                raise
        time.sleep(delay * (0.5 + random.random()))
        delay = min(delay * 2, 0.1)


@contextlib.contextmanager
def write_transaction(
    conn: sqlite3.Connection, path: str | Path = "catalog.sqlite", on_abort: Callable[[], None] | None = None
) -> Iterator[None]:
    """``BEGIN IMMEDIATE`` ... ``COMMIT``; ``ROLLBACK`` on any exception.

    Taking the write lock at ``BEGIN`` (not at the first write) is what makes "read the latest
    version number, insert the next" race-free between processes. ``on_abort`` runs before the
    ``ROLLBACK``, while the lock is still held (``publish`` moves its data back there, so no other
    writer can see it half way).
    """
    try:
        conn.execute("BEGIN IMMEDIATE")
    except sqlite3.Error as exc:
        raise _translate(exc, Path(path)) from None

    def abort():
        try:
            if on_abort is not None:
                on_abort()
        finally:
            with contextlib.suppress(sqlite3.Error):
                conn.execute("ROLLBACK")

    try:
        yield
    except BaseException:
        abort()
        raise
    try:
        conn.execute("COMMIT")
    except sqlite3.Error as exc:
        abort()
        raise _translate(exc, Path(path)) from None


def user_tables(conn: sqlite3.Connection) -> list[str]:
    """Names of the ordinary tables in the database (not SQLite's own)."""
    rows = conn.execute(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name"
    ).fetchall()
    return [r[0] for r in rows]


def schema_version(conn: sqlite3.Connection, path: str | Path = "catalog.sqlite") -> int:
    """The schema version recorded in the database; 0 for an empty database.

    Raises
    ------
    CatalogError
        The database holds tables but is not a paintlight catalog.
    """
    tables = user_tables(conn)
    if not tables:
        return 0
    if "catalog_meta" not in tables:
        shown = ", ".join(tables[:8]) + (", ..." if len(tables) > 8 else "")
        raise CatalogError(
            f"not a paintlight catalog: a SQLite database of something else (tables: {shown})",
            path=str(path),
        )
    rows = dict(conn.execute("SELECT key, value FROM catalog_meta").fetchall())
    if rows.get("application") != APPLICATION or "schema_version" not in rows:
        raise CatalogError(
            "not a paintlight catalog: catalog_meta has no paintlight application marker", path=str(path)
        )
    try:
        return int(rows["schema_version"])
    except ValueError:
        raise CatalogError(
            f"corrupt catalog: schema_version is {rows['schema_version']!r}", path=str(path)
        ) from None


def migrate(
    conn: sqlite3.Connection, path: str | Path = "catalog.sqlite", target: int = SCHEMA_VERSION
) -> int:
    """Apply the migrations from the database's schema version up to ``target``; returns it.

    Each step runs in its own write transaction and re-reads the version inside it, so several
    processes opening an old catalog at once apply each step exactly once.
    """
    current = schema_version(conn, path)
    if current > SCHEMA_VERSION:
        raise CatalogError(
            f"the catalog has schema version {current}, newer than this paintlight understands "
            f"({SCHEMA_VERSION}): upgrade paintlight",
            path=str(path),
        )
    while current < target:
        with write_transaction(conn, path):
            current = schema_version(conn, path)
            if current >= target:
                break
            step = current + 1
            # executescript would COMMIT our transaction first; run the statements one by one
            for statement in _statements(MIGRATIONS[step]):
                conn.execute(statement)
            if step == 1:
                conn.execute(
                    "INSERT INTO catalog_meta (key, value) VALUES ('application', ?)", (APPLICATION,)
                )
                conn.execute("INSERT INTO catalog_meta (key, value) VALUES ('schema_version', '1')")
            else:
                conn.execute("UPDATE catalog_meta SET value = ? WHERE key = 'schema_version'", (str(step),))
            current = step
    return current


def _statements(script: str) -> list[str]:
    """Split a DDL script into statements, keeping ``CREATE TRIGGER ... BEGIN ...; END;`` whole."""
    out: list[str] = []
    buf = ""
    for piece in script.split(";"):
        buf += piece
        if sqlite3.complete_statement(buf + ";"):
            if buf.strip():
                out.append(buf.strip())
            buf = ""
        else:
            buf += ";"
    if buf.strip():
        out.append(buf.strip())
    return out


def integrity_check(conn: sqlite3.Connection) -> str:
    """``PRAGMA integrity_check`` plus foreign keys: ``"ok"`` or the first problems found."""
    result = [r[0] for r in conn.execute("PRAGMA integrity_check").fetchall()]
    fk = conn.execute("PRAGMA foreign_key_check").fetchall()
    if result == ["ok"] and not fk:
        return "ok"
    return "; ".join(result[:5] + [f"foreign key violation in {r[0]} rowid {r[1]}" for r in fk[:5]])
