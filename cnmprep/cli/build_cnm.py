"""``cnmprep build-cnm``: local normals, planes and the Combined Normal Map for every frame of shards or scans."""

from __future__ import annotations

from pathlib import Path

import click
import h5py

from cnmprep.cli.convert import default_workers, report_run, settings_conflicts
from cnmprep.cli.options import (
    CONTEXT_SETTINGS,
    check_options,
    device,
    output_dir,
    overwrite,
    pipeline_options,
    quiet,
    source_options,
)
from cnmprep.cnm import DEFAULT_PLANE_SCOPE, MESH_AUTO, CnmConfig, CnmTask, build_cnm_shard, mesh_path
from cnmprep.cnm_input import expected_frames
from cnmprep.convert import ConvertConfig, plan_sources
from cnmprep.errors import CnmprepError
from cnmprep.files import file_sha256
from cnmprep.formats.manifest import MANIFEST_NAME, list_shards, load_manifest, shard_is_done, write_manifest
from cnmprep.formats.reader import open_shard
from cnmprep.formats.schema import FORMAT_NAME, PLANE_SCOPES
from cnmprep.geometry.normals import resolve_device
from cnmprep.geometry.planes import METHODS as PLANE_METHODS
from cnmprep.geometry.planes.mesh import MeshPlaneConfig
from cnmprep.geometry.planes.mesh_io import MESH_SUFFIX
from cnmprep.locking import OutputLock
from pipelines.driver import RunSummary, run_shard_jobs

__all__ = ["command", "mesh_conflicts", "parse_normal_window", "plan_cnm_tasks"]


def parse_normal_window(value: str) -> int | None:
    """``"adaptive"`` -> None; an odd integer >= 3 -> int. Raises click.BadParameter otherwise."""
    if value == "adaptive":
        return None
    if value.isdigit() and int(value) >= 3 and int(value) % 2 == 1:
        return int(value)
    raise click.BadParameter(f"expected an odd window size >= 3 (e.g. 9) or 'adaptive', got {value!r}")


def _is_cnmprep_shard(path: Path) -> bool:
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == FORMAT_NAME
    except OSError:
        return False


def _is_shard_input(path: Path) -> bool:
    """A ``.h5`` file, or a folder holding a manifest or cnmprep shards (other ``.h5`` files, such as the
    ground truth that ``cnmprep synth`` writes beside a raw scan, do not make a folder a shard folder)."""
    if path.is_file():
        return path.suffix == ".h5"
    return path.is_dir() and ((path / MANIFEST_NAME).is_file() or any(
        not p.name.startswith(".") and _is_cnmprep_shard(p) for p in path.glob("*.h5")))


def mesh_conflicts(tasks: list[CnmTask], out_dir: Path) -> dict[str, str]:
    """``scan -> error`` for finished shards in ``out_dir`` whose planes came from another mesh than the task's
    (the sha256 the shard recorded, :func:`cnmprep.cnm.cnm_settings`); scans without a mesh, or without a
    finished shard, are not conflicts."""
    manifest = load_manifest(out_dir)
    conflicts = {}
    for task in tasks:
        if task.mesh is None or not Path(task.mesh).is_file() or not shard_is_done(out_dir, task.scan, manifest):
            continue  # no mesh now: the finished shard is kept, as any finished shard of the same settings
        with open_shard(task.shard_path) as shard:
            recorded = (shard.cnm_config or {}).get("mesh")
        mesh = Path(task.mesh)
        current = file_sha256(mesh)
        if not isinstance(recorded, dict) or recorded.get("sha256") != current:
            made = (f"mesh {recorded.get('file')} (sha256 {str(recorded.get('sha256'))[:12]}...)"
                    if isinstance(recorded, dict) else "no mesh")
            conflicts[task.scan] = (f"{task.shard_path}: planes made from {made}, not {mesh}; use --overwrite to "
                                    "recompute or another -o folder")
    return conflicts


