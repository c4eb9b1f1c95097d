"""Entry point of ``cnmnet``. Exit codes: 0 success, 1 failure, 2 usage error."""

from __future__ import annotations

import click

from cnmnet import __version__
from cnmprep.cli.lazy import LazyGroup
from cnmprep.cli.options import CONTEXT_SETTINGS
from cnmprep.runtime import tune_allocator

__all__ = ["cli", "COMMANDS"]

COMMANDS = {
    "import-official": "cnmnet.cli.import_official:command",
    "train": "cnmnet.cli.train:command",
    "evaluate": "cnmnet.cli.evaluate:command",
    "infer": "cnmnet.cli.infer:command",
    "fuse": "cnmnet.cli.fuse:command",
    "plot": "cnmnet.cli.plot:command",
}


@click.group(cls=LazyGroup, lazy_commands=COMMANDS, context_settings=CONTEXT_SETTINGS)
@click.version_option(__version__, prog_name="cnmnet")
def cli() -> None:
    """Train, evaluate and run CNMNet from cnmprep shards and windows."""
    tune_allocator()  # before any subcommand: see cnmprep.runtime


if __name__ == "__main__":
    cli()
