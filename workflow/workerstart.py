"""How ``workflow run``'s local workers start: forked from one server that imported their modules.

distributed starts each worker of a LocalCluster as a new interpreter (multiprocessing's "spawn"),
which imports distributed, zarr and the pipeline's modules afresh: about 0.5 s of a core per
worker, on the run's critical path, and on a 2-core machine beside the other worker's imports and
this process's own. multiprocessing's fork server imports them once, in a process of its own that
:func:`start` launches as the command starts (while this process imports the same modules), and
forks each worker from it with its modules loaded, zarr's among them (0.24 s, which each worker's
first tile used to pay). Six alternating runs of a 1 MP capture, where the start is most of a run,
took 2.99 s against 3.54 s on average on 2 workers, and 3.38 s against 4.12 s on one.

A forked worker inherits the server's environment, which is fixed when the server starts, and
glibc's allocator, OpenBLAS and numba read their variables only as a process starts (the reason
distributed has ``distributed.nanny.pre-spawn-environ``: a nanny sets those in *this* process
just before it spawns). So the server starts with the variables a nanny gives a spawned worker
(:func:`worker_environment`), and a cluster forks its workers from it only while that still holds
(:func:`usable`); otherwise they are spawned, as distributed does by default.
"""

from __future__ import annotations

import atexit
import os
import sys

from workflow.allocator import WORKER_MALLOC

#: one thread per worker for every pool a worker's libraries start: distributed's own
#: ``pre-spawn-environ`` defaults (OpenMP, MKL, OpenBLAS) and numba's (distributed pins only the
#: BLAS pools)
WORKER_THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                  "NUMBA_NUM_THREADS": "1"}

#: the hash seed a nanny gives every worker it spawns when none is configured (so that workers hash
#: strings alike; distributed's ``Nanny.__init__``)
NANNY_HASH_SEED = "6640"

#: set by a nanny in this process, to this process's id, as it starts each worker: distributed's
#: workers then give themselves a title in ``ps`` (``distributed.proctitle``, with setproctitle)
PROCTITLE_PARENT = "__DASK_PARENT_PID"

#: set in the server's environment only: the server's own import of this module registers
#: :func:`_exit_at_once` and removes it, so the workers forked later do not inherit it
_SERVER_FLAG = "PAINTLIGHT_WORKER_SERVER"

#: the environment the server was started with (None: no server started by this process)
_server_env: dict[str, str] | None = None


def worker_environment() -> dict[str, str]:
    """The variables a local worker must have from its start; a value set in this process wins.

    Our allocator thresholds (:data:`workflow.allocator.WORKER_MALLOC`), :data:`WORKER_THREADS`
    and the nanny's hash seed. A variable already in this process's environment (the user's) is
    kept, as distributed keeps it over its configuration. And :data:`PROCTITLE_PARENT`, which a
    nanny sets to this process's id whatever was there.
    """
    env = {**WORKER_THREADS, **WORKER_MALLOC, "PYTHONHASHSEED": NANNY_HASH_SEED}
    return {**{k: os.environ.get(k, v) for k, v in env.items()}, PROCTITLE_PARENT: str(os.getpid())}


def import_path_environment() -> dict[str, str]:
    """Variables that give the fork server (and so the workers) this process's ``sys.path``.

    Python 3.11's fork server is handed the parent's ``sys.path`` and ignores it
    (``multiprocessing.forkserver.main`` takes ``sys_path`` and never uses it): it starts as
    ``python -c``, with the working directory first. Run from inside another checkout, the workers
    imported that checkout's ``paintlight`` while the command ran its own installed one (a
    benchmark comparing two commits this way ran one kernel twice). ``PYTHONSAFEPATH`` keeps the
    working directory out; ``PYTHONPATH`` lists this process's path in its order (the
    interpreter's own entries, appended again after it, are dropped as duplicates by ``site``,
    which still reads the ``.pth`` files of the site-packages folder, editable installs among them).
    """
    # '' is the working directory; other entries verbatim: the server starts in this one, and some
    # are not folders (setuptools' editable installs add a ``__editable__...__path_hook__`` name)
    entries = [p or os.getcwd() for p in sys.path if isinstance(p, str) and os.pathsep not in p]
    return {"PYTHONSAFEPATH": "1", "PYTHONPATH": os.pathsep.join(entries)}


def start(preload: tuple[str, ...]) -> None:
    """Start multiprocessing's fork server now (idempotent), importing ``preload`` once in it.

    Cheap in this process (one process started, no waiting); the server imports while this
    process goes on. Called where a local cluster is about to be started. If the server cannot
    be started (an ``OSError``), nothing is recorded and the cluster spawns its workers.
    """
    global _server_env
    import multiprocessing
    from multiprocessing import forkserver

    if _server_env is not None:
        return
    # threadpoolctl writes KMP_DUPLICATE_LIB_OK into the environment as it is imported, and the run
    # imports it in its main thread while the cluster starts in another: imported after this point,
    # the environments differed when the cluster compared them (`usable`), and whether the workers
    # were forked or spawned depended on which thread got there first. Imported first, the server
    # starts with the variable too. (The only module of the run that changes the environment.)
    import threadpoolctl  # noqa: F401

    extra = {**worker_environment(), **import_path_environment(), _SERVER_FLAG: "1"}
    saved = {k: os.environ.get(k) for k in extra}
    # the server takes this process's environment as it is started: set the workers' variables,
    # start it, put them back (as a nanny sets its pre-spawn variables around a spawn)
    os.environ.update(extra)
    try:
        # this module last: its exit hook then runs before distributed's (atexit runs in reverse)
        multiprocessing.get_context("forkserver").set_forkserver_preload([*preload, __name__])
        forkserver.ensure_running()
    except OSError:
        # no server (no Unix sockets or pipes to spare, say): the workers are spawned
        return
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    _server_env = {**os.environ, **worker_environment()}


def usable(pre_spawn: dict[str, str]) -> bool:
    """Whether workers forked from the server start as a nanny would spawn them now.

    ``pre_spawn``: the variables a nanny would set before spawning (``pre-spawn-environ`` as
    distributed resolves it, under the cluster's configuration). False if no server was started,
    or if this process's environment or those variables differ from what the server started with.
    """
    if _server_env is None:
        return False
    return {**os.environ, **worker_environment(), **pre_spawn} == _server_env


def pre_spawn_environment(config_value: dict) -> dict[str, str]:
    """``distributed.nanny.pre-spawn-environ`` resolved as a nanny resolves it (with its hash seed).

    A variable set in this process wins over the configuration; a ``None`` value unsets it.
    """
    env = {k: os.environ.get(k, str(v)) for k, v in dict(config_value).items() if v is not None}
    if env.get("PYTHONHASHSEED") in (None, "0"):
        env["PYTHONHASHSEED"] = NANNY_HASH_SEED
    return env


def _exit_at_once() -> None:
    # the server has nothing to clean up, and its interpreter's finalisation (distributed, zarr,
    # numpy loaded) held the command's output pipes open 0.14 s after the command had exited
    if os.getpid() == _server_pid:
        from catalog.cliutil import exit_now  # a few milliseconds: click is loaded already

        exit_now(0)


_server_pid = None
if os.environ.pop(_SERVER_FLAG, None) == "1":
    # this interpreter is the fork server (its own forked workers exit with os._exit, never
    # through atexit, and do not see the flag)
    _server_pid = os.getpid()
    atexit.register(_exit_at_once)
