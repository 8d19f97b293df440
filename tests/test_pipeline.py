"""``workflow run``: tiles, the serial oracle, Dask (local, faulty, existing cluster), resume, progress.

Every test makes its own home in ``tmp_path``; captures are tiny synthetic ones (``paintlight.synth``)
written straight into capture stores (``bench.pipeline.store_from_synth``), with tile 32 on sizes
that 32 does not divide, so every run has ragged edge tiles.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.pipeline import store_from_synth
from catalog.api import Catalog
from catalog.store import storage_dtype
from paintlight import metrics
from paintlight.render import relight
from paintlight.synth import make_dome, make_oil
from workflow.cli import main as workflow_main
from workflow.executors import DaskExecutor, SerialExecutor
from workflow.pipeline import run_home
from workflow.plan import Settings
from workflow.progress import LogProgress, NullProgress
from workflow.tiles import TreeAccumulator, reduction_tree, tile_grid

BIN = Path(sys.executable).parent
TILE = 32
SETTINGS = Settings(model="paper", components=4)


# ------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def oil():
    return make_oil(100, 70, seed=3)


@pytest.fixture(scope="module")
def dome():
    return make_dome(45, 38, seed=4)


def make_home(path: Path, *caps) -> Path:
    for cap in caps:
        store_from_synth(path, cap, TILE)
    return path


def load(home: Path, asset_id: str = "oil", version=None):
    with Catalog(home) as cat:
        return cat.load_asset(asset_id, version), cat.get(asset_id, version)


def assert_same_asset(a, b, atol=1e-6):
    """Two assets equal: every parameter map, the basis, the mean, and the coefficient planes."""
    assert a.model == b.model and a.shape == b.shape
    assert set(a.params) == set(b.params)
    for k in a.params:
        np.testing.assert_allclose(a.params[k].astype(np.float64), b.params[k].astype(np.float64), atol=atol,
                                   err_msg=k)
    np.testing.assert_allclose(a.residual_mean, b.residual_mean, atol=atol)
    assert a.n_components == b.n_components
    if a.n_components:
        np.testing.assert_allclose(a.residual_basis, b.residual_basis, atol=atol)
        np.testing.assert_allclose(a.coefficient_array(), b.coefficient_array(), atol=atol)


@pytest.fixture(scope="module")
def serial_reference(tmp_path_factory, oil, dome):
    """The serial oracle: oil + dome fitted in this process, no Dask."""
    home = make_home(tmp_path_factory.mktemp("serial-home"), oil, dome)
    results = run_home(home, SETTINGS, SerialExecutor(), NullProgress())
    return home, results


# ------------------------------------------------------------------------------------------ tiles


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 200), st.integers(1, 200), st.integers(3, 64))
def test_tile_grid_covers_every_pixel_once(h, w, t):
    cover = np.zeros((h, w), np.int32)
    tiles = tile_grid(h, w, t)
    for tile in tiles:
        assert 1 <= tile.shape[0] <= t and 1 <= tile.shape[1] <= t
        cover[tile.slices] += 1
    assert (cover == 1).all()
    assert len(tiles) == -(-h // t) * -(-w // t)
    assert [x.index for x in tiles] == list(range(len(tiles)))
    # only the last row and column of tiles are cut short: tile i is chunk (row, col) of a T grid
    assert all(x.r0 == x.row * t and x.c0 == x.col * t for x in tiles)


@given(st.integers(1, 200))
def test_reduction_tree_merges_every_part_exactly_once(n):
    slots = [frozenset([i]) for i in range(n)]
    for level in reduction_tree(n):
        used = [i for pair in level for i in pair]
        assert len(used) == len(set(used))  # a level's merges are independent (parallel)
        for a, b in level:
            assert not slots[a] & slots[b]
            slots[a] = slots[a] | slots[b]
    assert slots[0] == frozenset(range(n))


@given(st.integers(1, 300))
def test_streaming_accumulator_builds_the_same_tree(n):
    """The serial executor's online merge adds the same numbers in the same order as the Dask tree."""
    slots = [str(i) for i in range(n)]
    for level in reduction_tree(n):
        for a, b in level:
            slots[a] = f"({slots[a]}+{slots[b]})"
    acc = TreeAccumulator(lambda a, b: f"({a}+{b})")
    for i in range(n):
        acc.push(str(i))
        assert len(acc._stack) <= n.bit_length()  # bounded memory
    assert acc.result() == slots[0]


def _bracket(a: str, b: str) -> str:
    return f"({a}+{b})"


def _tagged(tag: str, item: int) -> str:
    return f"{tag}{item}"


