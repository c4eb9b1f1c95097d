"""What preparing ScanNet costs: core-hours and terabytes, from per-frame figures measured in this run.

Per frame, on one core (``torch.set_num_threads(1)``, ``cv2.setNumThreads(1)``, BLAS limited to one thread):
the CPU seconds of ``build-cnm`` straight from a raw ScanNet ``.sens`` scan (decode, resample, normals,
planes, CNM, write; :func:`cnmprep.cnm.build_cnm_shard` with a convert config, the job ``cnmprep build-cnm
--dataset scannet`` runs) at the native 640x480 and at 256x192, in both plane scopes; the ``.sens`` file is
synthetic at ScanNet's sizes (1296x968 JPEG colour, 640x480 depth), after a warm-up job; the baseline is the
plain ``convert`` of the same scan (decode, resample, write), so the ratios are the cost of the CNM fields.
The bytes per frame of a CNM shard come
from the real 7-Scenes RedKitchen frames of ``../shared/data`` (Kinect depth, like ScanNet's; JPEG colour, as
ScanNet's resampled colour is stored), through :mod:`benchmarks.bench_storage`'s measure, or from the
synthetic scan's own shards (marked) when that folder is absent. Frame counts: ScanNet v2 has about 2.5 M
frames in 1513 scans (``../shared/GUIDE.md``); the train split's 1201 scans are counted at the same frames
per scan (an estimate); CNMNet's training list needs 60,566 distinct frames (its references and their
sources at +-10, ``reference/splits/cnmnet_train_list.txt``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch

from benchmarks import one_core
from benchmarks.bench_storage import REAL_SEVENSCENES, _measure
from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
from cnmprep.convert import ConvertConfig, ScanTask, convert_scan
from cnmprep.datasets.imageio import depth_to_mm, encode_jpeg
from cnmprep.datasets.scannet import write_sens
from cnmprep.synth import SynthConfig, generate_sequence

SCANNET_FRAMES = 2_500_000
SCANNET_SCANS = 1513
TRAIN_SCANS = 1201
CNMNET_LIST_FRAMES = 60_566
SIZES = {"640x480": None, "256x192": (256, 192)}


def _write_sens(path: Path, frames: int) -> Path:
    seq = generate_sequence(SynthConfig(seed=7, num_frames=frames, step_scale=3.0))
    records = ((f.cam_to_world, encode_jpeg(seq.render_color_camera(i)), depth_to_mm(f.depth), i * 33333, i * 33333)
               for i, f in enumerate(seq.frames))
    write_sens(path, records, K_color=seq.K_color, K_depth=seq.K, color_size=(1296, 968), depth_size=(640, 480))
    return path


def convert_seconds_per_frame(sens: Path, out_dir: Path, size: tuple[int, int] | None) -> float:
    """CPU seconds per frame of ``convert`` (the plain shard, the baseline) on the raw ``.sens`` scan."""
    start = time.process_time()
    record = convert_scan(ScanTask(source=str(sens), dataset="scannet", scan=sens.stem, out_dir=str(out_dir),
                                   config=ConvertConfig(size=size, color_encoding="jpeg")))
    cpu = time.process_time() - start
    if record["status"] != "ok":
        raise RuntimeError(f"convert failed: {record}")
    return cpu / record["frames"]


def seconds_per_frame(sens: Path, out_dir: Path, scope: str, size: tuple[int, int] | None) -> tuple[float, float]:
    """(CPU seconds per frame, output bytes per frame) of ``build-cnm`` on the raw ``.sens`` scan."""
    start = time.process_time()
    record = build_cnm_shard(CnmTask(source=str(sens), scan=sens.stem, out_dir=str(out_dir), dataset="scannet",
                                     config=CnmConfig(plane_scope=scope),
                                     convert_config=ConvertConfig(size=size, color_encoding="jpeg")))
    cpu = time.process_time() - start
    if record["status"] != "ok":
        raise RuntimeError(f"build-cnm failed: {record}")
    return cpu / record["frames"], (out_dir / f"{sens.stem}.h5").stat().st_size / record["frames"]


def run(quick: bool = False) -> str:
    with one_core():
        return _run(quick)


def _run(quick: bool) -> str:
    frames = 4 if quick else 10
    seconds: dict[tuple[str, str], float] = {}
    synthetic_bytes: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sens = _write_sens(root / "scene0000_00.sens", frames)
        seconds_per_frame(_write_sens(root / "scene0001_00.sens", 2), root / "warm", "scan", None)  # warm-up
        convert = {name: convert_seconds_per_frame(sens, root / f"{name}_convert", size)
                   for name, size in SIZES.items()}
        for size_name, size in SIZES.items():
            for scope in ("scan", "frame"):
                cpu, size_bytes = seconds_per_frame(sens, root / f"{size_name}_{scope}", scope, size)
                seconds[(size_name, scope)] = cpu
                if scope == "scan":
                    synthetic_bytes[size_name] = size_bytes
        if REAL_SEVENSCENES.is_dir():
            real = {name: _measure(f"real {name}", REAL_SEVENSCENES, "7scenes", size, root, max_frames=1,
                                   every=1 if not quick else 5)["cnm"] for name, size in SIZES.items()}
            source = "real 7-Scenes RedKitchen CNM shards (JPEG colour)"
        else:
            real = synthetic_bytes
            source = "the synthetic scan's CNM shards (../shared/data absent: not representative of real colour)"
    per_scan = SCANNET_FRAMES / SCANNET_SCANS
    counts = [("ScanNet v2 train split (1201 scans), every 10th frame", TRAIN_SCANS * per_scan / 10),
              ("ScanNet v2 train split, every frame", TRAIN_SCANS * per_scan),
              ("CNMNet's training list (52,084 references + sources at +-10)", CNMNET_LIST_FRAMES),
              ("ScanNet v2 full (1513 scans), every 10th frame", SCANNET_FRAMES / 10),
              ("ScanNet v2 full, every frame", SCANNET_FRAMES)]
    lines = [f"## Scale: build-cnm from raw .sens, {frames} frames, 1 core",
             "",
             "| job | CPU s per frame, 640x480 | vs convert | CPU s per frame, 256x192 | vs convert |",
             "| --- | --- | --- | --- | --- |",
             f"| convert (plain shard, the baseline) | {convert['640x480']:.3f} | 1.0x | {convert['256x192']:.3f} "
             f"| 1.0x |"]
    for scope in ("scan", "frame"):
        label = "build-cnm, scan plane scope (default)" if scope == "scan" else "build-cnm, frame plane scope"
        big, small = seconds[("640x480", scope)], seconds[("256x192", scope)]
        lines.append(f"| {label} | {big:.3f} | {big / convert['640x480']:.1f}x | {small:.3f} "
                     f"| {small / convert['256x192']:.1f}x |")
    lines += ["", f"Bytes per frame from {source}: {real['640x480'] / 1024:.0f} KiB at 640x480, "
                  f"{real['256x192'] / 1024:.0f} KiB at 256x192.", "",
              "| frames prepared | frames | core-hours, 640x480 (scan / frame scope) | core-hours, 256x192 "
              "(scan / frame scope) | TB, 640x480 | TB, 256x192 |",
              "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for label, n in counts:
        hours = {k: n * v / 3600 for k, v in seconds.items()}
        lines.append(f"| {label} | {n:,.0f} | {hours[('640x480', 'scan')]:.0f} / {hours[('640x480', 'frame')]:.0f} "
                     f"| {hours[('256x192', 'scan')]:.0f} / {hours[('256x192', 'frame')]:.0f} "
                     f"| {n * real['640x480'] / 1e12:.2f} | {n * real['256x192'] / 1e12:.2f} |")
    lines += ["", "No GPU here: GPU-hours are measured only where torch sees one (`benchmarks/bench_build_cnm.py`)."
              if not torch.cuda.is_available() else ""]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    print(run(quick="--quick" in sys.argv))
