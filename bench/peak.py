"""Run one ``catalog`` or ``workflow`` command in this process; record its wall time and peak RSS.

Usage: ``python -m bench.peak OUT.json catalog render ID --light 0,0,1 -o x.png``

The peak is the kernel's high-water mark of this process's resident memory (``VmHWM`` in
``/proc/self/status``), so each command is measured in a fresh interpreter, with nothing else in
it. Not ``ru_maxrss``: Linux carries that over from the parent across ``exec`` (a child started by
``posix_spawn`` shares its parent's memory until then), so a child of a large process reports at
least its parent's peak. Writes ``{"seconds", "peak_rss_mb", "exit_status", "argv"}`` to OUT.json.
"""

from __future__ import annotations

import importlib
import json
import resource
import sys
import time
from pathlib import Path

TOOLS = {"catalog": "catalog.cli", "workflow": "workflow.cli"}


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MiB (``VmHWM``; ``ru_maxrss`` off Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) < 2 or argv[1] not in TOOLS:
        print(__doc__, file=sys.stderr)
        return 2
    out, tool, args = Path(argv[0]), argv[1], argv[2:]
    cli = importlib.import_module(TOOLS[tool]).main
    t0 = time.perf_counter()
    try:
        cli.main(args, prog_name=tool, standalone_mode=False)
        status = 0
    except SystemExit as exc:
        status = exc.code if isinstance(exc.code, int) else 1
    seconds = time.perf_counter() - t0
    out.write_text(json.dumps({"seconds": seconds, "peak_rss_mb": peak_rss_mb(), "exit_status": status,
                               "argv": [tool, *args]}))
    return status


if __name__ == "__main__":
    raise SystemExit(main())
