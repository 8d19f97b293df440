"""The glibc allocator thresholds of paintlight's processes (a no-op with another C library).

Fresh pages are what costs on a shared virtual machine: the system time of one and the same
ingest, with the same page faults, varied from 0.2 s to 6.7 s. Keeping tile-sized temporaries on
the heap, reused from one tile to the next, makes fewer of them.
"""

from __future__ import annotations

#: glibc's allocator settings for the local workers. distributed starts workers with
#: MALLOC_TRIM_THRESHOLD_=65536, which also fixes the mmap threshold at 128 kB: every tile-sized
#: temporary is then a fresh mapping whose pages fault in again, tile after tile (time in the
#: kernel, zeroing pages, for every array of every tile). Here temporaries below 1 GB come from
#: the heap, which keeps up to 1 GB of freed memory for the next tile; the peak is that of one
#: tile's work either way. One arena: a worker's tasks run in a thread of its own, and a thread
#: arena's heaps are at most 64 MB, so its larger temporaries (the paper fit's float32 residual
#: and stack, 34 MB each at 43 lights, more with more lights) were mappings again. A variable
#: already set in this process's environment (by the user) takes precedence, as distributed's
#: own ones do.
WORKER_MALLOC = {"MALLOC_MMAP_THRESHOLD_": str(1 << 30), "MALLOC_TRIM_THRESHOLD_": str(1 << 30),
                 "MALLOC_ARENA_MAX": "1"}

#: the thresholds alone, for the command's own process: ``workflow ingest`` decodes images in
#: several threads, each better in an arena of its own
PROCESS_MALLOC = {k: v for k, v in WORKER_MALLOC.items() if k != "MALLOC_ARENA_MAX"}


def tune_allocator(settings: dict[str, str] = PROCESS_MALLOC) -> bool:
    """Give this process the workers' allocator thresholds (``mallopt``; glibc only, else a no-op).

    For the commands that hold tile-sized temporaries: ``workflow run`` merges, validates and
    (``--serial``) runs the stages in its own process, whose tens-of-MB temporaries page-faulted
    in afresh on every allocation (for example 0.15 s of a 0.16 s error sum over the pixel
    sample); ``workflow ingest`` cuts, checksums and writes a tile stack at a time. A threshold the
    user set in the environment is left alone. Returns whether the thresholds were set.
    """
    import ctypes
    import os

    # glibc's M_MMAP_THRESHOLD and M_TRIM_THRESHOLD
    options = {"MALLOC_MMAP_THRESHOLD_": -3, "MALLOC_TRIM_THRESHOLD_": -1}
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    done = True
    for name, value in settings.items():
        if name in options and name not in os.environ:
            done &= bool(mallopt(options[name], int(value)))
    return done
