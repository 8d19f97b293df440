"""The ``workflow`` command: synth, ingest, calibrate, run, evaluate, verify."""

from __future__ import annotations

import click

from catalog.cliutil import LazyGroup, run_then_leave


@click.group(
    cls=LazyGroup,
    lazy={
        "synth": ("workflow.cmd_synth:synth", "Write a sample collection with known ground truth."),
        "ingest": ("workflow.cmd_ingest:ingest", "Validate every capture and tile it into zarr."),
        "calibrate": (
            "workflow.cmd_calibrate:calibrate",
            "Light directions from a reflective sphere in the frame.",
        ),
        "run": ("workflow.cmd_run:run", "Fit every ingested capture that changed and publish assets."),
        "evaluate": ("workflow.cmd_evaluate:evaluate", "Held-out accuracy, speed, stress sweeps, charts."),
        "verify": ("workflow.cmd_verify:verify", "Check every chunk of every ingested capture store."),
    },
)
@click.version_option(package_name="paintlight")
def main():
    """paintlight pipeline: make, ingest and fit multi-light captures of paintings."""


def entry() -> None:
    """The ``workflow`` console script: :func:`catalog.cliutil.run_then_leave` of :func:`main`."""
    run_then_leave(main)


if __name__ == "__main__":
    entry()
