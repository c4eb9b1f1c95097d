"""Whole ``build-cnm`` job throughput, frames/s per core, on a converted synthetic 640x480 scan.

The job (:func:`cnmprep.cnm.build_cnm_shard`) reads a shard, computes local normals, planes and the CNM
per frame and writes a new shard. Measured in-process on one core (``torch.set_num_threads(1)``,
``cv2.setNumThreads(1)``, BLAS limited to one thread) with the allocator setting of the CLI (applied by
``benchmarks.run_all``), for the default settings (adaptive normals + ``ransac``), the ``grow`` planes and
the fixed 9x9 window; the baselines are the same job with the local normals computed by the release's unfold formulation
(:func:`~cnmprep.geometry.normals.normals_unfold_reference`), the rest unchanged, and the release's ``Depth2normal``
(that unfold formulation, k=9) alone on the same frames: the whole default job must run at least 25x faster
than it. Where CUDA is available, the default job is also timed with ``device="cuda"`` (normals on the GPU).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np
import torch

import cnmprep.cnm as cnm_module
import cnmprep.cnm_scan as cnm_scan
from benchmarks import one_core
from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
from cnmprep.datasets.imageio import encode_jpeg
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.normals import normals_unfold_reference
from cnmprep.geometry.planes.scan import ScanPlanes

LONG_FRAMES = 48
"""Frames of the longer scan whose throughput is also reported (the once-per-scan work spread as in real scans)."""


def write_synthetic_shard(path: Path, num_frames: int, seed: int = 0) -> Path:
    """A converted-scan shard of ``num_frames`` noisy 640x480 synthetic frames."""
    from cnmprep.synth import SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(seed=seed, num_frames=num_frames, step_scale=3.0))
    with ShardWriter(path, scan=path.stem, dataset="synthetic", width=640, height=480,
                     config={"synthetic_seed": seed}) as writer:
        for f in seq.frames:
            writer.add_frame(frame_id=f.frame_id, depth=f.depth, K=seq.K, cam_to_world=f.cam_to_world,
                             color_jpeg=encode_jpeg(f.color), timestamp=f.timestamp)
    return path


def _unfold_estimate_normals(depth: np.ndarray, K: np.ndarray, **_: object) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        normals = normals_unfold_reference(torch.from_numpy(depth)[None], torch.from_numpy(K), window=9)[0]
    valid = (depth > 0) & (depth < 10)
    out = normals.permute(1, 2, 0).numpy().astype(np.float32)
    return np.where(valid[..., None], out, 0).astype(np.float32), valid


def frames_per_second(shard: Path, out_dir: Path, config: CnmConfig, device: str = "cpu"
                      ) -> tuple[float, float, float]:
    """(frames per wall second, frames per CPU second, mean planar coverage) of one build-cnm job."""
    start, start_cpu = time.perf_counter(), time.process_time()
    record = build_cnm_shard(CnmTask(source=str(shard), scan=shard.stem, out_dir=str(out_dir), config=config,
                                     device=device))
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    return record["frames"] / wall, record["frames"] / cpu, record["planar_coverage"]


STAGES = (("local normals", cnm_module, "estimate_normals"),
          ("per-frame planes", cnm_module, "segment_planes"),
          ("scan planes: association", ScanPlanes, "observe"),
          ("scan planes: association", ScanPlanes, "finish"),
          ("scan planes: rendering back", ScanPlanes, "label_frame"),
          ("scan planes: rendering back", cnm_scan, "grow_into_boundaries"),
          ("scan planes: rendering back", cnm_scan, "fill_holes_along_rays"),
          ("scan planes: rendering back", cnm_scan, "drop_specks"),
          ("CNM statistics", cnm_module, "cnm_statistics"),
          ("CNM statistics", cnm_scan, "cnm_statistics"),
          ("shard: write frames (encode, compress)", ShardWriter, "add"),
          ("shard: read back, rewrite planes (scan scope)", ShardWriter, "read_back"),
          ("shard: read back, rewrite planes (scan scope)", ShardWriter, "rewrite_planes"),
          ("shard: commit", ShardWriter, "commit"))
"""Where a ``build-cnm`` job's time goes: (row, owner, attribute) of the real functions timed in place."""


def stage_budget(shard: Path, out_dir: Path, config: CnmConfig) -> tuple[dict[str, float], float, int]:
    """(CPU ms per frame of each :data:`STAGES` row, CPU ms per frame of the whole job, frames) of one job.

    Each listed function is wrapped by a timer (process CPU time) and the job runs unchanged otherwise;
    what no row names (reading the input shard, the CNM table, PlaneRCNN's cleaning of rendered planes,
    bookkeeping) is the remainder."""
    spent: dict[str, float] = {row: 0.0 for row, _, _ in STAGES}
    depth = [0]  # nested timed calls (e.g. statistics inside a rewrite) count once, in the outer row

    def timed(row: str, fn):
        def wrapper(*args, **kwargs):
            depth[0] += 1
            start = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                depth[0] -= 1
                if depth[0] == 0:
                    spent[row] += time.process_time() - start
        return wrapper

    patches = [mock.patch.object(owner, name, timed(row, getattr(owner, name))) for row, owner, name in STAGES]
    for p in patches:
        p.start()
    try:
        start = time.process_time()
        record = build_cnm_shard(CnmTask(source=str(shard), scan=shard.stem, out_dir=str(out_dir), config=config))
        total = time.process_time() - start
    finally:
        for p in patches:
            p.stop()
    n = record["frames"]
    return {row: 1e3 * t / n for row, t in spent.items()}, 1e3 * total / n, n


def run(quick: bool = False) -> str:
    with one_core():
        return _run(quick)


