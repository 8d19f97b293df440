"""The local cluster ``workflow run --workers N`` starts: its workers' environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from workflow.cmd_run import WORKER_MALLOC

# run as `workflow run` runs: in a process of its own (distributed writes its workers' pre-spawn
# variables into the environment of the process that starts them, and a variable already there
# takes precedence over the configuration, so a cluster started earlier in this process would decide)
PROBE = """
import json, os, sys
from workflow.cmd_run import WORKER_PRELOAD, early_local_cluster, make_executor

def env(dask_worker):
    got = {k: os.environ.get(k) for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_",
                                          "MALLOC_ARENA_MAX", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    import psutil

    return {**got, "preloaded": all(m in sys.modules for m in WORKER_PRELOAD),
            "profiler": "profile" in dask_worker.periodic_callbacks, "tick": dask_worker._tick_interval,
            "parent": " ".join(psutil.Process(os.getppid()).cmdline()),
            "hash_seed": os.environ.get("PYTHONHASHSEED"), "zarr_loaded": "zarr" in sys.modules}


def refaults():
    # page faults of eight 80 MB temporaries in a task (the worker's own thread)
    import resource
    import numpy as np

    faults = []
    for _ in range(8):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        np.ones(10 << 20).sum()
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    return faults

if __name__ == "__main__":
    # started in its thread, as `workflow run --workers N` does, then used
    with early_local_cluster(2) as early, make_executor(False, 2, None, early) as executor:
        cluster = early.result()[0]
        polls = [w.memory_manager.memory_monitor_interval for w in cluster.workers.values()]
        print(json.dumps({"workers": executor.n_workers, "envs": list(executor.client.run(env).values()),
                          "nanny_polls": polls, "scheduler_tick": cluster.scheduler._tick_interval,
                          "faults": executor.client.submit(refaults, pure=False).result()}))
"""


@pytest.mark.slow
def test_local_workers_start_with_the_allocator_settings_one_thread_and_relaxed_monitoring(tmp_path):
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, str(script)], env=clean, capture_output=True, text=True,
                         timeout=120, check=True).stdout
    got = json.loads(out.splitlines()[-1])
    assert got["workers"] == 2 and len(got["envs"]) == 2
    for env in got["envs"]:
        # set before the worker process started (glibc reads them only then), not distributed's 65536
        assert env["MALLOC_MMAP_THRESHOLD_"] == WORKER_MALLOC["MALLOC_MMAP_THRESHOLD_"] == str(1 << 30)
        assert env["MALLOC_TRIM_THRESHOLD_"] == WORKER_MALLOC["MALLOC_TRIM_THRESHOLD_"] == str(1 << 30)
        assert env["MALLOC_ARENA_MAX"] == WORKER_MALLOC["MALLOC_ARENA_MAX"] == "1"
        assert env["NUMBA_NUM_THREADS"] == "1" and env["OPENBLAS_NUM_THREADS"] == "1"
        # the pipeline's modules were imported as the worker started, not by its first tile, and
        # once for both: the worker was forked from the fork server (workflow.workerstart), zarr loaded
        assert env["preloaded"] is True and env["zarr_loaded"] is True
        assert "multiprocessing.forkserver" in env["parent"], env["parent"]
        assert env["hash_seed"] == "6640"  # as a nanny gives the workers it spawns
        # distributed's monitoring relaxed (RELAXED_MONITORING): no 10 ms stack sampler, a 200 ms tick
        assert env["profiler"] is False and env["tick"] == 0.2
    assert got["nanny_polls"] == [1.0, 1.0] and got["scheduler_tick"] == 0.2
    # a temporary larger than a thread arena's heap is reused by the next one, not mapped afresh
    # (as a mapping, each 80 MB faults in again: 40 huge pages or 20,480 small ones, and all seven
    # re-allocations fault). The worker's other threads share the one arena: a buffer one of them
    # takes and keeps where the freed block was moves the next temporary once (seen once in CI:
    # 554 faults for the second, none after), so most, not all, of the re-allocations must reuse.
    reused = [n < 20 for n in got["faults"][1:]]
    assert sum(reused) >= 5, got["faults"]


@pytest.mark.slow
def test_workers_given_and_nothing_ingested_is_one_clear_error(tmp_path):
    """The cluster `--workers` starts early is closed again when the run stops at bad input."""
    home = tmp_path / "home"
    home.mkdir()
    r = subprocess.run([sys.executable, "-m", "workflow.cli", "run", "--workers", "1", "--home", str(home)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no ingested captures" in lines[0], r.stderr


def test_this_process_gets_the_workers_allocator_thresholds():
    """`workflow run` sets the workers' glibc thresholds in its own process too (mallopt)."""
    from workflow.cmd_run import tune_allocator

    assert tune_allocator() is True


# the fork server started, then this process's environment changed before the cluster starts: a
# forked worker would not see the change, so the workers are spawned from this process
CHANGED = """
import json, os
from workflow import workerstart
from workflow.cmd_run import FORK_SERVER_PRELOAD, early_local_cluster, make_executor

def seen():
    return {"parent": os.getppid(), "added": os.environ.get("PAINTLIGHT_PROBE_ADDED")}

if __name__ == "__main__":
    workerstart.start(FORK_SERVER_PRELOAD)
    os.environ["PAINTLIGHT_PROBE_ADDED"] = "after the server"
    with early_local_cluster(1) as early, make_executor(False, 1, None, early) as executor:
        print(json.dumps({"me": os.getpid(), "workers": list(executor.client.run(seen).values())}))
"""


@pytest.mark.slow
def test_workers_are_spawned_when_the_environment_changed_after_the_fork_server_started(tmp_path):
    script = tmp_path / "changed.py"
    script.write_text(CHANGED)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    got = json.loads(out.splitlines()[-1])
    assert got["workers"] == [{"parent": got["me"], "added": "after the server"}]


# the whole command, in a process that has imported nothing else: it starts the fork server, then
# imports what it runs with in its main thread while the cluster starts in another
WHOLE_RUN = """
import json, sys
from workflow import cmd_run, workerstart
from workflow.cli import main

chosen = []
start_method = cmd_run._start_method
cmd_run._start_method = lambda: chosen.append(start_method()) or chosen[-1]

if __name__ == "__main__":
    main(["run", "--home", sys.argv[1], "--workers", "1", "--silent", "--json"], standalone_mode=False)
    import dask
    with dask.config.set(cmd_run.local_cluster_config()):
        pre = workerstart.pre_spawn_environment(dask.config.get("distributed.nanny.pre-spawn-environ"))
    print(json.dumps({"chosen": chosen, "usable_after": workerstart.usable(pre)}))
"""


@pytest.mark.slow
def test_nothing_workflow_run_imports_changes_the_environment_its_workers_are_forked_with(tmp_path):
    """Nothing the command does after starting the fork server changes the environment it compares.

    threadpoolctl, imported by the run's main thread, set a variable: whether the workers were then
    forked or spawned depended on whether that import came before the cluster thread's comparison.
    ``usable_after`` is the comparison once the command is done, with everything it imports loaded.
    """
    from bench.pipeline import store_from_synth
    from paintlight.synth import make_dome

    home = tmp_path / "home"
    store_from_synth(home, make_dome(45, 38, seed=4), 32)
    script = tmp_path / "whole_run.py"
    script.write_text(WHOLE_RUN)
    out = subprocess.run([sys.executable, str(script), str(home)], capture_output=True, text=True,
                         timeout=180, check=True).stdout
    got = json.loads(out.splitlines()[-1])
    forked = {"distributed.worker.multiprocessing-method": "forkserver"}
    assert got == {"chosen": [forked], "usable_after": True}


# the workers report where they imported paintlight from; run from a folder holding another one
WHERE = """
import json, sys
import paintlight
from workflow.cmd_run import early_local_cluster, make_executor

def where():
    import paintlight
    return paintlight.__file__

if __name__ == "__main__":
    with early_local_cluster(1) as early, make_executor(False, 1, None, early) as executor:
        print(json.dumps({"command": paintlight.__file__,
                          "workers": list(executor.client.run(where).values())}))
"""


@pytest.mark.slow
def test_workers_import_the_commands_code_not_the_working_directorys(tmp_path):
    """Run from inside another checkout, the workers still import the command's ``paintlight``.

    Python 3.11's fork server ignores the ``sys.path`` it is handed and puts the working directory
    first: the workers imported the checkout the command was run from, the command its installed one.
    """
    other = tmp_path / "other-checkout"
    (other / "paintlight").mkdir(parents=True)
    (other / "paintlight" / "__init__.py").write_text("")
    script = tmp_path / "where.py"
    script.write_text(WHERE)
    out = subprocess.run([sys.executable, str(script)], cwd=other, capture_output=True, text=True,
                         timeout=120, check=True).stdout
    got = json.loads(out.splitlines()[-1])
    assert got["command"].endswith(os.path.join("paintlight", "__init__.py"))
    assert not got["command"].startswith(str(other))
    assert got["workers"] == [got["command"]]


def test_only_the_fork_server_exits_at_once():
    """The exit hook is the server's alone: another process importing the module keeps its exit status."""
    code = "import sys, workflow.workerstart; print('printed'); sys.exit(3)"
    plain = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert (plain.returncode, plain.stdout) == (3, "printed\n")
    env = {**os.environ, "PAINTLIGHT_WORKER_SERVER": "1"}
    server = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    # as the server: it leaves at once through os._exit(0), its output flushed first
    assert (server.returncode, server.stdout) == (0, "printed\n")


def test_a_fork_server_that_cannot_start_leaves_workers_spawned_and_the_environment_as_it_was(monkeypatch):
    import multiprocessing.forkserver

    from workflow import workerstart

    def refuse():
        raise OSError("no sockets to spare")

    monkeypatch.setattr(workerstart, "_server_env", None)  # as in a command that has started none
    monkeypatch.setattr(multiprocessing.forkserver, "ensure_running", refuse)
    import threadpoolctl  # noqa: F401  (its import, the first thing start does, sets a variable)

    before = dict(os.environ)
    workerstart.start(("zarr",))
    assert workerstart._server_env is None and not workerstart.usable({})
    assert dict(os.environ) == before
