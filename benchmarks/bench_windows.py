"""make-windows on 1,000 shards' worth of frame tables (synthetic metadata), in memory.

Times (wall and CPU) the window generation and filtering code path (:func:`cnmprep.windows.generate_windows`) and the
JSON Lines writing, against a per-window loop over :func:`cnmprep.geometry.camera.pose_distance` (the
straightforward implementation) measured in the same run on the first tables, and checks both agree.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from cnmprep.geometry.camera import pose_distance
from cnmprep.windows import FrameTable, WindowConfig, generate_windows, write_windows

NUM_TABLES = 1000
FRAMES_PER_SCAN = 1650  # ScanNet v2: ~2.5 M frames over 1513 scans
BASELINE_TABLES = 40
CONFIG = WindowConfig(interval=10, views=3, reference="middle", min_valid_depth=0.5, min_motion=0.02,
                      max_motion=0.1)


def _rotations(rng: np.random.Generator, count: int, sigma: float) -> np.ndarray:
    """(count, 3, 3) rotations about random axes by N(0, sigma) angles (Rodrigues)."""
    axis = rng.normal(size=(count, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.normal(0, sigma, size=(count, 1, 1))
    k = np.zeros((count, 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= k.transpose(0, 2, 1)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def synthetic_tables(num_tables: int = NUM_TABLES, frames: int = FRAMES_PER_SCAN, seed: int = 0) -> list[FrameTable]:
    """Handheld-like random-walk trajectories, 1 % lost poses, valid depth fractions in [0.3, 1]."""
    rng = np.random.default_rng(seed)
    tables = []
    for t in range(num_tables):
        steps = np.repeat(np.eye(4)[None], frames, axis=0)
        steps[:, :3, :3] = _rotations(rng, frames, 0.01)
        steps[:, :3, 3] = rng.normal(0, 0.006, size=(frames, 3))
        poses, shift = steps, 1
        while shift < frames:  # prefix products S_0 S_1 ... S_i in log2(frames) batched steps
            poses[shift:] = poses[:-shift] @ poses[shift:]
            shift *= 2
        valid = rng.random(frames) > 0.01
        poses[~valid] = np.nan
        tables.append(FrameTable(scan=f"scene{t:04d}_00", shard=f"/data/shards/scene{t:04d}_00.h5",
                                 frame_ids=np.arange(frames, dtype=np.int64), cam_to_world=poses,
                                 pose_valid=valid, valid_depth=rng.uniform(0.3, 1.0, size=frames)))
    return tables


def loop_windows(table: FrameTable, config: WindowConfig) -> list[tuple[int, tuple[int, ...]]]:
    """The per-window loop: the same windows as :func:`generate_windows`, one pose distance at a time."""
    index = {int(f): i for i, f in enumerate(table.frame_ids)}
    out = []
    for ref in table.frame_ids.tolist():
        sources = [ref + o for o in config.source_offsets()]
        if not all(s in index for s in sources):
            continue
        ri = index[ref]
        if not table.pose_valid[ri] or not all(table.pose_valid[index[s]] for s in sources):
            continue
        if table.valid_depth[ri] < config.min_valid_depth:
            continue
        dist = [pose_distance(table.cam_to_world[index[s]], table.cam_to_world[ri]) for s in sources]
        if min(dist) < config.min_motion or (config.max_motion is not None and max(dist) > config.max_motion):
            continue
        out.append((ref, tuple(sources)))
    return out


def _timed(fn):
    """(result, wall seconds, CPU seconds of this process) of ``fn()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def run(quick: bool = False) -> str:
    repeats = 1 if quick else 3
    tables = synthetic_tables()
    frames = sum(len(t) for t in tables)
    runs = [_timed(lambda: generate_windows(tables, CONFIG)) for _ in range(repeats)]
    (windows, summary), vec_s, vec_cpu = min(runs, key=lambda r: r[1])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "windows.jsonl"
        _, write_s, write_cpu = _timed(lambda: write_windows(out, windows, summary, {"bench": True}, "all"))
        size_mb = out.stat().st_size / 1e6
    base_tables = tables[:BASELINE_TABLES]
    loop, loop_s, loop_cpu = _timed(lambda: [loop_windows(t, CONFIG) for t in base_tables])
    for table_windows, expected in zip(windows[:BASELINE_TABLES], loop):
        got = list(zip(table_windows.refs.tolist(), map(tuple, table_windows.sources.tolist())))
        if got != expected:
            raise RuntimeError(f"{table_windows.scan}: vectorised windows differ from the per-window loop")
    base_frames = BASELINE_TABLES * FRAMES_PER_SCAN
    vec_rate, loop_rate = frames / vec_cpu, base_frames / loop_cpu
    kept = summary.counters["kept"]
    c = summary.counters
    lines = [
        f"### make-windows on {NUM_TABLES} shards' frame tables ({frames:,} frames, in memory; "
        f"2 CPU cores shared with other jobs, best of {repeats})",
        "",
        "| code path | tables | frames | wall s | CPU s | frames per CPU s |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
        f"| generate_windows (vectorised, all filters) | {NUM_TABLES} | {frames:,} | {vec_s:.2f} | {vec_cpu:.2f} "
        f"| {vec_rate:,.0f} |",
        f"| per-window loop with pose_distance (baseline) | {BASELINE_TABLES} | {base_frames:,} | {loop_s:.2f} "
        f"| {loop_cpu:.2f} | {loop_rate:,.0f} |",
        f"| write_windows (JSON Lines, {kept:,} windows, {size_mb:.0f} MB) | {NUM_TABLES} | {frames:,} | "
        f"{write_s:.2f} | {write_cpu:.2f} | {frames / write_cpu:,.0f} |",
        "",
        f"Vectorised vs loop: {vec_rate / loop_rate:.0f}x (frames per CPU second; identical windows on the first "
        f"{BASELINE_TABLES} tables). The loop extrapolated to {NUM_TABLES} tables: "
        f"{loop_cpu * NUM_TABLES / BASELINE_TABLES:.0f} CPU s.",
        f"Counters: {c['candidates']:,} candidates, {c['missing_frames']:,} missing frames, "
        f"{c['invalid_pose']:,} invalid pose, {c['low_valid_depth']:,} low valid depth, "
        f"{c['too_little_motion']:,} too little motion, {c['too_much_motion']:,} too much motion, {kept:,} kept.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