@given(st.integers(1, 300), st.sampled_from([1, 2, 4, 8, 16]))
def test_batches_merged_in_their_tree_give_the_items_tree(n, size):
    """A task of an aligned batch merges in the items' own tree (the Dask run's batching)."""
    from workflow.executors import run_batch

    items = list(range(n))
    whole = SerialExecutor().map_reduce("x", _tagged, ("t",), items, _bracket, lambda *_: None)
    batches = [run_batch(_tagged, ("t",), items[i : i + size], _bracket) for i in range(0, n, size)]
    acc = TreeAccumulator(_bracket)
    for b in batches:
        acc.push(b)
    assert acc.result() == whole


@given(st.integers(1, 400), st.integers(1, 4), st.sampled_from([1, 2, 8]))
def test_batches_shrink_at_the_end_and_merge_in_the_items_tree(n, workers, largest):
    """Tasks of aligned blocks, merged by merge_schedule, give the serial oracle's exact tree."""
    from workflow.executors import batch_size, batches, merge_schedule, run_batch

    blocks = batches(n, workers, largest)
    assert blocks[0][0] == 0 and blocks[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(blocks, blocks[1:], strict=False))
    lengths = [stop - start for start, stop in blocks]
    # powers of two, each starting at a multiple of its length, never longer than the one before
    assert all(start % length == 0 and length & (length - 1) == 0
               for (start, _), length in zip(blocks, lengths, strict=True))
    assert lengths == sorted(lengths, reverse=True) and lengths[0] == batch_size(n, workers, largest)
    # a block longer than one item leaves at least two of its length a worker from its start
    for (start, _), length in zip(blocks, lengths, strict=True):
        assert length == 1 or n - start >= 2 * length * workers
    items = list(range(n))
    whole = SerialExecutor().map_reduce("x", _tagged, ("t",), items, _bracket, lambda *_: None)
    slots = {start: run_batch(_tagged, ("t",), items[start:stop], _bracket) for start, stop in blocks}
    for level in merge_schedule(n, blocks):
        assert len({i for pair in level for i in pair}) == 2 * len(level)  # independent merges
        for a, b in level:
            slots[a] = _bracket(slots[a], slots.pop(b))
    assert list(slots) == [0] and slots[0] == whole


def test_a_stage_of_266_tiles_on_two_workers_ends_in_one_tile_tasks():
    from workflow.executors import batches

    lengths = [stop - start for start, stop in batches(266, 2)]
    assert lengths == [8] * 30 + [4] * 3 + [2] * 4 + [1] * 6


def test_batch_size_leaves_eight_tasks_a_worker():
    from workflow.executors import batch_size

    assert [batch_size(n, 2) for n in (1, 31, 32, 63, 64, 127, 128, 10_000)] == [1, 1, 2, 2, 4, 4, 8, 8]
    assert batch_size(70, 2) == 4 and batch_size(70, 1) == 8 and batch_size(70, 64) == 1
    assert batch_size(10_000, 2, largest=1) == 1 and batch_size(10_000, 2, largest=2) == 2


@pytest.mark.slow
def test_dask_batches_merge_in_the_serial_order():
    """On a real cluster, tasks of several items reduce to the serial executor's exact result."""
    from distributed import Client, LocalCluster

    items = list(range(77))
    seen = []
    whole = SerialExecutor().map_reduce("x", _tagged, ("t",), items, _bracket, lambda *_: None)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        got = DaskExecutor(client).map_reduce("x", _tagged, ("t",), items, _bracket,
                                              lambda stage, done, total: seen.append(done), max_batch=8)
        single = []
        one_each = DaskExecutor(client).map_reduce("x", _tagged, ("t",), items, _bracket,
                                                   lambda stage, done, total: single.append(done))
    assert got == whole == one_each
    # progress per batch: 8 of 8 items, then 4, 4, 2, 1, 1, 1 (batches)
    assert seen[0] == 0 and seen[-1] == 77 and len(seen) == 1 + 14
    assert single == list(range(78))  # max_batch 1 (the default): a task per item


# ------------------------------------------------------------------------------------------ the serial oracle