def plan_cnm_tasks(inputs: list[str], out_dir: Path, config: CnmConfig, convert_config: ConvertConfig,
                   dataset: str, split_file: str | None) -> tuple[list[CnmTask], dict[str, str]]:
    """Tasks for shard inputs (files or folders of ``.h5``) and raw scans, and ``input -> error`` failures."""
    tasks: list[CnmTask] = []
    failures: dict[str, str] = {}
    raw: list[str] = []
    seen: dict[str, str] = {}
    for item in inputs:
        path = Path(item)
        if not _is_shard_input(path):
            raw.append(item)
            continue
        try:
            for shard_path in list_shards([path]):
                if shard_path.resolve().parent == out_dir.resolve():
                    raise click.UsageError(f"{shard_path}: the output folder {out_dir} holds this input shard; "
                                           "choose another -o folder")
                shard = open_shard(shard_path)
                if shard.scan in seen:
                    failures[str(shard_path)] = (f"{shard_path}: scan {shard.scan!r} is also given by "
                                                 f"{seen[shard.scan]}")
                    continue
                seen[shard.scan] = str(shard_path)
                tasks.append(CnmTask(source=str(shard_path), scan=shard.scan, out_dir=str(out_dir), config=config,
                                     convert_config=None, dataset=shard.dataset))
        except CnmprepError as exc:
            failures[item] = str(exc).splitlines()[0]
    if raw:
        scan_tasks, raw_failures = plan_sources(raw, dataset, split_file, out_dir, convert_config)
        failures.update(raw_failures)
        for t in scan_tasks:
            if t.scan in seen:
                failures[t.source] = f"{t.source}: scan {t.scan!r} is also given by {seen[t.scan]}"
                continue
            seen[t.scan] = t.source
            tasks.append(CnmTask(source=t.source, scan=t.scan, out_dir=str(out_dir), config=config,
                                 convert_config=convert_config, dataset=t.dataset))
    return tasks, failures


@click.command("build-cnm", context_settings=CONTEXT_SETTINGS)
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True))
@output_dir
@source_options
@click.option("--planes", type=click.Choice(PLANE_METHODS), default="ransac", show_default=True,
              help="Plane segmentation method.")
@click.option("--normal-window", default="adaptive", show_default=True,
              help="Local normal window: an odd size in pixels (the release's is 9) or 'adaptive' (chosen per "
                   "pixel from the depth noise model).")
@click.option("--cnm-mode", type=click.Choice(["mean", "fit"]), default="fit", show_default=True,
              help="Planar pixels get the plane's mean local normal or its fitted normal.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Frame i's planes use seed + frame id.")
@click.option("--plane-scope", type=click.Choice(PLANE_SCOPES), default=DEFAULT_PLANE_SCOPE, show_default=True,
              help="'frame': plane ids and normals per frame; 'scan': planes associated across the scan in the world "
                   "frame, one id per physical plane in every frame (a plane table in the shard), planar pixels take "
                   "the scan plane's normal. Frames without a valid pose keep per-frame planes (counted).")
@click.option("--keyframe-m", type=click.FloatRange(min=0, max=1e3), default=CnmConfig.keyframe_m, show_default=True,
              help="Scan scope: a frame segments its own planes only when its camera moved this far (metres) or "
                   "--keyframe-deg since the last that did (e.g. 0.05 and 5 for 30 frames/s video: faster, fewer "
                   "small planes); every frame gets the scan planes. 0: every frame.")
@click.option("--keyframe-deg", type=click.FloatRange(min=0, max=360), default=CnmConfig.keyframe_deg,
              show_default=True, help="Scan scope: see --keyframe-m (degrees).")
@click.option("--mesh", "mesh", default=None, metavar="auto|PATH",
              help=f"Scan scope: segment the planes of each scan's mesh (world frame of the poses) instead of "
                   f"associating the frames' planes, and render them into every frame. '{MESH_AUTO}': "
                   f"<scan>{MESH_SUFFIX} beside each input (ScanNet's layout); a path with {{scan}} (replaced by "
                   f"each scan's name), or one file for a single scan. A scan whose mesh is missing or unreadable "
                   f"fails; the others go on.")
