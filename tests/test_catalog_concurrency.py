"""Several real processes publishing and querying one catalog at once lose and corrupt nothing."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from catalog.api import Catalog
from tests.catalog_support import REPO, make_asset

WRITERS = 4
ROUNDS = 5
READERS = 2


def _start(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "tests.catalog_support", *map(str, args)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.slow
def test_concurrent_publishers_and_readers(tmp_path):
    home = tmp_path / "home"  # created by whichever process gets there first: creation races too
    stop = tmp_path / "stop"
    readers = [_start("reader", home, stop, tmp_path / f"r{i}.json") for i in range(READERS)]
    writers = [_start("writer", home, i, ROUNDS, tmp_path / f"w{i}.json") for i in range(WRITERS)]
    t0 = time.time()
    for p in writers:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    elapsed = time.time() - t0
    stop.touch()
    for p in readers:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err

    got = {i: json.loads((tmp_path / f"w{i}.json").read_text()) for i in range(WRITERS)}
    cat = Catalog(home)
    # every publish that returned a number is there, numbers contiguous, none given twice
    shared = sorted(v for i in got for v, _ in got[i]["shared"])
    assert shared == list(range(1, WRITERS * ROUNDS + 1))
    assert cat.versions("shared") == shared
    created = [r.created for r in cat.history("shared")]
    assert created == sorted(created)  # numbers are handed out in time order
    for i in range(WRITERS):
        own = [v for v, _ in got[i][f"own-{i}"]]
        assert own == list(range(1, ROUNDS + 1)) and cat.versions(f"own-{i}") == own
    # each version holds the data and record its publisher wrote, not a neighbour's
    for i in range(WRITERS):
        for v, seed in got[i]["shared"]:
            rec = cat.get("shared", v)
            assert rec.settings["seed"] == seed and rec.metrics.fit_rms == float(seed)
            lobe = cat.load_asset("shared", v).params["lobe"]
            np.testing.assert_array_equal(lobe, make_asset(H=8, W=8, K=4, M=1, seed=seed).params["lobe"])
    assert cat.integrity_check() == "ok"
    assert list((home / "assets" / ".staging").iterdir()) == []
    assert not (home / "assets" / ".orphaned").exists()
    reads = [json.loads((tmp_path / f"r{i}.json").read_text()) for i in range(READERS)]
    # the readers really ran while publishing went on (they fail the test on any error)
    print(f"{WRITERS * ROUNDS * 2} publishes in {elapsed:.1f} s; readers: {reads}")
    assert all(r["iterations"] >= 1 for r in reads) and sum(r["loads"] for r in reads) >= 1, (reads, elapsed)


@pytest.mark.slow
def test_processes_creating_one_catalog_at_once_all_open_it(tmp_path):
    # Switching a new database to WAL is refused at once, without the busy handler, while another
    # connection does the same: before the retry, 26 of 90 such opens failed in a stress run, and
    # this test failed 2 of 3 times.
    for round_ in range(5):
        home = tmp_path / f"home{round_}"
        go = tmp_path / f"go{round_}"
        ready = [tmp_path / f"ready{round_}-{i}" for i in range(6)]
        procs = [_start("open", home, r, go) for r in ready]
        deadline = time.time() + 60
        while not all(r.exists() for r in ready) and time.time() < deadline:
            time.sleep(0.01)
        (tmp_path / "go.tmp").write_text(str(time.time() + 0.3))
        (tmp_path / "go.tmp").rename(go)  # whole, never read half-written
        for p in procs:
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0, err
        cat = Catalog(home)
        assert cat.integrity_check() == "ok" and cat.list() == []
        cat.close()