def _run(quick: bool) -> str:
    frames = 3 if quick else 8
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shard = write_synthetic_shard(tmp / "in" / "synthetic_room.h5", frames)
        results = {}
        for name, config in (("default: adaptive normals + ransac, scan plane scope", CnmConfig()),
                             ("adaptive normals + ransac, frame plane scope", CnmConfig(plane_scope="frame")),
                             ("adaptive normals + grow (scan scope)", CnmConfig(planes="grow")),
                             ("fixed 9x9 normals + ransac (scan scope)", CnmConfig(normal_window=9))):
            results[name] = frames_per_second(shard, tmp / name.split(":")[0].replace(" ", "_"), config)
        with mock.patch.object(cnm_module, "estimate_normals", _unfold_estimate_normals):
            baseline = frames_per_second(shard, tmp / "baseline", CnmConfig(normal_window=9))
        unfold_alone = _unfold_alone(shard)
        budgets = {scope: stage_budget(shard, tmp / f"budget_{scope}", CnmConfig(plane_scope=scope))
                   for scope in ("scan", "frame")}
        # a scan's once-per-scan work (the scan planes' search, curvature tests, table) over more frames, as in a
        # real scan of thousands; Depth2normal's cost per frame does not depend on the scan's length
        long_frames = 3 * frames if quick else LONG_FRAMES
        long_shard = write_synthetic_shard(tmp / "in" / "synthetic_room_long.h5", long_frames)
        long_results = {name: frames_per_second(long_shard, tmp / f"long_{scope}", CnmConfig(plane_scope=scope))
                        for name, scope in (("default (scan scope)", "scan"), ("frame plane scope", "frame"))}
        gpu = None
        if torch.cuda.is_available():
            frames_per_second(shard, tmp / "gpu_warm", CnmConfig(), device="cuda")
            gpu = frames_per_second(shard, tmp / "gpu", CnmConfig(), device="cuda")
    rows = [
        f"## build-cnm throughput ({frames} frames, 640x480 synthetic, 1 core, in-process)",
        "",
        "Measured on the shared 2-core machine while other jobs ran: frames per wall second are lowered by",
        "waiting for the CPU; frames per CPU second (one thread) is the per-core throughput.",
        "",
        "| configuration | frames/s (wall) | frames/s (CPU) | vs baseline job (CPU) | vs Depth2normal alone (CPU) "
        "| planar coverage |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| release Depth2normal alone (unfold, k=9), same frames | {unfold_alone[0]:.2f} | {unfold_alone[1]:.2f} | - "
        f"| 1.0x | - |",
        f"| baseline job: unfold normals (release, k=9) + ransac | {baseline[0]:.2f} | {baseline[1]:.2f} | 1.0x "
        f"| {baseline[1] / unfold_alone[1]:.2f}x | {baseline[2]:.3f} |",
    ]
    for name, (fps, fps_cpu, coverage) in results.items():
        rows.append(f"| {name} | {fps:.2f} | {fps_cpu:.2f} | {fps_cpu / baseline[1]:.1f}x "
                    f"| {fps_cpu / unfold_alone[1]:.1f}x | {coverage:.3f} |")
    for name, (fps, fps_cpu, coverage) in long_results.items():
        rows.append(f"| {name}, {long_frames}-frame scan | {fps:.2f} | {fps_cpu:.2f} | {fps_cpu / baseline[1]:.1f}x "
                    f"| {fps_cpu / unfold_alone[1]:.1f}x (Depth2normal per frame from the {frames} frames) "
                    f"| {coverage:.3f} |")
    rows += ["", f"### Where the time goes (CPU ms per frame, default settings, {frames} frames)", "",
             "| stage | scan scope (default) | frame scope |", "| --- | --- | --- |"]
    for row in dict.fromkeys(r for r, _, _ in STAGES):
        rows.append(f"| {row} | {budgets['scan'][0][row]:.1f} | {budgets['frame'][0][row]:.1f} |")
    rest = {scope: b[1] - sum(b[0].values()) for scope, b in budgets.items()}
    rows += [f"| the rest (input shard reading, CNM tables, cleaning, bookkeeping) | {rest['scan']:.1f} "
             f"| {rest['frame']:.1f} |",
             f"| whole job | {budgets['scan'][1]:.1f} | {budgets['frame'][1]:.1f} |",
             f"| the 25x target: 1/25 of Depth2normal alone | {1e3 / unfold_alone[1] / 25:.1f} "
             f"| {1e3 / unfold_alone[1] / 25:.1f} |"]
    if gpu is not None:
        rows.append(f"| default on CUDA ({torch.cuda.get_device_name()}; planes on 1 CPU core) | {gpu[0]:.2f} | - "
                    f"| - | - | {gpu[2]:.3f} |")
    else:
        rows += ["", "No CUDA device here: the GPU row is measured only where torch sees one."]
    return "\n".join(rows)


def _unfold_alone(shard: Path) -> tuple[float, float]:
    """(frames per wall second, per CPU second) of the release's normals alone on the shard's frames."""
    from cnmprep.formats.reader import open_shard

    with open_shard(shard) as src:
        frames = [(torch.from_numpy(src.read(i, fields=["depth"])["depth"])[None], torch.from_numpy(src.K[i]))
                  for i in range(len(src))]
    with torch.no_grad():
        normals_unfold_reference(*frames[0], window=9)  # warm-up
        start, start_cpu = time.perf_counter(), time.process_time()
        for depth, K in frames:
            normals_unfold_reference(depth, K, window=9)
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    return len(frames) / wall, len(frames) / cpu


if __name__ == "__main__":
    import sys

    print(run(quick="--quick" in sys.argv))
