"""``cnmprep synth``: write a procedural room sequence in a raw dataset layout, with its ground truth."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import click

from cnmprep.cli.options import CONTEXT_SETTINGS, output_dir, overwrite, parse_size
from cnmprep.errors import CnmprepError
from cnmprep.files import atomic_replace, atomic_write_text, temporary_path
from cnmprep.synth import (
    DEFAULT_SCAN_NAMES,
    LAYOUTS,
    SynthConfig,
    generate_sequence,
    scan_path,
    write_ground_truth,
    write_layout,
)
from cnmprep.synth.layouts import tum_config_intrinsics
from cnmprep.synth.sequence import CORRELATED_KINECT_NOISE

__all__ = ["command", "marker_path"]


def _size(ctx, param, value):
    size = parse_size(value)
    if size is None:
        raise click.BadParameter(f"expected WxH (e.g. 640x480), got {value!r}")
    return size


def marker_path(out_dir: Path, scan_name: str) -> Path:
    """The file whose presence means the scan was written completely (it holds the settings)."""
    return out_dir / f"{scan_name}.synth.json"


@click.command("synth", context_settings=CONTEXT_SETTINGS)
@output_dir
@click.option("--layout", type=click.Choice(LAYOUTS), default="scannet-sens", show_default=True,
              help="Raw dataset layout to write.")
@click.option("--frames", "num_frames", type=click.IntRange(min=1), default=30, show_default=True,
              help="Number of frames.")
@click.option("--size", default="640x480", show_default=True, callback=_size, help="Depth camera size WxH.")
@click.option("--color-size", default="1296x968", show_default=True, callback=_size,
              help="Colour camera size WxH of the ScanNet layouts.")
@click.option("--seed", type=int, default=0, show_default=True, help="Scene, trajectory and noise seed.")
@click.option("--scan-name", default=None,
              help="Scan name (7-Scenes: <scene>_seq-XX; TUM: must name the sensor, e.g. rgbd_dataset_freiburg1_x). "
                   "Default per layout.")
@click.option("--no-noise", is_flag=True, help="Exact depth (no sensor noise, holes or colour noise).")
@click.option("--noise-structure", type=click.Choice(["independent", "correlated"]), default="independent",
              show_default=True,
              help="Depth noise independent per pixel (the model build-cnm assumes), or spatially correlated and "
                   "1.8x stronger, as measured on real Kinect frames (CORRELATED_KINECT_NOISE).")
@click.option("--clutter", is_flag=True,
              help="Furnish the room: a table on thin legs, shelves, stacked boxes, chairs, a sphere sunk into a box "
                   "top, a pillar in front of a wall, tori, flat boxes and many small planes.")
@click.option("--tilted", is_flag=True,
              help="With --clutter: also boards leaning 3-10 deg from upright and slabs propped 3-10 deg from level "
                   "(the rest of the room unchanged).")
@overwrite
def command(output: str, layout: str, num_frames: int, size: tuple[int, int], color_size: tuple[int, int],
            seed: int, scan_name: str | None, no_noise: bool, noise_structure: str, clutter: bool,
            tilted: bool, overwrite: bool) -> None:
    """Render a synthetic room sequence and write it in a raw layout under -o, with
    <scan>.ground_truth.h5 (exact depth, normals, plane ids, curved mask) and <scan>.synth.json beside it."""
    out_dir = Path(output)
    name = scan_name or DEFAULT_SCAN_NAMES[layout]
    try:
        # TUM has no intrinsics file: the sequence is rendered with the camera of the sensor its name tells
        camera: dict[str, Any] = tum_config_intrinsics(name, size) if layout == "tum" else {}
        noise: dict[str, Any] = CORRELATED_KINECT_NOISE if noise_structure == "correlated" else {}
        config = SynthConfig(seed=seed, num_frames=num_frames, width=size[0], height=size[1], noise=not no_noise,
                             color_width=color_size[0], color_height=color_size[1], clutter=clutter, tilted=tilted,
                             **camera, **noise)
        target = scan_path(out_dir, layout, name)
    except CnmprepError as exc:
        raise click.UsageError(str(exc)) from None
    settings = {"layout": layout, "scan_name": name, "config": config.to_dict()}
    marker = marker_path(out_dir, name)
    if marker.exists() and not overwrite:
        try:
            previous = json.loads(marker.read_text())
        except (OSError, ValueError):
            previous = None
        if previous is not None and previous.get("settings") == settings:
            click.echo(f"{name}: already complete at {target} (use --overwrite to recompute)")
            return
        raise click.ClickException(f"{marker} records different settings for scan {name}; "
                                   "use --overwrite to replace it or another --scan-name")
    started = time.perf_counter()
    try:
        marker.unlink(missing_ok=True)
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
        seq = generate_sequence(config, lazy=True)  # memory flat in the number of frames
        path = write_layout(seq, out_dir, layout, name)
        gt_path = out_dir / f"{name}.ground_truth.h5"
        gt_tmp = temporary_path(gt_path)
        write_ground_truth(seq, gt_tmp)
        atomic_replace(gt_tmp, gt_path)
        record = {"settings": settings, "scan": str(path), "ground_truth": str(gt_path), "frames": num_frames,
                  "invalid_poses": len(config.invalid_pose_frames)}
        atomic_write_text(marker, json.dumps(record, indent=2, sort_keys=True) + "\n")
    except (CnmprepError, OSError) as exc:
        raise click.ClickException(f"{name}: {exc}") from None
    click.echo(f"{name}: wrote {num_frames} frames ({layout}) to {path} and ground truth to {gt_path} "
               f"in {time.perf_counter() - started:.1f} s")
