"""What both command-line tools share: the home folder option, lazy subcommands, error translation.

Library code raises ``paintlight.errors.PaintlightError``; only here does it become one line on
standard error and exit status 2. Anything else is an internal failure: exit status 1.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

import click

from paintlight.errors import PaintlightError

DEFAULT_HOME = "./paintlight-data"


def resolve_home(home: str | None) -> Path:
    """``--home``, else ``$PAINTLIGHT_HOME``, else ``./paintlight-data``."""
    return Path(home or os.environ.get("PAINTLIGHT_HOME") or DEFAULT_HOME)


home_option = click.option(
    "--home",
    "home",
    default=None,
    metavar="DIR",
    help="paintlight home (default $PAINTLIGHT_HOME or ./paintlight-data).",
)

version_option = click.option(
    "--version", "version", default=None, metavar="V", help="Version number, vN, latest, or tag."
)


def exit_now(status: int) -> None:
    """Flush the standard streams and end the process with ``status`` (``os._exit``: no teardown)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or broken: nothing more can reach it
            pass
    os._exit(status)


def run_then_leave(group: click.Group) -> None:
    """Run ``group``'s command line (the console script), then end the process without teardown.

    Every exit handler still runs (logging's flush, distributed's closing of a cluster left open),
    then the standard streams are flushed and the process ends with the command's exit status
    through ``os._exit``: the interpreter's own teardown (clearing every loaded module's objects,
    numpy, dask, distributed and zarr among them) took 0.26-0.32 s after a `workflow run` had
    finished. Nothing is left to it: files are written and closed (or fsynced) before a command
    returns, the catalog's connection is closed, and a process ended at any point is no worse off
    than one killed there, which every command survives. Tests drive ``group`` itself.
    """
    import atexit

    status = [1]  # an exception that escapes click ends the process with 1, as Python's own exit would
    atexit.register(lambda: exit_now(status[0]))  # registered first: runs after every other exit handler
    try:
        group()  # click's standalone mode: ends with SystemExit, the command's status
    except SystemExit as exc:
        code = exc.code
        status[0] = 0 if code is None else code if isinstance(code, int) else 1
        raise


class LazyGroup(click.Group):
    """A click group whose subcommands are imported only when invoked (``--help`` stays instant).

    ``lazy`` maps a command name to ``("module:attribute", "one-line help")``; the help line is
    what ``--help`` lists, so listing the commands imports none of them.
    """

    def __init__(self, *args, lazy: dict[str, tuple[str, str]] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.lazy = dict(lazy or {})

    def format_commands(self, ctx, formatter):
        rows = [(name, self.lazy[name][1]) for name in sorted(self.lazy)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(self.lazy))

    def get_command(self, ctx, name):
        if name in self.lazy:
            module, attr = self.lazy[name][0].split(":")
            return getattr(importlib.import_module(module), attr)
        return super().get_command(ctx, name)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except PaintlightError as exc:
            click.echo(f"error: {exc.one_line()}", err=True)
            sys.exit(2)
