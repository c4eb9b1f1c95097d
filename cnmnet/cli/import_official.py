"""``cnmnet import-official CKPT -o OUT.pt``: check a release checkpoint and convert it to ours."""

from __future__ import annotations

from pathlib import Path

import click

from cnmnet.official import CheckpointError, import_official_checkpoint, load_checkpoint
from cnmprep.cli.options import CONTEXT_SETTINGS, overwrite

__all__ = ["command"]


@click.command("import-official", context_settings=CONTEXT_SETTINGS)
@click.argument("checkpoint", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="Checkpoint file to write (our layout, see cnmnet/official.py).")
@overwrite
@click.option("--trust-pickle", is_flag=True,
              help="Unpickle arbitrary objects in CHECKPOINT (only for files you trust; default reads tensors only).")
def command(checkpoint: str, output: str, overwrite: bool, trust_pickle: bool) -> None:
    """Check every key and shape of the release's CHECKPOINT against the model and write OUTPUT.

    Accepts the release's dict (depth_network_state_dict / depth_refine_network_state_dict), a dict with a
    single state_dict (DepthNet alone) or a plain state_dict, keys possibly prefixed by ``module.``.
    Prints one line per mismatch and exits 1 when anything does not match; writes nothing then.
    """
    out = Path(output)
    if out.exists() and not overwrite:
        try:
            _, ckpt = load_checkpoint(out)
        except CheckpointError as exc:
            raise click.ClickException(f"{exc}; not overwriting it without --overwrite") from exc
        click.echo(f"{out}: already imported ({', '.join(ckpt['components'])}); use --overwrite to redo it")
        return
    try:
        report = import_official_checkpoint(checkpoint, out, trust_pickle=trust_pickle)
    except CheckpointError as exc:
        raise click.ClickException(str(exc)) from exc
    if not report.components:
        raise click.ClickException(f"{checkpoint}: holds neither DepthNet nor RefineNet weights")
    for line in report.problems:
        click.echo(line, err=True)
    if not report.ok:
        raise click.ClickException(f"{checkpoint}: {len(report.problems)} mismatches with the model; "
                                   "nothing written")
    click.echo(f"{out}: wrote {', '.join(report.components)} from {checkpoint}")
