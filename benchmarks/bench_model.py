"""Benchmark of the model's hot paths, each against its baseline in the same run.

* Cost volume construction (256 x 192, 64 planes, batch 4, 2 sources): one batched ``grid_sample`` vs the
  per-plane loop of the same maths.
* Differentiable normals of the loss, forward + backward (256 x 192, batch 4, window 9): the shared box-filter
  implementation vs the release's unfold formulation (ms, peak memory, equal values).
* Full-width CNMNet at 256 x 192 with 2 sources, batch 1: forward (eval) and forward + backward (train), vs the
  same network fed by the per-plane-loop sweep.

Runs on CUDA when available (timings synchronised, peak memory from the CUDA allocator), else on CPU (peak
memory = growth of the peak resident set, each normals measurement in a fresh interpreter).
"""

from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

from cnmnet.costvolume import PlaneSweepConfig, build_cost_volume, build_cost_volume_loop, relative_poses
from cnmnet.model import CNMNet, ModelConfig
from cnmprep.geometry.normals import normals_from_depth, normals_unfold_reference

WIDTH, HEIGHT = 256, 192


def _device() -> torch.device:
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time_ms(fn, repeats: int, device: torch.device) -> float:
    fn()  # warm-up
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return 1000 * sorted(times)[len(times) // 2]


def _intrinsics(batch: int, device: torch.device) -> torch.Tensor:
    K = torch.tensor([[0.9 * WIDTH, 0, WIDTH / 2], [0, 0.9 * WIDTH, HEIGHT / 2], [0, 0, 1.0]], device=device)
    return K.expand(batch, 3, 3).contiguous()


def _window(batch: int, device: torch.device, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    ref = torch.randn(batch, 3, HEIGHT, WIDTH, generator=generator).to(device)
    src = torch.randn(batch, 2, 3, HEIGHT, WIDTH, generator=generator).to(device)
    ref_pose = torch.eye(4, dtype=torch.float64).expand(batch, 4, 4).clone()
    src_pose = torch.eye(4, dtype=torch.float64).expand(batch, 2, 4, 4).clone()
    angle = 0.03
    src_pose[:, :, :3, :3] = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0],
                                           [-math.sin(angle), 0, math.cos(angle)]], dtype=torch.float64)
    src_pose[:, 0, 0, 3], src_pose[:, 1, 0, 3] = 0.1, -0.1
    return ref, src, _intrinsics(batch, device), ref_pose.to(device), src_pose.to(device)


def _scene_depth(batch: int, device: torch.device) -> torch.Tensor:
    """A room-like depth map (metres): a slanted wall, a box in front of it (depth edges), smooth ripples."""
    v, u = torch.meshgrid(torch.arange(HEIGHT, dtype=torch.float32), torch.arange(WIDTH, dtype=torch.float32),
                          indexing="ij")
    wall = 3.0 + 0.004 * u + 0.1 * torch.sin(v / 17.0)
    box = (u > 80) & (u < 160) & (v > 60) & (v < 150)
    depth = torch.where(box, 1.6 + 0.002 * v, wall)
    return torch.stack([depth * (1 + 0.02 * b) for b in range(batch)]).to(device)


def _normals_step(kind: str, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    x = depth.clone().requires_grad_(True)
    if kind == "unfold":
        normals = normals_unfold_reference(x, K, window=9)
    else:
        normals, _ = normals_from_depth(x, K, window=9, fit=kind)
    (normals * torch.linspace(0, 1, 3, device=x.device)[None, :, None, None]).sum().backward()
    return normals.detach()


def _measure_normals(kind: str, repeats: int) -> tuple[float, float]:
    """(median ms, peak MiB) of one forward + backward; run in a fresh process on CPU for the memory."""
    device = _device()
    depth, K = _scene_depth(4, device), _intrinsics(4, device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        ms = _time_ms(lambda: _normals_step(kind, depth, K), repeats, device)
        return ms, (torch.cuda.max_memory_allocated() - base) / 2**20
    before = _rss_mib()
    ms = _time_ms(lambda: _normals_step(kind, depth, K), repeats, device)
    return ms, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - before


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _normals_in_fresh_process(kind: str, repeats: int) -> tuple[float, float]:
    """:func:`_measure_normals` in a new interpreter on CPU (peak RSS is per process); in-process on CUDA."""
    if _device().type == "cuda":
        return _measure_normals(kind, repeats)
    root = Path(__file__).resolve().parents[1]
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); from benchmarks.bench_model import _measure_normals; "
            "print(json.dumps(_measure_normals(sys.argv[2], int(sys.argv[3]))))")
    done = subprocess.run([sys.executable, "-c", code, str(root), kind, str(repeats)], capture_output=True,
                          text=True, check=True)
    ms, mib = json.loads(done.stdout.strip().splitlines()[-1])
    return ms, mib


