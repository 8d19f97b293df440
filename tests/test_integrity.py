"""Damage is never silent: checksummed chunks, the sealed chunk list, ``verify``, refused reads.

Each case damages a real store the way disks and copies do (a flipped byte, a truncated or deleted
chunk file, a deleted version folder, a damaged SQLite file) and checks that the damage is named
(asset, version, array, chunk), that nothing is rendered or published from it, and how it is
repaired.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from bench.pipeline import store_from_synth
from catalog import integrity, store
from catalog.api import Catalog
from catalog.cli import main as catalog_main
from paintlight.synth import make_oil
from tests.catalog_support import make_asset, record
from workflow.cli import main as workflow_main


def cat_cli(home, *args):
    return CliRunner().invoke(catalog_main, [*args, "--home", str(home)])


def wf_cli(home, *args):
    return CliRunner().invoke(workflow_main, [*args, "--home", str(home)])


@pytest.fixture()
def home(tmp_path):
    home = tmp_path / "home"
    with Catalog(home) as cat:
        cat.write_asset("oil", make_asset(H=20, W=30, seed=1), record(), tile=8)
        cat.write_asset("oil", make_asset(H=20, W=30, seed=2), record(), tile=8)
    return home


def chunk(home, version=1, array="params/ks", key="c/1/2/0") -> Path:
    return home / "assets" / "oil" / f"v{version}.zarr" / array / key


def flip_two_bytes(path: Path) -> None:
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0xFF
    b[len(b) // 2 + 1] ^= 0x0F
    path.write_bytes(bytes(b))


def assert_refused(res, *needles):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def verify_json(home, *args):
    res = cat_cli(home, "verify", "--json", *args)
    return res.exit_code, json.loads(res.stdout)


# ---------------------------------------------------------------------------- the stores themselves


def test_every_chunk_is_checksummed_and_listed(home):
    path = home / "assets/oil/v1.zarr"
    meta = json.loads((path / "params/kd/zarr.json").read_text())
    assert [c["name"] for c in meta["codecs"]][-1] == "crc32c"
    manifest = store.read_attrs(path)["integrity"]
    # 20 x 30 in tiles of 8: 3 x 4 chunks per per-pixel map
    assert len(manifest["arrays"]["params/kd"]) == 12
    for key, (size, crc) in manifest["arrays"]["params/kd"].items():
        data = (path / "params/kd" / key).read_bytes()
        assert len(data) == size and integrity.crc32c(data[:-4]) == crc
    code, rep = verify_json(home)
    assert code == 0 and rep["ok"] and rep["database"]["ok"]
    assert [(v["version"], v["status"]) for v in rep["versions"]] == [(1, "ok"), (2, "ok")]
    assert rep["summary"]["chunks"] == sum(len(c) for c in manifest["arrays"].values()) * 2
    res = cat_cli(home, "verify", "--progress")
    assert res.exit_code == 0 and "(100%)" in res.stderr and "2 version(s), 0 damaged" in res.stdout


def test_window_reads_refuse_only_the_damaged_chunk(home):
    flip_two_bytes(chunk(home))  # rows 8-15, cols 16-23 of ks
    with Catalog(home) as cat:
        reader = cat.open_version("oil", 1)
        ks = reader.array("params/ks")
        assert ks[0:8, 0:16].shape == (8, 16, 3)  # chunks (0, 0) and (0, 1): whole
        with pytest.raises(integrity.DamagedError, match=r"asset oil v1: array params/ks chunk \(1, 2, 0\)"):
            ks[8:10, 20:22]
        assert cat.damage("oil", 1)["detail"].startswith("array params/ks chunk (1, 2, 0): checksum")
        assert cat.damage("oil", 2) is None


# ---------------------------------------------------------------------------- damaged asset versions


def test_flipped_bytes_refuse_render_and_are_reported(home, tmp_path):
    flip_two_bytes(chunk(home))
    out = tmp_path / "out.png"
    res = cat_cli(home, "render", "oil", "--light", "0,0,1", "--version", "1", "-o", str(out))
    assert_refused(
        res, "asset oil v1", "array params/ks chunk (1, 2, 0)", "checksum mismatch", "workflow run"
    )
    assert not out.exists()
    # the other version is whole and still renders
    assert cat_cli(home, "render", "oil", "--light", "0,0,1", "-o", str(out)).exit_code == 0
    code, rep = verify_json(home)
    assert code == 1 and not rep["ok"]
    (v1,) = [v for v in rep["versions"] if v["version"] == 1]
    assert v1["status"] == "damaged"
    assert [(p["array"], p["chunk"], p["kind"]) for p in v1["problems"]] == [
        ("params/ks", [1, 2, 0], "checksum")
    ]
    show = cat_cli(home, "show", "oil", "--version", "1")
    assert "DAMAGED" in show.stdout and "params/ks chunk (1, 2, 0)" in show.stdout
    shown = json.loads(cat_cli(home, "show", "oil", "--version", "1", "--json").stdout)
    assert "params/ks chunk (1, 2, 0)" in shown["damaged"]["detail"]
    assert json.loads(cat_cli(home, "show", "oil", "--json").stdout)["damaged"] is None


def test_truncated_chunk_refuses_export(home, tmp_path):
    f = chunk(home, array="params/normal", key="c/0/1/0")
    size = f.stat().st_size
    f.write_bytes(f.read_bytes()[: size // 2])
    out = tmp_path / "maps.exr"
    res = cat_cli(home, "export", "oil", "--version", "1", "--format", "exr", "-o", str(out))
    assert_refused(
        res, "asset oil v1", "array params/normal chunk (0, 1, 0)", f"truncated ({size // 2} of {size}"
    )
    assert not out.exists()
    code, rep = verify_json(home, "oil", "--version", "1")
    assert code == 1 and [v["version"] for v in rep["versions"]] == [1]
    assert rep["versions"][0]["problems"][0]["kind"] == "truncated"


def test_publish_refuses_a_damaged_version(home, tmp_path):
    flip_two_bytes(chunk(home, array="params/kd", key="c/0/0/0"))
    out = tmp_path / "bundle"
    res = cat_cli(home, "publish", "oil", "--version", "1", "-o", str(out))
    assert_refused(res, "asset oil v1", "array params/kd chunk (0, 0, 0)")
    assert not out.exists()


def test_deleted_chunk_is_missing_not_filled_with_zeros(home, tmp_path):
    chunk(home, array="coeffs", key="c/2/3/0").unlink()
    out = tmp_path / "out.png"
    res = cat_cli(home, "render", "oil", "--light", "0,0,1", "--version", "1", "-o", str(out))
    assert_refused(res, "asset oil v1", "array coeffs chunk (2, 3, 0)", "missing")
    assert not out.exists()
    res = cat_cli(home, "verify", "oil")
    assert res.exit_code == 1
    assert "DAMAGED oil v1: array coeffs chunk (2, 3, 0): the chunk file is missing" in res.stdout
    assert "oil v2: ok" in res.stdout


def test_deleted_version_folder_and_unregistered_folder(home, tmp_path):
    shutil.rmtree(home / "assets/oil/v1.zarr")
    shutil.copytree(home / "assets/oil/v2.zarr", home / "assets/oil/v7.zarr")
    out = tmp_path / "out.png"
    res = cat_cli(home, "render", "oil", "--light", "0,0,1", "--version", "1", "-o", str(out))
    assert_refused(res, "v1.zarr", "missing")
    assert not out.exists()
    code, rep = verify_json(home)
    assert code == 1
    assert [(v["version"], v["status"]) for v in rep["versions"]] == [(1, "missing"), (2, "ok")]
    assert rep["unregistered"] == ["assets/oil/v7.zarr"]
    assert "DAMAGED" in cat_cli(home, "show", "oil", "--version", "1").stdout


def test_edited_metadata_breaks_the_content_hash(home, tmp_path):
    zj = home / "assets/oil/v1.zarr/zarr.json"
    doc = json.loads(zj.read_text())
    doc["attributes"]["colorspace"] = "linear"  # a plausible-looking but unpublished change
    zj.write_text(json.dumps(doc))
    out = tmp_path / "out.png"
    res = cat_cli(home, "render", "oil", "--light", "0,0,1", "--version", "1", "-o", str(out))
    assert_refused(res, "asset oil v1", "content hash")
    assert not out.exists()
    code, rep = verify_json(home)
    assert code == 1 and [p["kind"] for p in rep["versions"][0]["problems"]] == ["content_hash"]


def test_damaged_sqlite_file(home, tmp_path):
    db_path = home / "catalog.sqlite"
    with Catalog(home) as cat:
        cat.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    data = bytearray(db_path.read_bytes())
    page = 4096
    assert len(data) >= 3 * page
    data[page + 16 : 2 * page] = bytes(range(256)) * ((page - 16) // 256) + bytes((page - 16) % 256)
    db_path.write_bytes(bytes(data))
    out = tmp_path / "out.png"
    res = cat_cli(home, "render", "oil", "--light", "0,0,1", "-o", str(out))
    assert res.exit_code == 2 and not out.exists()
    assert "catalog.sqlite" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    code, rep = verify_json(home)
    assert code == 1 and not rep["database"]["ok"]
    assert rep["database"]["detail"] != "ok"
    # the chunks are still checked on their own
    assert {v["status"] for v in rep["versions"]} == {"ok"}


def test_store_without_checksums_still_reads_and_verify_says_so(tmp_path, monkeypatch):
    home = tmp_path / "home"
    with monkeypatch.context() as m:
        m.setattr(integrity, "with_checksum", lambda compressors=None: compressors or "auto")
        m.setattr(integrity, "build_manifest", lambda root: None)
        with Catalog(home) as cat:
            cat.write_asset("oil", make_asset(H=12, W=10, seed=3), record(), tile=8)
    meta = json.loads((home / "assets/oil/v1.zarr/params/kd/zarr.json").read_text())
    assert "crc32c" not in [c["name"] for c in meta["codecs"]]
    with Catalog(home) as cat:
        got = cat.load_asset("oil")
    np.testing.assert_array_equal(got.params["lobe"], make_asset(H=12, W=10, seed=3).params["lobe"])
    res = cat_cli(home, "verify")
    assert res.exit_code == 0, res.output
    assert "oil v1: no checksums" in res.stdout and "1 without checksums" in res.stdout


# ---------------------------------------------------------------------------- capture stores


@pytest.fixture()
def captured(tmp_path):
    home = tmp_path / "home"
    store_from_synth(home, make_oil(40, 30, seed=5), 16)
    return home


def test_damaged_capture_is_not_fitted_and_reingest_repairs_it(tmp_path):
    from workflow.cmd_synth import synth

    coll = tmp_path / "coll"
    assert CliRunner().invoke(synth, [str(coll), "--size", "40", "30"]).exit_code == 0
    home = tmp_path / "home"
    res = wf_cli(home, "ingest", str(coll), "--tile", "16")
    assert res.exit_code == 0, res.output
    chunk_file = home / "captures/oil.zarr/images/c/1/2/0/0"
    flip_two_bytes(chunk_file)
    res = wf_cli(home, "verify", "--json")
    rep = json.loads(res.stdout)
    assert res.exit_code == 1 and not rep["ok"]
    (oil,) = [c for c in rep["captures"] if c["id"] == "oil"]
    assert [(p["array"], p["chunk"], p["kind"]) for p in oil["problems"]] == [
        ("images", [1, 2, 0, 0], "checksum")
    ]
    assert {c["status"] for c in rep["captures"] if c["id"] != "oil"} == {"ok"}
    res = wf_cli(home, "run", "--serial", "--model", "diffuse", "--components", "0", "--silent")
    assert_refused(res, "capture oil", "array images chunk (1, 2, 0, 0)", "re-ingest")
    with Catalog(home) as cat:
        assert "oil" not in cat.ids()
    # re-ingesting the unchanged collection finds the damage and rewrites the store
    res = wf_cli(home, "ingest", str(coll), "--tile", "16")
    assert res.exit_code == 0 and "oil: rewritten (1 damaged chunk(s)" in res.stdout
    assert wf_cli(home, "verify", "oil").exit_code == 0
    assert "unchanged" in wf_cli(home, "ingest", str(coll), "--tile", "16").stdout


def test_deleted_and_truncated_capture_chunks(captured):
    chunk_dir = captured / "captures/oil.zarr/images/c"
    (chunk_dir / "0/1/0/0").unlink()
    f = chunk_dir / "1/0/0/0"
    f.write_bytes(f.read_bytes()[:-7])
    res = wf_cli(captured, "verify")
    assert res.exit_code == 1
    assert "DAMAGED capture oil: array images chunk (0, 1, 0, 0): the chunk file is missing" in res.stdout
    assert "array images chunk (1, 0, 0, 0): the chunk file is truncated" in res.stdout
    from workflow.capture import capture_store_path, open_capture

    cap = open_capture(capture_store_path(captured, "oil"))
    assert cap.read_tile(slice(0, 16), slice(0, 16)).shape[:2] == (16, 16)
    with pytest.raises(
        integrity.DamagedCaptureError, match=r"chunk \(0, 1, 0, 0\): the chunk file is missing"
    ):
        cap.read_tile(slice(0, 16), slice(16, 32))


def test_workflow_run_republishes_a_damaged_version(captured):
    args = ("run", "--serial", "--model", "diffuse", "--components", "1", "--silent", "--json")
    first = json.loads(wf_cli(captured, *args).stdout)
    assert first["published"] == 1
    assert json.loads(wf_cli(captured, *args).stdout)["published"] == 0  # up to date
    v1 = captured / "assets/oil/v1.zarr"
    key = next(iter(store.read_attrs(v1)["integrity"]["arrays"]["params/kd"]))
    (v1 / "params/kd" / key).unlink()
    again = json.loads(wf_cli(captured, *args).stdout)
    assert again["published"] == 1 and again["captures"][0]["version"] == 2
    with Catalog(captured) as cat:
        assert cat.damage("oil", 1) is not None and cat.damage("oil", 2) is None
        assert cat.load_asset("oil").params["kd"].shape == (30, 40, 3)
    # versions stay immutable: v1 is still there, still damaged, still refused
    assert cat_cli(captured, "verify", "oil", "--version", "1").exit_code == 1
    assert cat_cli(captured, "verify", "oil", "--version", "2").exit_code == 0
