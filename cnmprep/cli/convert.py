"""``cnmprep convert``: raw scans -> one HDF5 shard per scan plus ``manifest.json``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import click
import cv2

from cnmprep.cli import options
from cnmprep.cli.options import (
    CONTEXT_SETTINGS,
    check_options,
    output_dir,
    overwrite,
    pipeline_options,
    quiet,
    source_options,
)
from cnmprep.convert import ConvertConfig, convert_scan, expected_frames, plan_sources
from cnmprep.errors import CnmprepError
from cnmprep.formats.manifest import load_manifest, shard_is_done, write_manifest
from cnmprep.locking import OutputLock
from pipelines.driver import RunSummary, run_shard_jobs

__all__ = ["command", "default_workers", "report_run", "settings_conflicts"]


def default_workers() -> int | None:
    """Default ``--workers`` of the shard-producing commands: None (one dask worker per core) once the dask
    runner ``pipelines.cluster`` is installed, else 1 (in-process)."""
    return None if importlib.util.find_spec("pipelines.cluster") is not None else 1


def report_run(summary: RunSummary, early_failures: dict[str, str], out_dir: Path) -> None:
    """Print the run's summary, scans that failed before running (planning, settings conflicts) first;
    exit 1 if any scan failed."""
    summary.records[:0] = [{"scan": name, "status": "failed", "error": error}
                           for name, error in early_failures.items()]
    for line in summary.lines():
        click.echo(line)
    click.echo(f"shards in {out_dir}")
    if not summary.ok:
        raise SystemExit(1)


def settings_conflicts(tasks, out_dir: Path, settings: dict) -> dict[str, str]:
    """``scan -> error`` for finished shards in ``out_dir`` that were made with other settings."""
    manifest = load_manifest(out_dir)
    conflicts = {}
    for task in tasks:
        entry = manifest["shards"].get(task.scan)
        if entry is None or entry.get("settings") == settings:
            continue
        if shard_is_done(out_dir, task.scan, manifest):
            conflicts[task.scan] = (f"{out_dir / entry['file']}: already converted with settings "
                                    f"{entry.get('settings')}, not {settings}; use --overwrite to recompute "
                                    f"or another -o folder")
    return conflicts


@click.command("convert", context_settings=CONTEXT_SETTINGS)
@click.argument("sources", nargs=-1, required=True, type=click.Path(exists=True))
@output_dir
@source_options
@click.option("--color", "color_encoding", type=click.Choice(["auto", "jpeg", "png", "raw"]), default="auto",
              show_default=True,
              help="Colour storage. auto: JPEG sources as JPEG (their own bytes, untouched, when no resampling is "
                   "needed), lossless sources (PNG) as lossless PNG; jpeg: always JPEG; png / raw: always lossless.")
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=95, show_default=True,
              help="JPEG quality of colour that has to be (re-)encoded as JPEG.")
@click.option("--intrinsics", default=None, metavar="FX,FY,CX,CY", callback=options.parse_intrinsics,
              help="Camera intrinsics in pixels at the source size, for TUM RGB-D sequences whose name does not "
                   "tell the sensor (freiburg1/2/3).")
@click.option("--depth-resize", type=click.Choice(["nearest", "edge_aware"]), default="nearest",
              show_default=True, help="Depth resampling when --size differs from the depth camera's size.")
@check_options
@overwrite
@pipeline_options
@quiet
def command(sources, output, dataset, size, every, split_file, color_encoding, jpeg_quality, intrinsics,
            depth_resize, allow_missing, max_translation, small_color, overwrite, workers, scheduler,
            quiet) -> None:
    """Convert raw scans into HDF5 shards OUTPUT/<scan>.h5 and OUTPUT/manifest.json.

    Each SOURCE is a dataset root (every scan under it, restricted by --split), one scan or sequence
    folder, or one ScanNet .sens file. A re-run into the same OUTPUT keeps shards that are complete and
    verified and redoes the rest. A scan that fails is reported and the others are still converted;
    the exit status is then 1. Every frame is checked (intrinsics, poses, sizes, ids; see
    docs/reliability.md); one writer at a time holds OUTPUT (OUTPUT/.cnmprep.lock). On a terminal,
    progress bars show scans and frames (rate, ETA) across all scans, also from dask workers; otherwise
    one line per finished scan.
    """
    out_dir = Path(output)
    # the readers report undecodable images themselves, in one line naming the file
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        config = ConvertConfig(size=size, every=every, color_encoding=color_encoding, jpeg_quality=jpeg_quality,
                               depth_resize=depth_resize, intrinsics=intrinsics, allow_missing=allow_missing,
                               max_translation=max_translation, small_color=small_color)
        tasks, plan_failures = plan_sources(list(sources), dataset, split_file, out_dir, config)
    except CnmprepError as exc:
        raise click.ClickException(str(exc).splitlines()[0]) from exc
    click.get_current_context().with_resource(OutputLock(out_dir, "cnmprep convert"))  # released on exit
    for src, error in plan_failures.items():
        click.echo(f"error {src}: {error}")
    settings = config.to_dict()
    try:  # an unreadable manifest stops the run before any work
        conflicts = {} if overwrite else settings_conflicts(tasks, out_dir, settings)
        for scan, error in conflicts.items():
            click.echo(f"error {scan}: {error}")
        tasks = [t for t in tasks if t.scan not in conflicts]
        summary = run_shard_jobs(convert_scan, tasks, out_dir, overwrite=overwrite,
                                 workers=default_workers() if workers is None else workers, scheduler=scheduler,
                                 settings=settings, desc="convert", echo=click.echo, quiet=quiet,
                                 frame_count=expected_frames)
        if plan_failures:
            write_manifest(out_dir, {}, failures=plan_failures)
    except CnmprepError as exc:
        raise click.ClickException(str(exc).splitlines()[0]) from exc
    report_run(summary, {**plan_failures, **conflicts}, out_dir)