def _release_style_forward(model: CNMNet, ref, src, K, ref_pose, src_pose) -> torch.Tensor:
    """The same network fed by the per-plane-loop sweep (how the release builds its cost volume)."""
    costs = build_cost_volume_loop(ref, src, K, K, relative_poses(ref_pose, src_pose), model.config.sweep)
    (d1, *_), f1 = model.depth_net(torch.cat([ref, costs[:, 0]], 1))
    (d2, *_), f2 = model.depth_net(torch.cat([ref, costs[:, 1]], 1))
    idepth, _ = model.refine_net(torch.cat([d1, d2, (d1 - d2).abs(), f1 + f2], 1))
    return idepth


def run(quick: bool = False) -> str:
    """Measure and return a markdown table (title line first). ``quick`` lowers repetitions only."""
    device = _device()
    threads = torch.get_num_threads()
    rows = []

    ref, src, K, ref_pose, src_pose = _window(4, device)
    rel = relative_poses(ref_pose, src_pose)
    config = PlaneSweepConfig()
    with torch.no_grad():
        batched = build_cost_volume(ref, src, K, K, rel, config)
        looped = build_cost_volume_loop(ref, src, K, K, rel, config)
        max_diff = (batched - looped).abs().max().item()
        repeats = 2 if quick else 5
        t_batched = _time_ms(lambda: build_cost_volume(ref, src, K, K, rel, config), repeats, device)
        t_loop = _time_ms(lambda: build_cost_volume_loop(ref, src, K, K, rel, config), repeats, device)
    rows.append(("cost volume 256x192, D=64, batch 4, 2 sources", f"{t_batched:.1f} ms", f"{t_loop:.1f} ms",
                 f"{t_loop / t_batched:.2f}x", f"max abs diff {max_diff:.1e}"))
    del batched, looped, ref, src

    depth, Kn = _scene_depth(4, device), _intrinsics(4, device)
    ours = _normals_step("release", depth, Kn)
    reference = _normals_step("unfold", depth, Kn)
    _, valid = normals_from_depth(depth, Kn, window=9)
    release_diff = (ours - reference).abs().amax(dim=1)[valid].max().item()
    repeats = 2 if quick else 5
    results = {kind: _normals_in_fresh_process(kind, repeats) for kind in ("ray", "release", "unfold")}
    for kind in ("release", "ray"):
        ms, mib = results[kind]
        note = (f"max abs diff vs unfold {release_diff:.1e} (valid pixels)" if kind == "release"
                else "ML fit along rays (differs from the release's algebraic fit by design)")
        rows.append((f"normals fwd+bwd 256x192, batch 4, fit={kind} / unfold", f"{ms:.1f} ms, {mib:.0f} MiB",
                     f"{results['unfold'][0]:.1f} ms, {results['unfold'][1]:.0f} MiB",
                     f"{results['unfold'][0] / ms:.1f}x time, {results['unfold'][1] / max(mib, 1.0):.1f}x memory",
                     note))

    torch.manual_seed(0)
    model = CNMNet(ModelConfig()).to(device)
    ref, src, K, ref_pose, src_pose = _window(1, device, seed=1)
    repeats = 1 if quick else 3
    model.eval()
    with torch.no_grad():
        t_forward = _time_ms(lambda: model(ref, src, K, ref_pose, src_pose), repeats, device)
        t_forward_loop = _time_ms(lambda: _release_style_forward(model, ref, src, K, ref_pose, src_pose), repeats,
                                  device)
    rows.append(("CNMNet full width forward, 256x192, 2 sources, batch 1", f"{t_forward:.0f} ms",
                 f"{t_forward_loop:.0f} ms", f"{t_forward_loop / t_forward:.2f}x", "baseline: per-plane-loop sweep"))
    model.train()

    def step(forward):
        model.zero_grad(set_to_none=True)
        out = forward()
        idepth = out.idepth if hasattr(out, "idepth") else out
        idepth.mean().backward()

    t_train = _time_ms(lambda: step(lambda: model(ref, src, K, ref_pose, src_pose)), repeats, device)
    t_train_loop = _time_ms(lambda: step(lambda: _release_style_forward(model, ref, src, K, ref_pose, src_pose)),
                            repeats, device)
    rows.append(("CNMNet full width forward+backward, 256x192, 2 sources, batch 1", f"{t_train:.0f} ms",
                 f"{t_train_loop:.0f} ms", f"{t_train_loop / t_train:.2f}x", "train mode, loss = mean idepth"))

    where = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {threads} torch threads"
    lines = [f"## Model: cost volume, normals in the loss, CNMNet forward ({where})", "",
             "| what | ours | baseline | ratio | note |", "| --- | --- | --- | --- | --- |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(run())
