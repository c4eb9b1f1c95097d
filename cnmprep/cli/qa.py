"""``cnmprep qa``: the visual QA report of shards (panels, statistics, index.html)."""

from __future__ import annotations

import click

from cnmprep.cli.options import CONTEXT_SETTINGS, every, overwrite
from cnmprep.errors import CnmprepError
from cnmprep.locking import OutputLock
from cnmprep.qa.report import QaConfig, build_report

__all__ = ["command"]


def _frame_ids(ctx, param, value: str | None) -> tuple[int, ...]:
    if not value:
        return ()
    try:
        return tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise click.BadParameter(f"expected comma-separated frame ids, e.g. 0,150, got {value!r}") from None


@click.command("qa", context_settings=CONTEXT_SETTINGS)
@click.argument("sources", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("-o", "--output", "output", required=True, type=click.Path(file_okay=False),
              help="Report folder (index.html, one folder per scan).")
@every
@click.option("--max-frames", type=click.IntRange(min=1), default=None,
              help="At most N sampled frames per scan, spread evenly [default: all sampled].")
@click.option("--ply", "ply", callback=_frame_ids, default=None, metavar="FRAME_IDS",
              help="Comma-separated frame ids whose point clouds to write (PLY).")
@click.option("--ply-color", type=click.Choice(["plane", "cnm"]), default="plane", show_default=True,
              help="Colour the point clouds by plane id or by the CNM.")
@click.option("--tile-width", type=click.IntRange(min=32, max=4096), default=320, show_default=True,
              help="Width in pixels of each tile of a panel.")
@overwrite
def command(sources: tuple[str, ...], output: str, every: int, max_frames: int | None, ply: tuple[int, ...],
            ply_color: str, tile_width: int, overwrite: bool) -> None:
    """Write a QA report of SOURCES (shard files or folders of shards) into OUTPUT/index.html."""
    try:
        config = QaConfig(every=every, max_frames=max_frames, tile_width=tile_width, ply_frames=ply,
                          ply_color=ply_color)
    except CnmprepError as exc:
        raise click.UsageError(str(exc)) from exc

    def show(row: dict) -> None:
        if row["status"] == "failed":
            click.echo(f"  {row['scan']}: FAILED {row['error']}", err=True)
        else:
            click.echo(f"  {row['scan']}: {row['status']}, {row['sampled']} frames, {row['flagged']} flagged, "
                       f"{row['invalid_poses']} invalid poses")

    click.get_current_context().with_resource(OutputLock(output, "cnmprep qa"))  # released on exit
    try:
        report = build_report(sources, output, config, overwrite=overwrite, on_scan=show)
    except CnmprepError as exc:
        raise click.ClickException(str(exc)) from exc
    failed = [r for r in report["scans"] if r["status"] == "failed"]
    click.echo(f"{len(report['scans']) - len(failed)} of {len(report['scans'])} scans reported: {report['index']}")
    if failed:
        raise SystemExit(1)
