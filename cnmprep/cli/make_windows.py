"""``cnmprep make-windows``: frame windows of a folder of shards, as JSON Lines (see ``docs/windows.md``)."""

from __future__ import annotations

import click

from cnmprep.cli import options
from cnmprep.errors import DatasetError, InputError

__all__ = ["command"]


@click.command("make-windows", context_settings=options.CONTEXT_SETTINGS)
@click.argument("shard_dir", type=click.Path(exists=True, file_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="Windows file (JSON Lines); settings and counters go to <stem>.settings.json beside it.")
@click.option("--interval", type=click.IntRange(min=1), default=10, show_default=True,
              help="Frames between consecutive views (frame ids; list positions for the 7-Scenes protocol); "
                   "with --select pose, keyframes.")
@click.option("--views", type=click.Choice(["3", "5", "7"]), default="3", show_default=True,
              help="Frames per window, reference included.")
@click.option("--reference", type=click.Choice(["middle", "last"]), default="middle", show_default=True,
              help="Reference in the middle (sources after and before it) or last (sources before it).")
@click.option("--split", "split_spec", default=None, metavar="FILE|NAME",
              help="Scan list or 'scan frame' list file, or '7scenes-test' (the release's test protocol).")
@click.option("--scans", "scan_names", multiple=True, metavar="NAME[,NAME...]",
              help="Only these scans (repeatable or comma-separated); combines with --split.")
@click.option("--stride", type=click.IntRange(min=1), default=None,
              help="Reference candidates: frame ids divisible by S [default: 1; 3 for 7scenes-test].")
@click.option("--min-valid-depth", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Drop windows whose reference has a smaller fraction of valid depth pixels.")
@click.option("--min-motion", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
              help="Drop windows with a source closer than this pose distance to the reference.")
@click.option("--max-motion", type=click.FloatRange(min=0.0), default=None,
              help="Drop windows with a source farther than this pose distance from the reference.")
@click.option("--select", type=click.Choice(["interval", "pose"]), default="interval", show_default=True,
              help="interval: sources at fixed id offsets (the paper); pose: DeepVideoMVS keyframes (a new keyframe "
                   "at pose distance >= --keyframe-distance), sources = neighbouring keyframes by pose distance.")
@click.option("--keyframe-distance", type=click.FloatRange(min=0.0, min_open=True), default=0.1, show_default=True,
              help="Keyframe threshold of --select pose (pose distance sqrt(|t|^2 + r^2)).")
@options.overwrite
@options.pipeline_options
def command(shard_dir, output, interval, views, reference, split_spec, scan_names, stride, min_valid_depth,
            min_motion, max_motion, select, keyframe_distance, overwrite, workers, scheduler) -> None:
    """Write the frame windows of the shards in SHARD_DIR (one JSON object per line)."""
    from cnmprep.formats.splits import load_split, restrict_split
    from cnmprep.windows import WindowConfig
    from pipelines.windows import make_windows

    try:
        split = load_split(split_spec)
    except InputError as exc:
        raise click.BadParameter(str(exc), param_hint="--split") from None
    except DatasetError as exc:
        raise click.ClickException(str(exc)) from None
    if scan_names:
        names = [n for item in scan_names for n in item.split(",") if n]
        try:
            split = restrict_split(split, names)
        except InputError as exc:
            raise click.BadParameter(str(exc), param_hint="--scans") from None
    try:
        config = WindowConfig(interval=interval, views=int(views), reference=reference, stride=stride,
                              min_valid_depth=min_valid_depth, min_motion=min_motion, max_motion=max_motion,
                              select=select, keyframe_distance=keyframe_distance)
    except InputError as exc:
        raise click.UsageError(str(exc)) from None
    from cnmprep.locking import OutputLock

    click.get_current_context().with_resource(OutputLock(output, "cnmprep make-windows", is_folder=False))
    try:
        summary = make_windows(shard_dir, output, config, split, workers=workers, scheduler=scheduler,
                               overwrite=overwrite, echo=click.echo)
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    if summary is None:
        return
    for line in summary.lines():
        click.echo(line)
    click.echo(f"wrote {output} ({summary.counters['kept']} windows, split {split.name})")
    if summary.failed:
        raise SystemExit(1)
