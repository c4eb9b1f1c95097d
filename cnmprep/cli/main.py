"""Entry point of ``cnmprep``. Exit codes: 0 success, 1 failure, 2 usage error."""

from __future__ import annotations

import click

from cnmprep import __version__
from cnmprep.cli.lazy import LazyGroup
from cnmprep.cli.options import CONTEXT_SETTINGS
from cnmprep.runtime import tune_allocator

__all__ = ["cli", "COMMANDS"]

COMMANDS = {
    "synth": "cnmprep.cli.synth:command",
    "convert": "cnmprep.cli.convert:command",
    "verify": "cnmprep.cli.verify:command",
    "info": "cnmprep.cli.info:command",
    "build-cnm": "cnmprep.cli.build_cnm:command",
    "make-windows": "cnmprep.cli.make_windows:command",
    "export": "cnmprep.cli.export:command",
    "qa": "cnmprep.cli.qa:command",
    "fuse": "cnmprep.cli.fuse:command",
}


@click.group(cls=LazyGroup, lazy_commands=COMMANDS, context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, prog_name="cnmprep")
def cli() -> None:
    """Prepare CNMNet training data: synthetic scenes, dataset conversion to HDF5 shards, Combined Normal
    Map ground truth, frame windows and visual QA."""
    tune_allocator()  # before any subcommand: see cnmprep.runtime


if __name__ == "__main__":
    cli()
