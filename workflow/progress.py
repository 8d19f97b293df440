"""Progress for ``workflow run``: the pipeline reports ``(stage, done, total)``; these draw it.

The stage functions and the kernel know nothing of terminals: the pipeline
calls a plain callback, and the command picks how to show it: a rich bar per stage on a terminal,
one log line per step otherwise, nothing with ``--silent``. Progress goes to standard error so
standard output carries only the summary (and ``--json``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

#: The callback the pipeline and the evaluation call: ``progress(stage, done, total)``.
ProgressCallback = Callable[[str, int, int], None]


def no_progress(stage: str, done: int, total: int) -> None:
    """The :data:`ProgressCallback` that reports nothing (the default of library calls)."""


class NullProgress:
    """Reports nothing (``--silent``)."""

    def __call__(self, stage: str, done: int, total: int) -> None:
        pass

    def note(self, text: str) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class LogProgress:
    """Plain log lines for pipes and CI logs: a line when a stage starts, then about every 10% or
    ``every`` seconds, and one when it ends, with the rate and the time left."""

    def __init__(self, stream=None, every: float = 5.0):
        self.stream = stream or sys.stderr
        self.every = every
        self._start: dict[str, float] = {}
        self._last: dict[str, tuple[float, int]] = {}

    def _write(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def note(self, text: str) -> None:
        self._write(text)

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if stage not in self._start:
            self._start[stage] = now
            self._last[stage] = (now, 0)
            self._write(f"{stage}: 0/{total}")
            if done == 0:
                return
        last_t, last_done = self._last[stage]
        step = max(1, total // 10)
        if done < total and done - last_done < step and now - last_t < self.every:
            return
        self._last[stage] = (now, done)
        elapsed = now - self._start[stage]
        rate = done / elapsed if elapsed > 0 else float("inf")
        if done >= total:
            self._write(f"{stage}: {done}/{total} done in {elapsed:.1f} s ({rate:.1f}/s)")
        else:
            eta = (total - done) / rate if rate > 0 else float("inf")
            self._write(f"{stage}: {done}/{total} ({rate:.1f}/s, about {eta:.0f} s left)")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class RichProgress:
    """A rich progress bar per stage (done / total, rate, time left), on standard error."""

    def __init__(self, console=None):
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TaskProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.console = console or Console(stderr=True)
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=self.console,
            transient=False,
        )
        self._tasks: dict[str, int] = {}
        self._start: dict[str, float] = {}

    def note(self, text: str) -> None:
        self._progress.console.print(text, markup=False, highlight=False)

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if stage not in self._tasks:
            self._tasks[stage] = self._progress.add_task(stage, total=total, rate="")
            self._start[stage] = now
        elapsed = now - self._start[stage]
        rate = f"{done / elapsed:.1f} tiles/s" if elapsed > 0 and done else ""
        self._progress.update(self._tasks[stage], completed=done, total=total, rate=rate)

    def __enter__(self):
        self._progress.start()
        return self

    def __exit__(self, *exc):
        self._progress.stop()
        return False


def make_progress(silent: bool = False, stream=None):
    """The reporter ``workflow run`` uses: none, rich on a terminal, log lines otherwise."""
    if silent:
        return NullProgress()
    stream = stream or sys.stderr
    if getattr(stream, "isatty", lambda: False)():
        return RichProgress()
    return LogProgress(stream)
