"""Benchmark of the model's hot paths, each against its baseline in the same run.

* Cost volume construction (256 x 192, 64 planes, batch 4, 2 sources): one batched ``grid_sample`` vs the
  per-plane loop of the same maths.
* Differentiable normals of the loss, forward + backward (256 x 192, batch 4, window 9): the shared box-filter
  implementation vs the release's unfold formulation (ms, peak memory, equal values).
* Full-width CNMNet at 256 x 192 with 2 sources, batch 1: forward (eval) and forward + backward (train), vs the
  same network fed by the per-plane-loop sweep.

Runs on CUDA when available (timings synchronised, peak memory from the CUDA allocator), else on CPU (peak
memory = growth of the peak resident set VmHWM, each normals measurement in a fresh interpreter). Times are
the best of interleaved repetitions (the machine may be shared).
"""

from __future__ import annotations

import math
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


def _time_ms(fns: dict, repeats: int, device: torch.device) -> dict[str, float]:
    """Best-of-``repeats`` wall time in ms of each callable, the candidates interleaved run by run.

    Interleaving and the minimum keep the comparison fair on a machine shared with other jobs.
    """
    for fn in fns.values():
        fn()  # warm-up
    _sync(device)
    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            _sync(device)
            best[name] = min(best[name], 1000 * (time.perf_counter() - start))
    return best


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


def _normals_peak_mib(kind: str) -> float:
    """Peak memory growth (MiB) of one forward + backward of the normals (run in a fresh process on CPU)."""
    device = _device()
    depth, K = _scene_depth(4, device), _intrinsics(4, device)
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        _normals_step(kind, depth, K)
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    with open("/proc/self/clear_refs", "w") as f:  # reset this process's peak resident set (VmHWM)
        f.write("5")
    before = _proc_status_mib("VmRSS")
    _normals_step(kind, depth, K)
    return _proc_status_mib("VmHWM") - before


def _proc_status_mib(field: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def _normals_peak_in_fresh_process(kind: str) -> float:
    """:func:`_normals_peak_mib` in a new interpreter on CPU (a clean peak); in-process on CUDA."""
    if _device().type == "cuda":
        return _normals_peak_mib(kind)
    root = Path(__file__).resolve().parents[1]
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from benchmarks.bench_model import _normals_peak_mib; "
            "print(_normals_peak_mib(sys.argv[2]))")
    done = subprocess.run([sys.executable, "-c", code, str(root), kind], capture_output=True, text=True, check=True)
    return float(done.stdout.strip().splitlines()[-1])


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

    peaks = {kind: _normals_peak_in_fresh_process(kind) for kind in ("release", "ray", "unfold")}
    depth, Kn = _scene_depth(4, device), _intrinsics(4, device)
    ours = _normals_step("release", depth, Kn)
    reference = _normals_step("unfold", depth, Kn)
    _, valid = normals_from_depth(depth, Kn, window=9)
    difference = (ours - reference).abs().amax(dim=1)[valid]
    kinds = ("release", "ray", "unfold")
    times = _time_ms({kind: (lambda kind=kind: _normals_step(kind, depth, Kn)) for kind in kinds},
                     2 if quick else 5, device)
    for kind in ("release", "ray"):
        note = (f"vs unfold on valid pixels: max abs diff {difference.max().item():.1e}, 99th pct "
                f"{difference.quantile(0.99).item():.1e}" if kind == "release"
                else "ML fit along rays, differs from the release's algebraic fit by design")
        rows.append((f"normals fwd+bwd 256x192, batch 4, fit={kind} / release's unfold",
                     f"{times[kind]:.1f} ms, {peaks[kind]:.0f} MiB",
                     f"{times['unfold']:.1f} ms, {peaks['unfold']:.0f} MiB",
                     f"{times['unfold'] / times[kind]:.1f}x time, "
                     f"{peaks['unfold'] / max(peaks[kind], 1.0):.1f}x memory",
                     note))
    del ours, reference

    ref, src, K, ref_pose, src_pose = _window(4, device)
    rel = relative_poses(ref_pose, src_pose)
    config = PlaneSweepConfig()
    with torch.no_grad():
        max_diff = (build_cost_volume(ref, src, K, K, rel, config)
                    - build_cost_volume_loop(ref, src, K, K, rel, config)).abs().max().item()
        times = _time_ms({"batched": lambda: build_cost_volume(ref, src, K, K, rel, config),
                          "loop": lambda: build_cost_volume_loop(ref, src, K, K, rel, config)},
                         2 if quick else 5, device)
    rows.insert(0, ("cost volume 256x192, D=64, batch 4, 2 sources: one grid_sample / per-plane loop",
                    f"{times['batched']:.1f} ms", f"{times['loop']:.1f} ms",
                    f"{times['loop'] / times['batched']:.2f}x", f"max abs diff {max_diff:.1e}"))
    del ref, src

    torch.manual_seed(0)
    model = CNMNet(ModelConfig()).to(device)
    ref, src, K, ref_pose, src_pose = _window(1, device, seed=1)
    model.eval()
    with torch.no_grad():
        times = _time_ms({"ours": lambda: model(ref, src, K, ref_pose, src_pose),
                          "loop": lambda: _release_style_forward(model, ref, src, K, ref_pose, src_pose)},
                         1 if quick else 3, device)
    rows.append(("CNMNet full width forward (eval), 256x192, 2 sources, batch 1", f"{times['ours']:.0f} ms",
                 f"{times['loop']:.0f} ms", f"{times['loop'] / times['ours']:.2f}x",
                 "baseline: same network, per-plane-loop sweep, sources one by one"))
    model.train()

    def step(forward):
        model.zero_grad(set_to_none=True)
        out = forward()
        (out.idepth if hasattr(out, "idepth") else out).mean().backward()

    times = _time_ms({"ours": lambda: step(lambda: model(ref, src, K, ref_pose, src_pose)),
                      "loop": lambda: step(lambda: _release_style_forward(model, ref, src, K, ref_pose, src_pose))},
                     1 if quick else 2, device)
    rows.append(("CNMNet full width forward+backward (train), 256x192, 2 sources, batch 1",
                 f"{times['ours']:.0f} ms", f"{times['loop']:.0f} ms", f"{times['loop'] / times['ours']:.2f}x",
                 "loss = mean refined idepth; same baseline"))

    where = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {threads} torch threads"
    lines = [f"## Model: cost volume, normals in the loss, CNMNet forward ({where})", "",
             "| what | ours | baseline | ratio | note |", "| --- | --- | --- | --- | --- |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(run())
