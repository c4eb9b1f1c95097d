"""``cnmnet infer --checkpoint CKPT --windows W.jsonl -o PRED.h5``: refined depth and occlusion per window."""

from __future__ import annotations

from pathlib import Path

import click

from cnmnet.infer import infer
from cnmprep.cli.options import CONTEXT_SETTINGS, overwrite, parse_size
from cnmprep.errors import CnmprepError
from cnmprep.locking import OutputLock

__all__ = ["command"]


@click.command("infer", context_settings=CONTEXT_SETTINGS)
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--windows", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="Predictions file (.h5) to write.")
@click.option("--size", default=None, help="Network input WxH, e.g. 256x192 (default: the checkpoint's).")
@click.option("--previews", type=click.Path(file_okay=False), default=None, help="Folder for PNG previews.")
@click.option("--split", default=None, help="Only windows of this split.")
@click.option("--device", default="auto", show_default=True)
@click.option("--workers", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--verify/--no-verify", default=False, show_default=True,
              help="Check each shard's sha256 against the manifest.json of its folder before using it.")
@overwrite
def command(checkpoint: str, windows: str, output: str, size: str | None, previews: str | None, split: str | None,
            device: str, workers: int, verify: bool, overwrite: bool) -> None:
    """Write depth (N,H,W, m), occlusion P (N,H,W), ref frame ids and scan names for every window, in file
    order, at the network size. An existing complete OUTPUT is kept unless --overwrite."""
    parsed = None
    if size is not None:
        parsed = parse_size(size)
        if parsed is None:
            raise click.BadParameter("expected WxH", param_hint="--size")
    existed = Path(output).exists()
    click.get_current_context().with_resource(OutputLock(output, "cnmnet infer", is_folder=False))
    try:
        path = infer(checkpoint, windows, output, size=parsed, previews=previews, split=split, device=device,
                     num_workers=workers, overwrite=overwrite, progress=True, verify=verify)
    except CnmprepError as exc:
        raise click.ClickException(str(exc)) from exc
    if existed and not overwrite:
        click.echo(f"{path}: already complete (use --overwrite to recompute)")
    else:
        click.echo(f"wrote {path}")
