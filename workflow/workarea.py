"""The run's work area, ``$PAINTLIGHT_HOME/work/<id>/<run-key>/``: lock, ``run.json``, cleanup.

A lock file (``flock``, released by the kernel when a process dies, even by ``kill -9``) keeps two
runs out of one work area. ``run.json`` records the staging versions a run created, so that those of
a dead run are discarded; :func:`clean_dead_runs` removes the work areas nobody holds.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import uuid
from pathlib import Path

#: work-area subfolder of ``$PAINTLIGHT_HOME``
WORK_DIR = "work"


def atomic_write(path: str, data: bytes) -> None:
    # temporary name + rename: a reader (or a resumed run) sees the whole file or none of it. No
    # fsync: this protects against the death of a process (kill -9, a lost worker), where the page
    # cache survives; the zarr chunks it vouches for are not fsynced either.
    tmp = f"{path}.{uuid.uuid4().hex[:8]}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


class RunLock:
    """An exclusive, non-blocking ``flock`` on ``<work>/lock``; the kernel drops it when the holder dies."""

    def __init__(self, path: Path):
        self.path = path
        self._fd: int | None = None

    def acquire(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return False
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _is_locked(path: Path) -> bool:
    lock = RunLock(path)
    if lock.acquire():
        lock.release()
        return False
    return True


def read_run_json(work: Path) -> dict:
    try:
        return json.loads((work / "run.json").read_text())
    except (OSError, ValueError):
        return {}


def write_run_json(work: Path, data: dict) -> None:
    atomic_write(str(work / "run.json"), json.dumps(data, indent=1).encode())


def discard_stagings(catalog, paths) -> None:
    from catalog.store import discard

    root = catalog.staging_dir.resolve()
    for p in paths:
        p = Path(p)
        # only our own unpublished folders under the catalog's staging root
        if p.exists() and p.resolve().parent == root:
            discard(p)


def clean_dead_runs(home: Path, capture_id: str, keep: str, catalog) -> list[str]:
    """Remove work areas of this capture's other, dead runs (and their staging folders).

    A run is dead when nobody holds its lock. Returns the run keys removed.
    """
    base = home / WORK_DIR / capture_id
    removed = []
    if not base.is_dir():
        return removed
    for d in sorted(base.iterdir()):
        if d.name == keep or not d.is_dir() or _is_locked(d / "lock"):
            continue
        discard_stagings(catalog, read_run_json(d).get("stagings", []))
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d.name)
    return removed
