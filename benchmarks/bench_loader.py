"""Training-sample loading: windows/s of the shard loader (0, 1, 2 workers) against raw files + on-the-fly CNM.

Setup (not timed): a synthetic 640 x 480 scan in the 7-Scenes raw layout (``cnmprep.synth``), converted to a
256 x 192 shard and given its CNM (``cnmprep.convert`` / ``cnmprep.cnm``, the pipeline's own jobs); windows of
3 views with interval 10.

Timed:
- *shards*: ``cnmnet.data.WindowDataset`` + ``make_loader`` at 256 x 192 (batch 1, colour jitter on), from
  the loader's creation to the last sample, with 0, 1 and 2 worker processes (the default forkserver start method).
- *raw*: the same windows from the raw files: the 7-Scenes reader's per-file functions decode colour PNG,
  depth PNG and pose of the 3 frames, resize to 256 x 192, and ``cnmprep.cnm.compute_frame_cnm`` computes the
  reference's normals, planes and CNM at 256 x 192 (what a loader without prepared shards must do).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

FRAMES = 30
INTERVAL = 10
SIZE = (256, 192)


def _prepare(root: Path) -> tuple[Path, Path, list[tuple[int, list[int]]]]:
    from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
    from cnmprep.convert import ConvertConfig, ScanTask, convert_scan
    from cnmprep.synth import SynthConfig, generate_sequence, write_layout

    seq = generate_sequence(SynthConfig(seed=3, num_frames=FRAMES, width=640, height=480))
    scan_dir = write_layout(seq, root / "raw", layout="7scenes", scan_name="room_seq-01")
    shard_dir, cnm_dir = root / "shards", root / "cnm"
    result = convert_scan(ScanTask(source=str(scan_dir), dataset="7scenes", scan="room_seq-01",
                                   out_dir=str(shard_dir), config=ConvertConfig(size=SIZE)))
    if result["status"] != "ok":
        raise RuntimeError(f"convert failed: {result}")
    result = build_cnm_shard(CnmTask(source=str(shard_dir / "room_seq-01.h5"), scan="room_seq-01",
                                     out_dir=str(cnm_dir), config=CnmConfig()))
    if result["status"] != "ok":
        raise RuntimeError(f"build-cnm failed: {result}")
    windows = [(ref, [ref + INTERVAL, ref - INTERVAL]) for ref in range(INTERVAL, FRAMES - INTERVAL)]
    path = root / "windows.jsonl"
    path.write_text("".join(json.dumps({"scan": "room_seq-01", "shard": "cnm/room_seq-01.h5", "ref": r,
                                        "sources": s, "split": "train"}) + "\n" for r, s in windows))
    return path, scan_dir, windows


def _time_loader(windows_path: Path, repeats: int, workers: int) -> tuple[float, float, int]:
    """(seconds to the first sample, seconds for the remaining ones, number of remaining samples)."""
    from cnmnet.data import WindowDataset, make_loader, read_windows

    windows = read_windows(windows_path) * repeats
    dataset = WindowDataset(windows, size=SIZE, augment="color_jitter", load_cnm=True)
    start = time.perf_counter()
    iterator = iter(make_loader(dataset, batch_size=1, seed=0, num_workers=workers))
    next(iterator)
    first = time.perf_counter()
    count = sum(1 for _ in iterator)
    return first - start, time.perf_counter() - first, count


def _load_raw_window(scan_dir: Path, ref: int, sources: list[int]) -> dict:
    from cnmprep.cnm import CnmConfig, compute_frame_cnm
    from cnmprep.datasets.imageio import depth_from_mm, pose_or_invalid, read_color, read_matrix_txt, read_u16_png
    from cnmprep.datasets.sevenscenes import DEFAULT_K, DEFAULT_SIZE, INVALID_DEPTH
    from cnmprep.geometry.camera import scale_intrinsics

    K = scale_intrinsics(DEFAULT_K, DEFAULT_SIZE, SIZE)
    out: dict = {"images": [], "poses": []}
    for i, fid in enumerate([ref, *sources]):
        stem = scan_dir / f"frame-{fid:06d}"
        pose_path = Path(f"{stem}.pose.txt")
        out["poses"].append(pose_or_invalid(read_matrix_txt(pose_path), pose_path))
        out["images"].append(cv2.resize(read_color(Path(f"{stem}.color.png")), SIZE, interpolation=cv2.INTER_LINEAR))
        if i == 0:
            depth = depth_from_mm(read_u16_png(Path(f"{stem}.depth.png")), INVALID_DEPTH)
            depth = cv2.resize(depth, SIZE, interpolation=cv2.INTER_NEAREST)
            out["cnm"] = compute_frame_cnm(depth, K, CnmConfig(), frame_seed=fid)["cnm"]
    return out


def run(quick: bool = False) -> str:
    """Markdown table: windows/s of the shard loader with 0/1/2 workers and of raw loading + CNM, ratios."""
    import torch

    torch.set_num_threads(1)
    repeats = 2 if quick else 6
    raw_windows = 3 if quick else 8
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        windows_path, scan_dir, windows = _prepare(root)
        _time_loader(windows_path, 1, 0)  # warm the page cache and imports
        start = time.perf_counter()
        for ref, sources in windows[:raw_windows]:
            _load_raw_window(scan_dir, ref, sources)
        raw_rate = raw_windows / (time.perf_counter() - start)
        rows = []
        for workers in (0, 1, 2):
            startup, seconds, count = _time_loader(windows_path, repeats, workers)
            rows.append((workers, count, count / seconds, startup))
    lines = [f"### Sample loading at {SIZE[0]}x{SIZE[1]} (windows of 3 views; 2 heavily shared CPU cores)", "",
             "| loader | windows timed | windows/s | vs raw + CNM | first sample (s) |",
             "| --- | ---: | ---: | ---: | ---: |",
             f"| raw 7-Scenes files + on-the-fly CNM (baseline) | {raw_windows} | {raw_rate:.2f} | 1.0x | - |"]
    for workers, count, rate, startup in rows:
        lines.append(f"| shards, {workers} worker{'s' if workers != 1 else ''} | {count} | {rate:.1f} | "
                     f"{rate / raw_rate:.0f}x | {startup:.2f} |")
    lines.append("")
    lines.append("windows/s is the steady rate after the first sample; the first-sample column is the start-up "
                 "(DataLoader and worker processes). Raw loading decodes the PNGs at 640x480, resizes, and builds "
                 "the reference's CNM (normals, RANSAC planes) at 256x192.")
    return "\n".join(lines)


if __name__ == "__main__":
    np.seterr(all="ignore")
    print(run())