@check_options
@device
@overwrite
@pipeline_options
@quiet
def command(inputs, output, dataset, size, every, split_file, planes, normal_window, cnm_mode, seed, plane_scope,
            keyframe_m, keyframe_deg, mesh, allow_missing, max_translation, small_color, device, overwrite, workers,
            scheduler, quiet) -> None:
    """Add local normals, plane ids and the Combined Normal Map to every frame: OUTPUT/<scan>.h5.

    Each INPUT is a shard (.h5), a folder of shards, or a raw scan / dataset root (converted on the way
    with --dataset, --size, --every, --split, as `cnmprep convert`). OUTPUT must not be the folder of the
    input shards. A re-run into the same OUTPUT keeps shards that are complete and verified; a scan that
    fails is reported, the others still run, and the exit status is then 1. On a terminal, progress
    bars show scans and frames (rate, ETA) across all scans, also from dask workers; otherwise one line
    per finished scan. --device cuda computes the local normals on the GPU (planes stay on the CPU).
    """
    out_dir = Path(output)
    try:
        window = parse_normal_window(normal_window)
    except click.BadParameter as exc:
        exc.param_hint = "'--normal-window'"
        raise
    if mesh is not None and plane_scope != "scan":
        raise click.UsageError("--mesh needs --plane-scope scan")
    try:
        config = CnmConfig(normal_window=window, planes=planes, cnm_mode=cnm_mode, seed=seed, plane_scope=plane_scope,
                           keyframe_m=keyframe_m, keyframe_deg=keyframe_deg,
                           mesh_planes=None if mesh is None else MeshPlaneConfig())
        convert_config = ConvertConfig(size=size, every=every, allow_missing=allow_missing,
                                       max_translation=max_translation, small_color=small_color)
        tasks, plan_failures = plan_cnm_tasks(list(inputs), out_dir, config, convert_config, dataset, split_file)
    except CnmprepError as exc:
        raise click.ClickException(str(exc).splitlines()[0]) from exc
    try:
        resolve_device(device)  # "cuda" without a GPU is a usage error before any work
    except CnmprepError as exc:
        raise click.BadParameter(str(exc), param_hint="'--device'") from exc
    if mesh is not None and mesh != MESH_AUTO and "{scan}" not in mesh and len(tasks) > 1:
        raise click.UsageError(f"--mesh {mesh}: one file for {len(tasks)} scans; use '{MESH_AUTO}' or a path with "
                               "{scan}")
    for task in tasks:
        task.device = device
        if mesh is not None:
            try:
                task.mesh = str(mesh_path(mesh, task.scan, task.source))
            except CnmprepError as exc:
                raise click.ClickException(str(exc).splitlines()[0]) from exc
    if any(t.convert_config is None for t in tasks) and (size is not None or every != 1):
        raise click.UsageError("--size and --every apply to raw scans; shard inputs keep their frames")
    for src, error in plan_failures.items():
        click.echo(f"error {src}: {error}")
    click.get_current_context().with_resource(OutputLock(out_dir, "cnmprep build-cnm"))  # released on exit
    settings_of = {t.scan: {"cnm": config.to_dict(),
                            "convert": None if t.convert_config is None else t.convert_config.to_dict(),
                            **({"mesh": mesh} if mesh is not None else {})}
                   for t in tasks}
    conflicts: dict[str, str] = {}
    if not overwrite:
        for task in tasks:
            conflicts.update(settings_conflicts([task], out_dir, settings_of[task.scan]))
        conflicts.update(mesh_conflicts([t for t in tasks if t.scan not in conflicts], out_dir))
    for scan, error in conflicts.items():
        click.echo(f"error {scan}: {error}")
    tasks = [t for t in tasks if t.scan not in conflicts]
    summary = RunSummary()
    for kind in (True, False):  # shard inputs, then raw scans: each group has one settings record
        group = [t for t in tasks if (t.convert_config is None) == kind]
        if not group:
            continue
        part = run_shard_jobs(build_cnm_shard, group, out_dir, overwrite=overwrite,
                              workers=default_workers() if workers is None else workers, scheduler=scheduler,
                              settings=settings_of[group[0].scan], desc="build-cnm", echo=click.echo,
                              quiet=quiet, frame_count=expected_frames)
        summary.records.extend(part.records)
    if plan_failures:
        write_manifest(out_dir, {}, failures=plan_failures)
    report_run(summary, {**plan_failures, **conflicts}, out_dir)
