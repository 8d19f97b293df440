"""The catalog database: schema migrations, immutability, and files that are not a catalog."""

from __future__ import annotations

import json
import os
import sqlite3

import numpy as np
import pytest

from catalog import db, store
from catalog.api import Catalog
from paintlight.errors import CatalogError
from tests.catalog_support import make_asset, record


def _columns(conn, table):
    return [r[1] for r in conn.execute(f"PRAGMA table_info({table})")]


def _write_v1_catalog(home):
    """A catalog as schema version 1 wrote it: the v1 DDL, rows with only v1 columns, a v1 zarr."""
    home.mkdir()
    path = home / db.DB_NAME
    conn = sqlite3.connect(path, isolation_level=None)
    assert db.migrate(conn, path, target=1) == 1
    asset = make_asset(seed=11)
    staging = store.create_staging(home / "assets" / ".staging", "oil", **store.staging_args(asset))
    store.write_arrays(store.open_staging(staging), asset)
    attrs = store.finish_staging(staging, store.asset_meta(asset))
    (home / "assets" / "oil").mkdir()
    os.rename(staging, home / "assets" / "oil" / "v1.zarr")
    md = json.dumps(asset.metadata)
    conn.execute(
        "INSERT INTO paintings VALUES ('oil', 'Test', 'Nobody', 1650, 'oil', 90, 60, ?, "
        "'2026-03-01T10:00:00.000000Z', '2026-03-01T10:00:00.000000Z')",
        (md,),
    )
    conn.execute(
        "INSERT INTO capture_revisions VALUES ('oil', 'rev1', '{\"a.png\": \"ff\"}', "
        "'2026-03-01T10:00:00.000000Z')"
    )
    conn.execute(
        "INSERT INTO asset_versions (painting_id, version, created, model, components, settings_json, "
        "settings_hash, capture_revision, fit_rms, heldout_rms, heldout_psnr, bytes_per_pixel, fit_seconds, "
        "metrics_json, provenance_json, metadata_json, record_schema, path, data_uuid) VALUES "
        "('oil', 1, '2026-03-01T10:00:00.000000Z', 'paper', 2, '{\"model\":\"paper\"}', 'h1', 'rev1', "
        '4.5, 5.5, 33.0, ?, 12.0, \'{"fit_rms":4.5}\', \'{"package_version":"0.0.9"}\', ?, 1, '
        "'assets/oil/v1.zarr', ?)",
        (attrs["bytes_per_pixel"], md, attrs["uuid"]),
    )
    conn.execute("INSERT INTO tags VALUES ('oil', 'spring', 1)")
    conn.close()
    return asset


def test_opens_a_catalog_written_by_the_previous_schema(tmp_path):
    home = tmp_path / "home"
    asset = _write_v1_catalog(home)
    conn = sqlite3.connect(home / db.DB_NAME)
    assert "heldout_ssim" not in _columns(conn, "asset_versions") and "created" not in _columns(conn, "tags")
    conn.close()

    cat = Catalog(home)
    assert db.schema_version(cat.conn) == db.SCHEMA_VERSION == 3
    assert "heldout_ssim" in _columns(cat.conn, "asset_versions")
    # the migration dated the old tag by the version it names
    assert cat.conn.execute("SELECT created FROM tags").fetchone()[0] == "2026-03-01T10:00:00.000000Z"
    rec = cat.get("oil", "spring")
    assert (rec.version, rec.model, rec.metrics.fit_rms, rec.metrics.heldout_ssim) == (1, "paper", 4.5, None)
    assert rec.inputs == {"a.png": "ff"} and rec.provenance["package_version"] == "0.0.9"
    np.testing.assert_array_equal(cat.load_asset("oil", 1).params["lobe"], asset.params["lobe"])
    # new versions after the migration carry the v2 column
    v = cat.write_asset("oil", make_asset(seed=12), record(metrics={"fit_rms": 3.0, "heldout_ssim": 0.93}))
    assert v == 2 and cat.get("oil").metrics.heldout_ssim == pytest.approx(0.93)
    assert [r.version for r in cat.query([("heldout_ssim", ">", "0.9")], all_versions=True)] == [2]
    assert cat.integrity_check() == "ok"
    cat.close()
    # opening again applies nothing (idempotent)
    assert db.schema_version(Catalog(home).conn) == 3


def test_migrations_are_ordered_and_complete():
    assert sorted(db.MIGRATIONS) == list(range(1, db.SCHEMA_VERSION + 1))
    assert db.MIGRATIONS[1] is db.V1_DDL


def test_versions_are_immutable_in_the_database(tmp_path):
    cat = Catalog(tmp_path)
    cat.write_asset("oil", make_asset(), record())
    with pytest.raises(sqlite3.IntegrityError, match="immutable"):
        cat.conn.execute("UPDATE asset_versions SET fit_rms = 0")
    with pytest.raises(sqlite3.IntegrityError, match="immutable"):
        cat.conn.execute("DELETE FROM asset_versions")
    assert cat.get("oil").metrics.fit_rms == 3.0
    mode = cat.conn.execute("PRAGMA journal_mode").fetchone()[0]
    fk = cat.conn.execute("PRAGMA foreign_keys").fetchone()[0]
    assert (mode, fk) == ("wal", 1)


def test_random_bytes_are_not_a_catalog(tmp_path):
    (tmp_path / db.DB_NAME).write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CatalogError, match="not a SQLite database") as info:
        Catalog(tmp_path)
    assert "\n" not in info.value.one_line() and db.DB_NAME in info.value.one_line()


def test_a_foreign_sqlite_database_is_refused_untouched(tmp_path):
    path = tmp_path / db.DB_NAME
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE users (name TEXT)")
    conn.execute("INSERT INTO users VALUES ('alice')")
    conn.commit()
    conn.close()
    with pytest.raises(CatalogError, match=r"something else \(tables: users\)"):
        Catalog(tmp_path)
    conn = sqlite3.connect(path)
    assert [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")] == ["users"]


def test_a_newer_schema_is_refused(tmp_path):
    Catalog(tmp_path).close()
    conn = sqlite3.connect(tmp_path / db.DB_NAME)
    conn.execute("UPDATE catalog_meta SET value = '99' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(CatalogError, match="schema version 99, newer"):
        Catalog(tmp_path)


def test_damaged_pages_give_a_catalog_error(tmp_path):
    cat = Catalog(tmp_path)
    for i in range(3):
        cat.write_asset(f"a{i}", make_asset(seed=i), record(seed=i))
    cat.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    cat.close()
    path = tmp_path / db.DB_NAME
    data = bytearray(path.read_bytes())
    assert len(data) > 4096 * 2
    # keep the 100-byte header (so the file still says SQLite), overwrite every page after it
    data[100:] = np.random.default_rng(1).bytes(len(data) - 100)
    path.write_bytes(bytes(data))
    with pytest.raises(CatalogError, match="not a usable paintlight catalog|not a paintlight catalog"):
        c = Catalog(tmp_path)
        c.list()
