"""TSDF fusion speed at 640 x 480: our torch integrator vs Open3D's own ``VoxelBlockGrid.integrate``.

Input: the 50 real 7-Scenes RedKitchen frames (../shared/data) when present, else 30 synthetic frames of
``cnmprep.synth`` (noisy Kinect-like depth), both 640 x 480. Frames are decoded before timing; the time is
integration of every frame (block allocation included) and, separately, mesh extraction. The own
integrator runs with 1 torch thread (its default) and with torch's full thread count.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import torch

from cnmprep.fusion import FusionConfig, TsdfVolume

SEVENSCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes" / "redkitchen" / "seq-01"


def load_frames() -> tuple[str, list[dict]]:
    """(description, frames with depth (480, 640) float32 m, color uint8 RGB, K, pose)."""
    if SEVENSCENES.is_dir():
        K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
        frames = []
        for depth_path in sorted(SEVENSCENES.glob("frame-*.depth.png")):
            stem = depth_path.name.removesuffix(".depth.png")
            raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
            depth = np.where((raw > 0) & (raw < 65535), raw / 1000.0, 0).astype(np.float32)
            color = cv2.cvtColor(cv2.imread(str(SEVENSCENES / f"{stem}.color.png")), cv2.COLOR_BGR2RGB)
            pose = np.loadtxt(SEVENSCENES / f"{stem}.pose.txt")
            frames.append({"depth": depth, "color": color, "K": K, "pose": pose})
        return f"{len(frames)} real 7-Scenes frames", frames
    from cnmprep.synth import SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(seed=0, num_frames=30, width=640, height=480))
    frames = [{"depth": f.depth, "color": f.color, "K": seq.K, "pose": f.cam_to_world}
              for f in seq.frames if f.pose_valid]
    return f"{len(frames)} synthetic frames", frames


def fuse_timed(frames: list[dict], config: FusionConfig) -> tuple[float, float, int]:
    """(integration seconds, extraction seconds, vertices)."""
    volume = TsdfVolume(config)
    start = time.perf_counter()
    for fr in frames:
        volume.integrate(fr["depth"], fr["K"], fr["pose"], color=fr["color"])
    integrate = time.perf_counter() - start
    start = time.perf_counter()
    mesh = volume.extract_mesh()
    return integrate, time.perf_counter() - start, len(mesh.vertices)


def run(quick: bool = False) -> str:
    what, frames = load_frames()
    repeats = 1 if quick else 3
    lines = [f"### TSDF fusion, 640x480, {what} (torch threads {torch.get_num_threads()}, CPU, shared machine)",
             "", "| voxel | integrator | frames/s | extract s | vertices | speed vs Open3D |",
             "| --- | --- | ---: | ---: | ---: | ---: |"]
    threads = torch.get_num_threads()
    for voxel in (0.01, 0.02):
        results = {}
        for backend, torch_threads in (("open3d", None), ("torch", threads), ("torch1", 1)):
            config = FusionConfig(voxel_size=voxel, backend=backend.removesuffix("1"), torch_threads=torch_threads)
            results[backend] = min(fuse_timed(frames, config) for _ in range(repeats))
        base_fps = len(frames) / results["open3d"][0]
        for backend, label in (("open3d", "Open3D integrate (baseline, masks only)"),
                               ("torch", f"own torch, {threads} threads (per-pixel weights)"),
                               ("torch1", "own torch, 1 thread, the default (per-pixel weights)")):
            integ, extract, verts = results[backend]
            fps = len(frames) / integ
            lines.append(f"| {voxel * 100:g} cm | {label} | {fps:.1f} | {extract:.2f} | {verts} "
                         f"| {fps / base_fps:.2f}x |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