def test_serial_run_publishes_an_asset_that_reproduces_the_capture(serial_reference, oil):
    home, results = serial_reference
    assert [r.id for r in results] == ["dome", "oil"]
    assert all(r.status == "published" and r.version == 1 for r in results)
    r = next(r for r in results if r.id == "oil")
    assert r.tiles == 12 and r.tiles_fitted == 12 and r.components == 4
    asset, rec = load(home)
    assert asset.shape == (70, 100) and asset.n_components == 4
    assert rec.capture_revision and rec.settings["components"] == 4
    assert rec.provenance["inputs"] and rec.provenance["executor"] == "serial"

    # the recorded fit RMS is the stored asset's error at the captured lights (the sample is the
    # whole image at this size): render every captured light from the asset and measure it
    obs = np.moveaxis(oil.images, 0, 2)  # (H, W, K, 3) linear
    from paintlight.color import decode, encode, to_uint8

    obs8 = decode(to_uint8(encode(obs, "srgb")) / 255.0, "srgb")  # what the 8-bit store holds
    pred = np.stack([relight(asset, oil.lights[k]) for k in range(oil.n_lights)], axis=2)
    rms = metrics.rms_grey(pred, obs8, "srgb")
    assert rec.metrics.fit_rms == pytest.approx(rms, abs=0.02)
    assert rms < 3.0  # a fitted painting, not noise
    # the residual components help: model-only RMS is larger
    assert rec.metrics.extra["model_rms"] > rec.metrics.fit_rms

    # parameters are where they belong (a tile written to the wrong place would be far off):
    # diffuse colour against the ground truth, on pixels without shadow or saturation
    clean = ~(oil.truth["shadowed"].any(axis=0) | oil.truth["saturated"].any(axis=(0, 3)))
    err = np.abs(asset.params["kd"] - oil.truth["kd"])[clean]
    assert np.median(err) < 0.02


@pytest.mark.slow
def test_dask_local_cluster_equals_serial(serial_reference, oil, dome, tmp_path):
    from distributed import Client, LocalCluster

    home = make_home(tmp_path / "home", oil, dome)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        results = run_home(home, SETTINGS, DaskExecutor(client), NullProgress())
    assert [r.status for r in results] == ["published", "published"]
    for cid in ("oil", "dome"):
        a, ra = load(home, cid)
        b, rb = load(serial_reference[0], cid)
        assert_same_asset(a, b)
        assert ra.metrics.fit_rms == pytest.approx(rb.metrics.fit_rms, abs=1e-6)
        assert ra.provenance["executor"] == "dask" and ra.provenance["workers"] == 2


@pytest.mark.slow
def test_worker_killed_mid_run_still_gives_the_clean_asset(serial_reference, oil, tmp_path):
    from distributed import Client, LocalCluster

    home = make_home(tmp_path / "home", oil)
    killed = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        pids = sorted(client.run(os.getpid).values())

        def progress(stage, done, total):
            if stage.endswith("fit") and done == 2 and not killed:
                os.kill(pids[0], signal.SIGKILL)
                killed.append((done, total))

        results = run_home(home, SETTINGS, DaskExecutor(client), progress)
    assert killed and killed[0][0] < killed[0][1]  # killed while tiles were left
    with pytest.raises(ProcessLookupError):
        os.kill(pids[0], 0)
    assert results[0].status == "published"
    a, ra = load(home)
    b, rb = load(serial_reference[0])
    assert_same_asset(a, b)
    with Catalog(home) as cat:
        assert cat.versions("oil") == [1]


def _slow_item(seconds, item):
    time.sleep(seconds)
    return [item]


def _concat(a, b):
    return a + b


@pytest.mark.slow
def test_cancel_stops_a_running_stage_at_once_and_leaves_the_executor_usable():
    from concurrent.futures import CancelledError, ThreadPoolExecutor

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        ex = DaskExecutor(client).prioritized(-1)
        started = []

        def progress(stage, done, total):
            started.append(done)

        with ThreadPoolExecutor(1) as pool:
            # 16 items of 0.5 s on one worker: 8 s if nothing stops it
            running = pool.submit(ex.map_reduce, "slow", _slow_item, (0.5,), list(range(16)), _concat,
                                  progress)
            while not started or started[-1] < 1:
                time.sleep(0.02)
            t0 = time.perf_counter()
            ex.cancel()
            with pytest.raises(CancelledError):
                running.result(timeout=30)
            assert time.perf_counter() - t0 < 2.0
        assert started[-1] < 16
        # the executor (and the cluster) still run the next stage, whole and in order
        assert ex.map_reduce("quick", _slow_item, (0.0,), list(range(5)), _concat, progress) == list(range(5))


