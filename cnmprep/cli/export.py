"""``cnmprep export``: shards -> another tool's layout (SimpleRecon's ScanNet layout, and its tuple files)."""

from __future__ import annotations

from pathlib import Path

import click

from cnmprep.cli import options
from cnmprep.errors import CnmprepError

__all__ = ["command"]


@click.command("export", context_settings=options.CONTEXT_SETTINGS)
@click.argument("shards", nargs=-1, required=True, type=click.Path(exists=True))
@options.output_dir
@click.option("--format", "fmt", type=click.Choice(["simplerecon"]), default="simplerecon", show_default=True,
              help="Layout to write: SimpleRecon's ScanNet layout (scans/<scan>/sensor_data/frame-%06d.*).")
@click.option("--subfolder", type=click.Choice(["scans", "scans_test"]), default="scans", show_default=True,
              help="SimpleRecon's folder of the scans: scans (train, val) or scans_test.")
@click.option("--windows", "windows_file", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Windows file (make-windows JSON Lines): also write OUTPUT/tuples/<name>.txt, one tuple per "
                   "window (scan, reference id, source ids by pose distance).")
@click.option("--tuples-name", default=None, metavar="NAME",
              help="Stem of the tuple file (SimpleRecon looks for <split><suffix>.txt, e.g. "
                   "test_eight_view_deepvmvs) [default: the windows file's stem].")
@click.option("--precache", is_flag=True,
              help="Also write the precached frame-%06d.color.512.png, .color.640.png and .depth.256.png.")
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=95, show_default=True,
              help="JPEG quality for shards that store colour losslessly (JPEG shards are copied byte for byte).")
@options.overwrite
@options.pipeline_options
def command(shards, output, fmt, subfolder, windows_file, tuples_name, precache, jpeg_quality, overwrite, workers,
            scheduler) -> None:
    """Export the SHARDS (shard files or folders of shards) to OUTPUT in another tool's layout.

    Each scan is written to a temporary folder and renamed when complete; a re-run skips scans already
    exported from the same shard with the same settings (--overwrite redoes them). A scan that fails is
    reported and the others are still exported; the exit status is then 1.
    """
    from cnmprep.export import ExportConfig, ExportTask, export_job, export_job_overwrite, write_tuples
    from cnmprep.formats.manifest import list_shards
    from cnmprep.formats.reader import open_shard
    from pipelines.runner import run_scan_tasks

    out_dir = Path(output)
    try:
        config = ExportConfig(format=fmt, subfolder=subfolder, precache=precache, jpeg_quality=jpeg_quality)
        paths = list_shards(shards)
    except CnmprepError as exc:
        raise click.ClickException(str(exc).splitlines()[0]) from None
    if not paths:
        raise click.ClickException(f"{', '.join(shards)}: no shards (*.h5) found")
    tasks: list = []
    failures: dict[str, str] = {}
    seen: dict[str, Path] = {}
    for path in paths:
        try:
            with open_shard(path) as shard:
                scan = shard.scan
        except CnmprepError as exc:
            failures[path.stem] = str(exc).splitlines()[0]
            continue
        if scan in seen:
            failures[scan] = f"{path}: scan {scan!r} is also the scan of {seen[scan]}; one folder per scan"
            continue
        seen[scan] = path
        tasks.append(ExportTask(scan=scan, source=str(path.resolve()), out_dir=str(out_dir.resolve()), config=config))
    if tuples_name is not None and windows_file is None:
        raise click.UsageError("--tuples-name needs --windows")
    from cnmprep.cli.convert import default_workers
    from cnmprep.locking import OutputLock

    click.get_current_context().with_resource(OutputLock(out_dir, "cnmprep export"))  # released on exit

    records = run_scan_tasks(export_job_overwrite if overwrite else export_job, tasks,
                             workers=default_workers() if workers is None else workers, scheduler=scheduler,
                             desc="export")
    written = set()
    for record in records:
        scan = record["scan"]
        if record["status"] == "failed":
            failures[scan] = record.get("error", "unknown error")
            continue
        written.add(scan)
        verb = "skip" if record["status"] == "skipped" else "ok"
        click.echo(f"{verb} {scan}: {record.get('frames', 0)} frames -> {record['file']}")
    for scan, error in failures.items():
        click.echo(f"error {scan}: {error}")
    if windows_file is not None:
        try:
            summary = write_tuples(windows_file, out_dir, tuples_name or Path(windows_file).stem, written)
        except CnmprepError as exc:
            raise click.ClickException(str(exc).splitlines()[0]) from None
        skipped = sum(summary.skipped.values())
        click.echo(f"tuples: {summary.written} written to {summary.path}"
                   + (f"; {skipped} of {len(summary.skipped)} scans not exported skipped "
                      f"({', '.join(sorted(summary.skipped)[:5])}{', ...' if len(summary.skipped) > 5 else ''})"
                      if skipped else ""))
    ok = len(written)
    click.echo(f"summary: {ok} scans exported or already complete, {len(failures)} failed; layout in "
               f"{out_dir / subfolder}")
    if failures:
        raise SystemExit(1)
