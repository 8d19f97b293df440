"""Catalog behaviour: versions, tags, incremental lookups, queries, hostile input, crash safety."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from catalog import db
from catalog.api import Catalog, check_id, check_tag, settings_hash
from catalog.query import compile_where
from paintlight.errors import CatalogError
from tests.catalog_support import REPO, make_asset, record


@pytest.fixture()
def cat(tmp_path):
    c = Catalog(tmp_path)
    yield c
    c.close()


def test_versions_count_up_and_old_ones_stay_readable(cat):
    for seed in range(3):
        assert (
            cat.write_asset("oil", make_asset(seed=seed), record(seed=seed, fit_rms=5.0 - seed)) == seed + 1
        )
    assert cat.write_asset("tempera", make_asset(seed=9), record(seed=9)) == 1
    assert cat.versions("oil") == [1, 2, 3]
    for seed in range(3):
        back = cat.load_asset("oil", seed + 1)
        np.testing.assert_array_equal(back.params["lobe"], make_asset(seed=seed).params["lobe"])
    assert [r.metrics.fit_rms for r in cat.history("oil")] == [5.0, 4.0, 3.0]
    assert [(r.id, r.version) for r in cat.list()] == [("oil", 3), ("tempera", 1)]
    assert cat.resolve_version("oil", None) == cat.resolve_version("oil", "latest") == 3
    assert (
        cat.resolve_version("oil", "v2")
        == cat.resolve_version("oil", "2")
        == cat.resolve_version("oil", 2)
        == 2
    )
    rec = cat.get("oil", 2)
    assert rec.inputs == {"img01.png": f"{1:064x}"} and rec.capture_revision == "rev1"
    assert rec.provenance["package_version"] == "0.1.0"
    assert rec.settings_hash == settings_hash(rec.settings)
    # created timestamps sort in publication order
    created = [r.created for r in cat.history("oil")]
    assert created == sorted(created) and created[0].endswith("Z")


def test_find_version_for_incremental_runs(cat):
    rec = record(seed=1)
    h = settings_hash(rec["settings"])
    assert cat.find_version("oil", "rev1", h) is None
    cat.write_asset("oil", make_asset(seed=1), rec)
    assert cat.find_version("oil", "rev1", h) == 1
    assert cat.find_version("oil", "rev2", h) is None  # inputs changed: refit
    assert cat.find_version("oil", "rev1", settings_hash({"model": "ptm"})) is None  # settings changed
    cat.write_asset("oil", make_asset(seed=2), record(seed=1, capture_revision=None))
    assert cat.find_version("oil", None, h) == 2


def test_tags(cat):
    for seed in range(3):
        cat.write_asset("oil", make_asset(seed=seed), record(seed=seed))
    assert cat.tag("oil", "v1", "spring") == 1
    assert cat.tag("oil", 1, "spring") == 1  # same version: no-op
    with pytest.raises(CatalogError, match="already names version 1"):
        cat.tag("oil", 3, "spring")
    assert cat.resolve_version("oil", "spring") == 1
    np.testing.assert_array_equal(
        cat.load_asset("oil", "spring").params["lobe"], make_asset(seed=0).params["lobe"]
    )
    assert cat.tag("oil", 3, "spring", force=True) == 3
    assert cat.get("oil", "spring").tags == ("spring",)
    with pytest.raises(CatalogError, match="no version or tag 'autumn'.*tags: spring"):
        cat.resolve_version("oil", "autumn")
    with pytest.raises(CatalogError, match="no version 7 \\(versions 1-3\\)"):
        cat.resolve_version("oil", "v7")
    with pytest.raises(CatalogError, match="no asset 'nope'.*assets: oil"):
        cat.resolve_version("nope", None)


@pytest.mark.parametrize(
    "bad",
    [
        "../evil",
        "a/b",
        "/abs",
        "a\x00b",
        ".hidden",
        "",
        "x" * 129,
        "..",
        "oil'; DROP TABLE asset_versions; --",
        "a b",
        "a\\b",
        None,
        3,
    ],
)
def test_hostile_asset_ids_are_rejected(tmp_path, bad):
    cat = Catalog(tmp_path / "home")
    with pytest.raises(CatalogError, match="invalid asset id"):
        check_id(bad)
    with pytest.raises(CatalogError, match="invalid asset id"):
        cat.write_asset(bad, make_asset(), record())
    with pytest.raises(CatalogError, match="invalid asset id"):
        cat.load_asset(bad)
    # nothing was written anywhere, inside the home or beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home"]
    assert list((tmp_path / "home" / "assets" / ".staging").iterdir()) == []
    assert sorted(p.name for p in (tmp_path / "home" / "assets").iterdir()) == [".staging"]


@pytest.mark.parametrize(
    "bad", ["../t", "v3", "3", "latest", "V12", "x'; DROP TABLE tags; --", "", "-x", "a/b"]
)
def test_hostile_tag_names_are_rejected(cat, bad):
    cat.write_asset("oil", make_asset(), record())
    with pytest.raises(CatalogError, match="invalid tag name"):
        check_tag(bad)
    with pytest.raises(CatalogError, match="invalid tag name"):
        cat.tag("oil", 1, bad)
    assert cat.conn.execute("SELECT COUNT(*) FROM tags").fetchone()[0] == 0


def test_version_specs_that_look_like_sql_are_plain_values(cat):
    cat.write_asset("oil", make_asset(), record())
    cat.tag("oil", 1, "spring")
    for spec in ("spring' OR '1'='1", "1; DROP TABLE tags", 'x" OR 1=1 --'):
        with pytest.raises(CatalogError, match="has no version or tag"):
            cat.resolve_version("oil", spec)
    assert cat.conn.execute("SELECT COUNT(*) FROM tags").fetchone()[0] == 1
    assert cat.integrity_check() == "ok"


def _collection(cat):
    rows = [
        ("oil", "oil", "Girl", "Vermeer", 1665, 3.2, 0),
        ("tempera", "tempera", "Annunciation", "Martini", 1333, 6.5, 1),
        ("water", "watercolour", "O'Keeffe's \"Iris\"", "O'Keeffe", 1926, 2.1, 2),
    ]
    for asset_id, medium, title, artist, year, fit, seed in rows:
        md = {"title": title, "artist": artist, "year": year, "medium": medium}
        cat.write_asset(asset_id, make_asset(seed=seed, metadata=md), record(seed=seed, fit_rms=fit))
    cat.write_asset("oil", make_asset(seed=7), record(seed=7, fit_rms=2.9))  # oil v2


def test_query_filters_on_metadata_and_metrics(cat):
    _collection(cat)

    def ids(*conds, all_versions=False):
        return [(r.id, r.version) for r in cat.query(conds, all_versions=all_versions)]

    assert ids(("medium", "=", "oil")) == [("oil", 2)]
    assert ids(("medium", "=", "OIL"), ("fit_rms", "<", "4")) == [("oil", 2)]
    assert ids(("fit_rms", "<", "3"), all_versions=True) == [("oil", 2), ("water", 1)]
    assert ids(("fit_rms", ">=", "3.2"), all_versions=True) == [("oil", 1), ("tempera", 1)]
    assert ids(("year", "<", "1700"), ("year", ">", "1400")) == [("oil", 2)]
    assert ids(("medium", "like", "%col%")) == [("water", 1)]
    assert ids(("medium", "!=", "oil")) == [("tempera", 1), ("water", 1)]
    assert ids(("version", "=", "2")) == [("oil", 2)]
    assert ids(("model", "=", "paper"), ("components", "=", "2")) == [
        ("oil", 2),
        ("tempera", 1),
        ("water", 1),
    ]
    assert ids(("bytes_per_pixel", "=", "25")) == [("oil", 2), ("tempera", 1), ("water", 1)]
    assert ids(("heldout_rms", "<", "4")) == [("oil", 2), ("water", 1)]  # fit + 1 in record()
    assert ids(("heldout_rms", "<", "3.5")) == [("water", 1)]
    assert ids(("heldout_ssim", ">", "0")) == ids(("heldout_ssim", "<=", "0")) == []  # not measured
    assert ids(("created", ">", "2000-01-01")) == [("oil", 2), ("tempera", 1), ("water", 1)]
    assert ids(("created", "<", "2000-01-01")) == []
    assert ids(("id", "=", "tempera")) == [("tempera", 1)]
    # quotes in a value are just characters of the value
    assert ids(("title", "=", "O'Keeffe's \"Iris\"")) == [("water", 1)]
    assert ids(("artist", "like", "O'K%")) == [("water", 1)]


@pytest.mark.parametrize(
    "value", ["oil' OR '1'='1", "oil'; DROP TABLE asset_versions; --", "x') OR 1=1 --", "%' OR 1=1 --"]
)
def test_query_injection_attempts_are_values(cat, value):
    _collection(cat)
    assert cat.query([("medium", "=", value)]) == []
    assert cat.query([("title", "like", value)]) == []
    assert len(cat.query([], all_versions=True)) == 4  # every table and row intact
    assert cat.integrity_check() == "ok"


def test_query_whitelist_errors_name_the_problem(cat):
    _collection(cat)
    with pytest.raises(CatalogError, match="unknown field 'p.medium'.*fields: id, title"):
        cat.query([("p.medium", "=", "oil")])
    with pytest.raises(CatalogError, match="unknown field 'medium; DROP TABLE tags'"):
        cat.query([("medium; DROP TABLE tags", "=", "oil")])
    with pytest.raises(
        CatalogError, match="unknown operator '= 1 OR 1=1 --'.*operators: = != < <= > >= like"
    ):
        cat.query([("medium", "= 1 OR 1=1 --", "oil")])
    with pytest.raises(CatalogError, match="'1; DROP TABLE tags' is not a number"):
        cat.query([("fit_rms", "<", "1; DROP TABLE tags")])
    with pytest.raises(CatalogError, match="not a finite number"):
        cat.query([("fit_rms", "<", "nan")])
    with pytest.raises(CatalogError, match="'like' needs a text field"):
        cat.query([("year", "like", "16%")])
    sql, params = compile_where([("medium", "=", "oil' --"), ("fit_rms", "<", "4")])
    assert "oil" not in sql and params == ["oil' --", 4.0]


def test_crash_between_rename_and_commit_leaves_no_visible_version(tmp_path):
    cat = Catalog(tmp_path)
    cat.write_asset("oil", make_asset(seed=1), record(seed=1))
    proc = subprocess.run(
        [sys.executable, "-m", "tests.catalog_support", "crash", str(tmp_path), "2"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 3, proc.stderr
    orphan = tmp_path / "assets" / "oil" / "v2.zarr"
    assert orphan.is_dir()  # the crashed publisher did rename its data into place...
    cat = Catalog(tmp_path)
    assert cat.versions("oil") == [1]  # ...but never committed: not visible
    with pytest.raises(CatalogError, match="no version 2"):
        cat.load_asset("oil", 2)
    assert cat.integrity_check() == "ok"
    # the next publisher takes the number and moves the orphan aside (kept, never served)
    assert cat.write_asset("oil", make_asset(seed=3), record(seed=3)) == 2
    np.testing.assert_array_equal(cat.load_asset("oil", 2).params["lobe"], make_asset(seed=3).params["lobe"])
    kept = list((tmp_path / "assets" / ".orphaned").iterdir())
    assert len(kept) == 1 and kept[0].name.startswith("oil-v2-")
    assert db.integrity_check(cat.conn) == "ok"


def test_a_failed_commit_puts_the_data_back(tmp_path):
    cat = Catalog(tmp_path)
    a = make_asset(seed=1)

    def fail(*_args):
        raise RuntimeError("simulated failure before commit")

    cat._before_commit = fail
    with pytest.raises(RuntimeError, match="simulated"):
        cat.write_asset("oil", a, record())
    assert cat.versions("oil") == [] and not (tmp_path / "assets" / "oil" / "v1.zarr").exists()
    assert list((tmp_path / "assets" / ".staging").iterdir()) == []  # write_asset discarded it
    del cat._before_commit
    assert cat.write_asset("oil", a, record()) == 1


def test_a_tampered_row_path_is_not_followed(tmp_path):
    cat = Catalog(tmp_path / "home")
    cat.write_asset("oil", make_asset(), record())
    # bypass the immutability trigger as an attacker with write access to the file would
    cat.conn.execute("DROP TRIGGER asset_versions_no_update")
    cat.conn.execute("UPDATE asset_versions SET path = '../../outside/v1.zarr'")
    with pytest.raises(CatalogError, match="corrupt catalog row"):
        cat.load_asset("oil")


def test_records_round_trip_through_json(cat):
    import json

    from catalog.records import RECORD_SCHEMA_VERSION, VersionRecord

    cat.write_asset("oil", make_asset(), record(metrics={"fit_rms": 2.5, "fit_seconds": 3.0, "tiles": 4}))
    cat.tag("oil", 1, "first")
    rec = cat.get("oil")
    d = json.loads(json.dumps(rec.to_dict()))
    assert VersionRecord.from_dict(d) == rec
    assert d["schema_version"] == RECORD_SCHEMA_VERSION and d["tags"] == ["first"]
    assert d["metrics"] == {"fit_rms": 2.5, "bytes_per_pixel": 25.0, "fit_seconds": 3.0, "tiles": 4}
    with pytest.raises(AttributeError):
        rec.version = 2  # frozen