@pytest.mark.slow
def test_on_a_cluster_the_next_captures_fit_stage_runs_before_this_one_is_published(serial_reference, oil,
                                                                                      dome, tmp_path):
    """``run_home`` begins the next capture before it finishes this one: its fit tiles fill the gaps."""
    from distributed import Client, LocalCluster

    home = make_home(tmp_path / "home", oil, dome)
    events = []

    def progress(stage, done, total):
        events.append((time.perf_counter(), stage, done))

    def note(text):
        events.append((time.perf_counter(), text, None))

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        t0 = time.perf_counter()
        results = run_home(home, SETTINGS, DaskExecutor(client), progress, note=note)
        wall = time.perf_counter() - t0
    published = {text.split(":")[0]: t for t, text, done in events if done is None and "published" in text}
    assert list(published) == ["dome", "oil"]  # in the captures' order
    oil_tiles = [t for t, stage, done in events if stage == "oil: fit" and done]
    # oil's fit stage had finished tiles before dome (the first capture) was published
    assert oil_tiles and oil_tiles[0] < published["dome"]
    # the captures' seconds do not count the overlap twice: they add up to at most the run's time
    assert sum(r.seconds for r in results) <= wall
    assert all(r.seconds > 0 for r in results)
    for cid in ("oil", "dome"):  # and the assets are the serial oracle's
        assert_same_asset(load(home, cid)[0], load(serial_reference[0], cid)[0])


@pytest.mark.slow
def test_a_failure_finishing_one_capture_cancels_the_next_one_and_a_rerun_publishes_both(
        serial_reference, oil, dome, tmp_path):
    """The next capture's fit stage, begun early, is cancelled (not waited for) when this one fails."""
    from distributed import Client, LocalCluster

    from workflow.pipeline import find_captures
    from workflow.plan import make_plan
    from workflow.workarea import RunLock

    home = make_home(tmp_path / "home", oil, dome)
    stages = []

    def on_stage(name):
        stages.append(name)
        if name == "publish":
            raise RuntimeError("disk gone while publishing")

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        with pytest.raises(RuntimeError, match="disk gone"):
            run_home(home, SETTINGS, DaskExecutor(client), NullProgress(), on_stage=on_stage)
        # both fit stages had begun (the second before the first was finished); nothing was published
        assert stages[:2] == ["fit", "fit"] and stages.count("publish") == 1
    with Catalog(home) as cat:
        assert cat.versions("dome") == [] and cat.versions("oil") == []
    for cap in find_captures(home):  # no lock is left held
        lock = RunLock(Path(make_plan(cap, SETTINGS, home).job.work_url) / "lock")
        assert lock.acquire()
        lock.release()
    results = run_home(home, SETTINGS, SerialExecutor(), NullProgress())
    assert [r.status for r in results] == ["published", "published"]
    for cid in ("oil", "dome"):
        assert_same_asset(load(home, cid)[0], load(serial_reference[0], cid)[0])


@pytest.mark.slow
def test_an_error_beginning_a_capture_still_publishes_the_one_begun_before(serial_reference, oil, dome,
                                                                           tmp_path, monkeypatch):
    """On a cluster the next capture is begun before this one is finished; if beginning it fails,
    this one is published first, as a run of one capture at a time would have published it."""
    from distributed import Client, LocalCluster

    import workflow.pipeline as pipeline
    from paintlight.errors import InputError

    real = pipeline.make_plan

    def make_plan(cap, *args, **kwargs):
        if cap.id == "oil":
            raise InputError("oil cannot be planned", path=cap.url)
        return real(cap, *args, **kwargs)

    monkeypatch.setattr(pipeline, "make_plan", make_plan)
    home = make_home(tmp_path / "home", oil, dome)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        with pytest.raises(InputError, match="oil cannot be planned"):
            run_home(home, SETTINGS, DaskExecutor(client), NullProgress())
    with Catalog(home) as cat:
        assert cat.versions("dome") == [1] and cat.versions("oil") == []
    assert_same_asset(load(home, "dome")[0], load(serial_reference[0], "dome")[0])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, timeout: float = 30.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listening on port {port}")


