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
import json, os
from workflow.cmd_run import make_executor

def env():
    return {k: os.environ.get(k) for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_",
                                           "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS")}

if __name__ == "__main__":
    with make_executor(False, 2, None) as executor:
        print(json.dumps({"workers": executor.n_workers, "envs": list(executor.client.run(env).values())}))
"""


@pytest.mark.slow
def test_local_workers_start_with_the_allocator_settings_and_one_thread(tmp_path):
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, str(script)], env=clean, capture_output=True, text=True,
                         timeout=120, check=True).stdout
    got = json.loads(out.splitlines()[-1])
    assert got["workers"] == 2 and len(got["envs"]) == 2
    for env in got["envs"]:
        # set before the worker process started (glibc reads them only then), not distributed's 65536
        assert env["MALLOC_MMAP_THRESHOLD_"] == WORKER_MALLOC["MALLOC_MMAP_THRESHOLD_"] == str(32 << 20)
        assert env["MALLOC_TRIM_THRESHOLD_"] == WORKER_MALLOC["MALLOC_TRIM_THRESHOLD_"] == str(128 << 20)
        assert env["NUMBA_NUM_THREADS"] == "1" and env["OPENBLAS_NUM_THREADS"] == "1"
