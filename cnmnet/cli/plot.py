"""``cnmnet plot RUN... -o curves.png``: the learning curves of several training runs overlaid."""

from __future__ import annotations

import click

from cnmnet.plots import plot_runs
from cnmprep.cli.options import CONTEXT_SETTINGS
from cnmprep.errors import CnmprepError

__all__ = ["command"]


@click.command("plot", context_settings=CONTEXT_SETTINGS)
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="PNG to write (replaced if it exists).")
@click.option("--label", "labels", multiple=True, help="Legend label per run, in order (default: folder names).")
@click.option("--title", default="", help="Figure title.")
def command(runs: tuple[str, ...], output: str, labels: tuple[str, ...], title: str) -> None:
    """Training loss, its depth term, validation abs.rel and validation normal angle against steps, one colour
    per RUN (a `cnmnet train` folder with log.jsonl)."""
    if labels and len(labels) != len(runs):
        raise click.UsageError(f"{len(labels)} --label for {len(runs)} runs: give one per run or none")
    try:
        path = plot_runs(list(runs), output, labels=list(labels) or None, title=title)
    except CnmprepError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"wrote {path}")