@pytest.mark.slow
def test_existing_cluster_from_another_working_directory(serial_reference, oil, tmp_path):
    port = _free_port()
    wd = tmp_path / "workers-cwd"
    client_cwd = tmp_path / "client-cwd"
    wd.mkdir()
    client_cwd.mkdir()
    make_home(client_cwd / "h", oil)
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    procs = []
    try:
        procs.append(subprocess.Popen(
            [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            cwd=wd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        _wait_port(port)
        for _ in range(2):
            procs.append(subprocess.Popen(
                [str(BIN / "dask"), "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--no-dashboard",
                 "--no-nanny", "--host", "127.0.0.1"],
                cwd=wd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        # a relative --home: the command must hand the workers absolute paths
        out = subprocess.run(
            [str(BIN / "workflow"), "run", "--scheduler", f"tcp://127.0.0.1:{port}", "--home", "h",
             "--model", "paper", "--components", "4", "--json"],
            cwd=client_cwd, env=env, capture_output=True, text=True, timeout=240,
        )
        assert out.returncode == 0, out.stderr
        summary = json.loads(out.stdout)
        assert summary["published"] == 1
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    a, ra = load(client_cwd / "h")
    b, _ = load(serial_reference[0])
    assert_same_asset(a, b)
    assert ra.provenance["executor"] == "dask" and ra.provenance["scheduler"] == f"tcp://127.0.0.1:{port}"
    assert not list(wd.iterdir())  # the workers wrote nothing into their own working directory


# ------------------------------------------------------------------------------ incremental, resumable


def run_cli(home: Path, *args) -> dict:
    res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--serial", "--json", *args])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_rerun_does_nothing_and_new_settings_make_a_new_version(oil, tmp_path):
    home = make_home(tmp_path / "home", oil)
    first = run_cli(home, "--components", "2")
    assert first["published"] == 1 and first["captures"][0]["version"] == 1
    res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--serial", "--components", "2"])
    assert res.exit_code == 0
    assert "up to date" in res.stderr and "nothing to fit" in res.stderr
    again = run_cli(home, "--components", "2")
    assert again["published"] == 0 and again["up_to_date"] == 1
    changed = run_cli(home, "--components", "3")
    assert changed["published"] == 1 and changed["captures"][0]["version"] == 2
    with Catalog(home) as cat:
        assert cat.versions("oil") == [1, 2]
        assert cat.get("oil", 2).components == 3
    # back to the first settings: version 1 has them, so nothing is fitted and the run names it
    back = run_cli(home, "--components", "2")
    assert back["published"] == 0 and back["matches_older"] == 1
    assert back["captures"][0]["status"] == "matches older" and back["captures"][0]["version"] == 1
    with Catalog(home) as cat:
        assert cat.versions("oil") == [1, 2]
    # --refit publishes the copy as the latest version
    refit = run_cli(home, "--components", "2", "--refit")
    assert refit["published"] == 1 and refit["captures"][0]["version"] == 3
    assert run_cli(home, "--components", "2")["up_to_date"] == 1
    assert not (home / "work" / "oil").exists()  # the work area is removed after publishing


def test_the_paper_search_is_a_setting_of_the_paper_family_only(dome, tmp_path):
    home = make_home(tmp_path / "home", dome)
    fast = run_cli(home, "--model", "paper", "--components", "2")
    thorough = run_cli(home, "--model", "paper", "--components", "2", "--search", "thorough")
    assert fast["published"] == 1 and thorough["published"] == 1  # another setting: a new version
    assert run_cli(home, "--model", "paper", "--components", "2", "--search", "fast")["matches_older"] == 1
    light = run_cli(home, "--components", "2")
    with Catalog(home) as cat:
        assert cat.get("dome", 1).settings["search"] == "fast"
        assert cat.get("dome", 2).settings["search"] == "thorough"
        assert "search" not in cat.get("dome", light["captures"][0]["version"]).settings
        a, b = cat.load_asset("dome", 1), cat.load_asset("dome", 2)
    # the two searches fit the same pixels to nearly the same normals, not bit for bit
    cos = np.sum(a.params["normal"] * b.params["normal"], axis=-1)
    assert np.median(cos) > 0.9999 and not np.array_equal(a.params["normal"], b.params["normal"])
    res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--serial", "--search", "thorough"])
    assert res.exit_code == 2 and "--search applies to the paper family" in res.output
    with Catalog(home) as cat:
        assert len(cat.versions("dome")) == 3  # the refused run changed nothing


@pytest.mark.slow
def test_kill_9_of_workflow_then_rerun_reuses_tiles_and_publishes_once(tmp_path):
    cap = make_oil(96, 84, seed=5)  # 6 x 6 = 36 tiles of 16 (ragged bottom row)
    home = make_home(tmp_path / "home", cap)
    ref = make_home(tmp_path / "ref", cap)
    args = ["run", "--serial", "--tile", "16", "--model", "paper", "--components", "3", "--silent", "--json"]
    proc = subprocess.Popen([str(BIN / "workflow"), *args, "--home", str(home)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    done_at_kill = 0
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            done_at_kill = len(list(home.glob("work/oil/*/tiles/*.done")))
            if done_at_kill >= 3 or proc.poll() is not None:
                break
            time.sleep(0.005)
        assert proc.poll() is None, "the run finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.communicate()  # reap it and close its pipes
    assert proc.returncode == -signal.SIGKILL
    with Catalog(home) as cat:
        assert cat.ids() == []  # nothing half-published is visible
    markers = len(list(home.glob("work/oil/*/tiles/*.done")))
    assert 3 <= markers < 36

    out = subprocess.run([str(BIN / "workflow"), *args, "--home", str(home)], capture_output=True, text=True,
                         timeout=240)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)["captures"][0]
    assert r["status"] == "published" and r["version"] == 1
    assert r["tiles"] == 36 and r["tiles_reused"] == markers and r["tiles_fitted"] == 36 - markers
    with Catalog(home) as cat:
        assert cat.versions("oil") == [1]
        assert list(cat.staging_dir.iterdir()) == []
    # and the resumed asset is the asset of an uninterrupted run
    out = subprocess.run([str(BIN / "workflow"), *args, "--home", str(ref)], capture_output=True, text=True,
                         timeout=240)
    assert out.returncode == 0, out.stderr
    assert_same_asset(load(home)[0], load(ref)[0])


@pytest.mark.parametrize("model", ["paper", "rbf"])
def test_a_finished_tile_is_read_back_not_fitted_again(tmp_path, dome, model):
    """Stage 1 of either family (``workflow.stages.resumable``): a tile with a marker is reused as stored."""
    from workflow.lightstages import observe_tile
    from workflow.pipeline import find_captures
    from workflow.plan import make_plan, prepare_work
    from workflow.stages import fit_tile

    home = make_home(tmp_path / "home", dome)
    settings = Settings(model=model, components=2)
    plan = make_plan(find_captures(home)[0], settings, home)
    job = plan.job
    prepare_work(Path(job.work_url))
    stage = observe_tile if settings.light_family else fit_tile
    tile = plan.tiles[-1]  # the ragged corner: 6 x 13 pixels
    first = stage(job, tile)
    assert (first.n_fitted, first.n_reused, first.n_pixels) == (1, 0, 6 * 13) and first.tile_seconds > 0
    assert len(list(Path(job.tiles_dir).glob("*.done"))) == 1
    again = stage(job, tile)
    assert (again.n_fitted, again.n_reused, again.n_pixels) == (0, 1, 6 * 13)
    assert again.tile_seconds == first.tile_seconds and again.kernel_seconds == first.kernel_seconds
    for name, v in first.pca.to_arrays().items():
        np.testing.assert_array_equal(again.pca.to_arrays()[name], v)


@pytest.mark.parametrize("model", ["paper", "diffuse"])
@pytest.mark.parametrize("which", ["oil", "dome"])
def test_the_project_stage_computes_the_fit_stages_residual_bit_for_bit(tmp_path, oil, dome, model, which):
    """No residual is stored between the stages: ``tile_residual`` (the project stage) must give
    exactly the residual the fit stage's PCA sums and pixel sample were taken over."""
    from paintlight.residual import PCAState
    from workflow.pipeline import find_captures
    from workflow.plan import make_plan, prepare_work
    from workflow.stages import fit_tile, load_tile_params, tile_residual, tile_unmasked

    home = make_home(tmp_path / "home", oil if which == "oil" else dome)
    settings = Settings(model=model, components=2, sample_size=10**6)
    plan = make_plan(find_captures(home)[0], settings, home)
    job = plan.job
    assert job.sample_stride == 1  # every pixel of a tile is in its sample
    prepare_work(Path(job.work_url))
    K, C = job.capture.n_lights, job.capture.channels
    for tile in (plan.tiles[0], plan.tiles[-1]):  # a whole tile and the ragged corner
        part = fit_tile(job, tile)
        rows, cols = tile.slices
        stored = load_tile_params(job, tile)  # the maps as the asset stores them
        assert {n: (v.shape, v.dtype) for n, v in stored.items()} == {
            n: ((*tile.shape, *shape), storage_dtype(n, job.param_dtypes[n]))
            for n, shape in job.param_shapes.items()}
        X = tile_residual(job, tile, stored)
        assert X.dtype == np.float32 and X.shape == (tile.n_pixels, K * C)
        assert np.abs(X).max() > 1e-3  # a residual, not zeros
        keep = tile_unmasked(job.capture, tile)
        want = PCAState.empty(K * C).update(X if keep is None else X[keep]).to_arrays()
        for name, v in part.pca.to_arrays().items():
            np.testing.assert_array_equal(v, want[name], err_msg=name)
        # and the pixel sample holds the same rows (global index -> row of the tile)
        W = job.capture.width
        local = (part.sample.index // W - rows.start) * tile.shape[1] + part.sample.index % W - cols.start
        assert len(local) == (tile.n_pixels if keep is None else int(keep.sum()))
        np.testing.assert_array_equal(part.sample.arrays["residual"].reshape(-1, K * C), X[local])


def test_plain_progress_lines_and_silent(oil, tmp_path):
    home = make_home(tmp_path / "home", oil)
    res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--serial", "--components", "1"])
    assert res.exit_code == 0, res.output
    err = res.stderr.splitlines()
    assert "oil: fit: 0/12" in err
    assert any(line.startswith("oil: fit: 12/12 done in") for line in err)
    assert any(line.startswith("oil: project: 12/12 done in") for line in err)
    # the summary table on stdout: one row per capture, with the numbers
    rows = [line.split() for line in res.stdout.splitlines()]
    assert rows[0][:2] == ["capture", "status"]
    row = rows[1]
    assert row[0] == "oil" and row[1] == "published" and row[2] == "7,000"
    with Catalog(home) as cat:
        rec = cat.get("oil")
    head = rows[0]
    assert float(row[4].replace(",", "")) == pytest.approx(7000 / rec.metrics.fit_seconds, rel=0.05)
    assert float(row[5]) == pytest.approx(rec.metrics.heldout_rms, abs=0.006)
    assert float(row[6]) == pytest.approx(rec.metrics.fit_rms, abs=0.006)
    assert float(row[7]) == pytest.approx(rec.metrics.bytes_per_pixel, abs=0.06)
    assert row[9] == "1" and head[-2:] == ["tiles", "fitted"]

    res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--serial", "--silent",
                                             "--components", "1"])
    assert res.exit_code == 0, res.output
    assert res.stderr == ""  # not even the "up to date" note
    assert "up to date" in res.stdout


def test_log_progress_reports_rate_and_eta():
    import io

    buf = io.StringIO()
    p = LogProgress(buf, every=1e9)
    for i in range(0, 101):
        p("x: fit", i, 100)
    lines = buf.getvalue().splitlines()
    assert lines[0] == "x: fit: 0/100"
    assert len(lines) == 11  # start, every 10 % up to 90 %, the end
    assert "s left" in lines[1] and lines[-1].startswith("x: fit: 100/100 done in")


def test_bad_usage_exits_2_with_one_line(tmp_path, oil):
    res = CliRunner().invoke(workflow_main, ["run", "--home", str(tmp_path / "empty"), "--serial"])
    assert res.exit_code == 2
    assert "no ingested captures" in res.stderr and "workflow ingest" in res.stderr
    home = make_home(tmp_path / "home", oil)
    res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--components", "2",
                                             "--target-rms", "3"])
    assert res.exit_code == 2 and "--components and --target-rms exclude each other" in res.stderr
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        res = CliRunner().invoke(workflow_main, ["run", "--home", str(home), "--scheduler",
                                                 f"tcp://127.0.0.1:{_free_port()}"])
    assert res.exit_code == 2 and "cannot reach the Dask scheduler" in res.stderr


def test_rich_progress_draws_a_bar_per_stage():
    import io

    from rich.console import Console

    from workflow.progress import RichProgress, make_progress

    buf = io.StringIO()
    with RichProgress(Console(file=buf, force_terminal=True, width=120)) as p:
        for i in range(13):
            p("oil: fit", i, 12)
        for i in range(13):
            p("oil: project", i, 12)
        p.note("oil: published version 1")
    text = buf.getvalue()
    assert "oil: fit" in text and "oil: project" in text and "12/12" in text
    assert "oil: published version 1" in text
    assert isinstance(make_progress(silent=True), NullProgress)
    assert isinstance(make_progress(stream=io.StringIO()), LogProgress)  # not a terminal


# ------------------------------------------------------------------------------ concurrent publishing


def test_two_workflow_runs_publishing_at_once_lose_nothing(oil, dome, tmp_path):
    """Concurrency: real ``workflow run`` processes publish at once while readers query.

    Two runs with the same settings on the same home must publish each capture exactly once (the
    work-area lock plus the re-check under it); two runs with different settings of the same
    capture must both land, as versions 1 and 2. ``catalog list --json`` polled throughout never
    fails and never shows a version whose data cannot be loaded.
    """
    home = make_home(tmp_path / "home", oil, dome)
    Catalog(home).close()  # an empty catalog: `catalog list` on no catalog at all is a usage error
    wf, cat_bin = str(BIN / "workflow"), str(BIN / "catalog")
    base = ["run", "--serial", "--silent", "--json", "--home", str(home), "--model", "diffuse"]
    same = [subprocess.Popen([wf, *base, "--components", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            for _ in range(2)]
    reads, failures = 0, []
    while any(p.poll() is None for p in same):
        r = subprocess.run([cat_bin, "list", "--json", "--home", str(home)], capture_output=True, text=True)
        reads += 1
        if r.returncode != 0:
            failures.append(r.stderr)
            continue
        for row in json.loads(r.stdout):
            with Catalog(home) as cat:
                cat.load_asset(row["id"], row["version"])  # visible means completely written
    outs = [p.communicate() for p in same]
    assert all(p.returncode == 0 for p in same), [o[1] for o in outs]
    assert failures == [] and reads >= 1
    published = [c for o in outs for c in json.loads(o[0])["captures"] if c["status"] == "published"]
    assert sorted(c["id"] for c in published) == ["dome", "oil"]  # each exactly once, by either run
    with Catalog(home) as cat:
        assert cat.versions("oil") == [1] and cat.versions("dome") == [1]

    # different settings at once: both versions land, numbered without gaps
    diff = [subprocess.Popen([wf, *base, "--components", str(k)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE) for k in (2, 3)]
    outs = [p.communicate() for p in diff]
    assert all(p.returncode == 0 for p in diff), [o[1] for o in outs]
    with Catalog(home) as cat:
        assert cat.versions("oil") == [1, 2, 3] and cat.versions("dome") == [1, 2, 3]
        assert sorted(cat.get("oil", v).components for v in (2, 3)) == [2, 3]
        assert cat.integrity_check() == "ok"


@pytest.mark.parametrize("dtype, saturation", [(np.uint8, 255), (np.uint8, 250.5), (np.uint8, 17),
                                               (np.uint16, 65535), (np.uint16, 4095), (np.uint16, 1000.3)])
def test_raw_to_display_values_are_the_division_and_exactly_one_at_the_clip_level(dtype, saturation):
    """The one-pass linear rule agrees with clip(raw / saturation, 0, 1) to one unit in the last place."""
    from workflow.stages import decode_raw

    levels = np.arange(np.iinfo(dtype).max + 1, dtype=dtype)
    values, saturated = decode_raw(levels, saturation, "linear")
    exact = np.clip(levels.astype(np.float64) / saturation, 0.0, 1.0)
    assert values.dtype == np.float32
    np.testing.assert_array_equal(saturated, levels >= saturation)
    assert np.all(values[saturated] == 1.0) and np.all(values[~saturated] < 1.0)
    assert np.max(np.abs(values - exact) / np.spacing(np.float32(1.0))) <= 1.0
    # without the mask, the same values
    again, none = decode_raw(levels, saturation, "linear", mask=False)
    assert none is None and np.array_equal(again, values)


@pytest.mark.parametrize("dtype, saturation", [(np.uint8, 255), (np.uint8, 250.5), (np.uint16, 65535),
                                               (np.uint16, 1000.3)])
def test_srgb_tiles_decode_by_the_table_and_its_mask_whatever_engine(dtype, saturation, monkeypatch):
    """The one-pass table decoding (numba) is the gather and the comparison of numpy, bit for bit."""
    from paintlight import _kernel
    from paintlight.color import decode
    from workflow.stages import decode_raw

    rng = np.random.default_rng(3)
    raw = rng.integers(0, np.iinfo(dtype).max + 1, size=(2048, 11, 3)).astype(dtype)  # numba's size
    raw[0, 0] = np.iinfo(dtype).max
    values, saturated = decode_raw(raw, saturation, "srgb")
    want = decode(np.clip(raw.astype(np.float32) / np.float32(saturation), 0, 1), "srgb").astype(np.float32)
    np.testing.assert_array_equal(saturated, raw >= saturation)
    assert saturated.shape == values.shape == raw.shape and values.dtype == np.float32
    np.testing.assert_allclose(values, want, rtol=0, atol=1e-6)
    # a strided input (a view of a larger tile) is read as its values, not its memory
    strided, strided_sat = decode_raw(raw[:, :, ::-1], saturation, "srgb")
    assert np.array_equal(strided, values[:, :, ::-1]) and np.array_equal(strided_sat, saturated[:, :, ::-1])
    monkeypatch.setattr(_kernel, "NUMBA", None)
    numpy_values, numpy_saturated = decode_raw(raw, saturation, "srgb")
    assert np.array_equal(numpy_values, values) and np.array_equal(numpy_saturated, saturated)
