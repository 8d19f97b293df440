"""The local cluster ``workflow run --workers N`` starts: its workers' environment."""

from __future__ import annotations

import os

import pytest

from workflow.cmd_run import WORKER_MALLOC, make_executor


def _worker_env():
    return {k: os.environ.get(k) for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_",
                                           "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS")}


@pytest.mark.slow
def test_local_workers_start_with_the_allocator_settings_and_one_thread():
    with make_executor(False, 2, None) as executor:
        envs = list(executor.client.run(_worker_env).values())
        assert executor.n_workers == 2
    assert len(envs) == 2
    for env in envs:
        # set before the worker process started (glibc reads them only then), not distributed's 65536
        assert env["MALLOC_MMAP_THRESHOLD_"] == WORKER_MALLOC["MALLOC_MMAP_THRESHOLD_"] == str(32 << 20)
        assert env["MALLOC_TRIM_THRESHOLD_"] == WORKER_MALLOC["MALLOC_TRIM_THRESHOLD_"] == str(128 << 20)
        assert env["NUMBA_NUM_THREADS"] == "1" and env["OPENBLAS_NUM_THREADS"] == "1"
