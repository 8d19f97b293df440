"""The ``catalog`` command: list, show, history, diff, query, tag, render, export, publish, serve, verify."""

from __future__ import annotations

import click

from catalog.cliutil import LazyGroup, run_then_leave


@click.group(
    cls=LazyGroup,
    lazy={
        "list": ("catalog.commands:list_cmd", "List assets (latest version of each)."),
        "show": ("catalog.commands:show", "Show one asset version: metadata, settings, metrics, provenance."),
        "history": ("catalog.commands:history", "List every version of an asset."),
        "diff": ("catalog.commands:diff", "Settings and metric changes between two versions."),
        "query": ("catalog.commands:query", "Filter assets on metadata and metrics."),
        "tag": ("catalog.commands:tag", "Name a version."),
        "render": ("catalog.commands:render", "Relight an asset at any light and write PNG or EXR."),
        "export": ("catalog.commands:export", "Export parameter maps (exr, png) or a PTM file."),
        "publish": ("catalog.web_commands:publish", "Write a static web viewer bundle for an asset."),
        "serve": ("catalog.web_commands:serve", "Serve the published bundles on 127.0.0.1."),
        "verify": ("catalog.verify:verify", "Check every chunk of every version and the database."),
    },
)
@click.version_option(package_name="paintlight")
def main():
    """paintlight catalog: query, render and export published relightable assets."""


def entry() -> None:
    """The ``catalog`` console script: :func:`catalog.cliutil.run_then_leave` of :func:`main`."""
    run_then_leave(main)


if __name__ == "__main__":
    entry()
