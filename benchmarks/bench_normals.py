"""Local normals from depth: the box-sum implementation against the release's unfold formulation.

Measures, on one core (``torch.set_num_threads(1)``, ``cv2.setNumThreads(1)``) and a noisy synthetic
640x480 frame: ms per frame of the fixed 9x9 window (default inverse-depth fit and the release-equivalent fit) against
:func:`~cnmprep.geometry.normals.normals_unfold_reference`, their median angle difference, the peak memory
of each (resident-set growth measured in a fresh subprocess: tracemalloc does not see torch), the
adaptive window, the closed-form 3x3 eigen solver against batched ``torch.linalg.eigh``, and
forward + backward at 256x192, batch 4 (the training loss's case).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from cnmprep.geometry.normals import camera_space as normals_module
from cnmprep.geometry.normals import normals_from_depth, normals_unfold_reference
from cnmprep.geometry.normals import primitives as normal_primitives


def synthetic_frame(width: int = 640, height: int = 480, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(H, W) float32 noisy depth and (3, 3) float64 intrinsics of a synthetic room (Kinect noise, holes)."""
    from cnmprep.geometry.camera import scale_intrinsics
    from cnmprep.synth import SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(seed=seed, num_frames=1))
    depth, K = seq.frames[0].depth, seq.K
    if (width, height) != (depth.shape[1], depth.shape[0]):
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
        K = scale_intrinsics(K, (seq.frames[0].depth.shape[1], seq.frames[0].depth.shape[0]), (width, height))
    return torch.from_numpy(np.ascontiguousarray(depth)), torch.from_numpy(K)


def median_ms(fn: Callable[[], object], reps: int, warmup: int = 1) -> tuple[float, float]:
    """Median (wall ms, CPU ms of this thread) of ``reps`` calls. On a shared machine the CPU time is the
    steadier measure of the work done (torch runs single-threaded here, on the calling thread)."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(reps):
        start, start_cpu = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - start_cpu)
        wall.append(time.perf_counter() - start)
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def angle_difference_deg(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    cos = (a.double() * b.double()).sum(dim=-3).clamp(-1, 1)
    return np.degrees(torch.arccos(cos)[mask].numpy())


def _peak_child(method: str, frame_file: str) -> None:
    """Subprocess body: print the peak resident-set growth (MB) of one call of ``method`` on the saved frame."""
    import resource

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    data = np.load(frame_file)
    depth, K = torch.from_numpy(data["depth"]), torch.from_numpy(data["K"])
    calls = {"fixed": lambda: normals_from_depth(depth, K, window=9),
             "release": lambda: normals_from_depth(depth, K, window=9, fit="release"),
             "adaptive": lambda: normals_from_depth(depth, K, adaptive=True),
             "unfold": lambda: normals_unfold_reference(depth[None], K, window=9)}
    page_mb = resource.getpagesize() / 2 ** 20

    def resident_mb() -> float:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * page_mb

    before = resident_mb()
    peak = [before]
    done = threading.Event()

    def sample() -> None:  # the resident set is polled: ru_maxrss would include the import-time peak
        while not done.is_set():
            peak[0] = max(peak[0], resident_mb())
            time.sleep(0.0005)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    with torch.no_grad():
        calls[method]()
    done.set()
    sampler.join()
    print(json.dumps({"peak_mb": max(peak[0] - before, 0.0)}))


def peak_mb(method: str, depth: torch.Tensor, K: torch.Tensor) -> float:
    """Peak resident-set growth (MB) of one call on (depth, K), measured in a fresh interpreter."""
    with tempfile.TemporaryDirectory() as tmp:
        frame_file = str(Path(tmp) / "frame.npz")
        np.savez(frame_file, depth=depth.numpy(), K=K.numpy())
        out = subprocess.run([sys.executable, "-m", "benchmarks.bench_normals", "--peak", method, frame_file],
                             capture_output=True, text=True, check=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1])["peak_mb"])


def forward_backward_timing(batch: int = 4, height: int = 192, width: int = 256, reps: int = 3,
                            fit: str = "inverse_depth") -> dict[str, float]:
    """ms of forward + backward of a normal loss through ours and through the unfold formulation.

    Returns ``{"ours_ms", "unfold_ms", "ratio", "median_diff_deg", "release_max_diff"}`` (CPU ms); the last
    is the largest absolute difference between ``fit="release"`` normals and the unfold's on valid pixels.
    """
    depth, K = synthetic_frame(width, height)
    depth = depth[None].repeat(batch, 1, 1) * torch.linspace(0.9, 1.1, batch)[:, None, None]
    noise = torch.randn(batch, 3, height, width, generator=torch.Generator().manual_seed(0))
    target = torch.nn.functional.normalize(noise, dim=1)

    def step(fn):
        d = depth.clone().requires_grad_(True)
        loss = -(fn(d) * target).sum(dim=1).mean()
        loss.backward()
        return d.grad

    ours = lambda d: normals_from_depth(d, K, window=9, fit=fit)[0]  # noqa: E731
    unfold = lambda d: normals_unfold_reference(d, K, window=9)  # noqa: E731
    ours_ms = median_ms(lambda: step(ours), reps)[1]
    unfold_ms = median_ms(lambda: step(unfold), max(1, reps // 2))[1]
    with torch.no_grad():
        n_ours, valid = normals_from_depth(depth, K, window=9, fit=fit)
        n_release, _ = normals_from_depth(depth, K, window=9, fit="release")
        n_unfold = normals_unfold_reference(depth, K, window=9)
    mask = valid
    return {"ours_ms": ours_ms, "unfold_ms": unfold_ms, "ratio": unfold_ms / ours_ms,
            "median_diff_deg": float(np.median(angle_difference_deg(n_ours, n_unfold, mask))),
            "release_max_diff": float((n_release - n_unfold).abs().amax(dim=1)[mask].max())}


def eigen_solver_timing(depth: torch.Tensor, K: torch.Tensor, reps: int) -> tuple[float, float, float]:
    """ms of the closed-form smallest-eigenvector solver and of torch.linalg.eigh on the same 640x480
    covariances, and the 99th percentile of their angle difference (deg) over well-defined windows."""
    z = depth.double()[None]
    valid = z > 0
    ru, rv = normal_primitives._rays(K[None], z.shape[1], z.shape[2], torch.float64, z.device)
    integral = normals_module._integral(normals_module._moments(z, ru, rv, valid.double()), 4)
    _, _, cov, enough = normals_module._covariance(normals_module._box(integral, 4, z.shape[1], z.shape[2], 9), 6)
    c00, c01, c02, c11, c12, c22 = cov
    matrices = torch.stack([torch.stack([c00, c01, c02], -1), torch.stack([c01, c11, c12], -1),
                            torch.stack([c02, c12, c22], -1)], -1)[0][enough[0]]
    closed_ms = median_ms(lambda: normals_module._smallest_eigvec(cov), reps)[1]
    eigh_ms = median_ms(lambda: torch.linalg.eigh(matrices), max(1, reps // 2))[1]
    closed, ok = normals_module._smallest_eigvec(cov)
    ref = torch.linalg.eigh(matrices)[1][..., 0]
    ours = closed[0].permute(1, 2, 0)[enough[0]]
    cos = (ours * ref).sum(-1).abs().clamp(max=1)
    good = ok[0][enough[0]]
    return closed_ms, eigh_ms, float(np.percentile(np.degrees(torch.arccos(cos[good]).numpy()), 99))


def _cuda_rows(depth: torch.Tensor, K: torch.Tensor, reps: int) -> list[str]:
    """Frames/s of the adaptive and fixed-window normals on CUDA (only where torch sees a GPU)."""
    if not torch.cuda.is_available():
        return ["", "No CUDA device here: the GPU rows are measured only where torch sees one."]
    d, k = depth.cuda(), K.cuda()
    rows = ["", f"| on {torch.cuda.get_device_name()} (640x480) | ms per frame | frames/s |", "| --- | --- | --- |"]
    for name, kwargs in (("adaptive window (ground truth)", {"adaptive": True}), ("fixed 9x9", {"window": 9})):
        def call(kwargs=kwargs):
            normals_from_depth(d, k, **kwargs)
            torch.cuda.synchronize()
        ms = median_ms(call, max(3, reps), warmup=2)[0]
        rows.append(f"| {name} | {ms:.2f} | {1e3 / ms:.0f} |")
    return rows


def run(quick: bool = False) -> str:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)  # the CPU kernel of the window sums is OpenCV's: one core means its pool too
    reps = 3 if quick else 10
    depth, K = synthetic_frame()
    with torch.no_grad():
        fixed_ms = median_ms(lambda: normals_from_depth(depth, K, window=9), reps)
        release_ms = median_ms(lambda: normals_from_depth(depth, K, window=9, fit="release"), reps)
        gated_ms = median_ms(lambda: normals_from_depth(depth, K, window=9, edge_threshold=0.01), reps)
        adaptive_ms = median_ms(lambda: normals_from_depth(depth, K, adaptive=True), max(1, reps // 3))
        unfold_ms = median_ms(lambda: normals_unfold_reference(depth[None], K, window=9), 1 if quick else 3)
        ours, valid = normals_from_depth(depth, K, window=9)
        release, _ = normals_from_depth(depth, K, window=9, fit="release")
        unfold = normals_unfold_reference(depth[None], K, window=9)[0]
    gpu_rows = _cuda_rows(depth, K, reps)
    diff_default = np.median(angle_difference_deg(ours, unfold, valid))
    diff_release = np.median(angle_difference_deg(release, unfold, valid))
    peaks = {m: peak_mb(m, depth, K) for m in ("fixed", "release", "adaptive", "unfold")}
    closed_ms, eigh_ms, eig_diff = eigen_solver_timing(depth, K, reps)
    fb = forward_backward_timing(reps=2 if quick else 5)
    unfold_cpu = unfold_ms[1]

    def row(name: str, ms: tuple[float, float], diff: str, peak: str) -> str:
        return f"| {name} | {ms[0]:.1f} | {ms[1]:.1f} | {unfold_cpu / ms[1]:.0f}x | {diff} | {peak} |"

    rows = [
        "## Local normals from depth (640x480 noisy synthetic frame, 1 core)",
        "",
        "Measured on the shared 2-core machine while other jobs ran: wall times are inflated by waiting for",
        "the CPU; the ratio uses CPU time of the computing thread, both methods in the same run.",
        "",
        "| method | wall ms | CPU ms | vs unfold (CPU) | median diff vs unfold (deg) | peak MB |",
        "| --- | --- | --- | --- | --- | --- |",
        row("unfold baseline (release formulation, k=9)", unfold_ms, "0", f"{peaks['unfold']:.0f}"),
        row("separable window sums, k=9, inverse-depth fit (default)", fixed_ms, f"{diff_default:.3f}",
            f"{peaks['fixed']:.0f}"),
        row("integral images, k=9, release fit (same equations)", release_ms, f"{diff_release:.4f}",
            f"{peaks['release']:.0f}"),
        row("separable window sums, k=9, with depth-edge gate", gated_ms, "-", "-"),
        row("adaptive window (ground truth)", adaptive_ms, "-", f"{peaks['adaptive']:.0f}"),
        *gpu_rows,
        "",
        "| 3x3 smallest eigenvector, 640x480 windows | CPU ms | ratio |",
        "| --- | --- | --- |",
        f"| torch.linalg.eigh (batched LAPACK) | {eigh_ms:.0f} | 1.0x |",
        f"| closed-form adjugate inverse iteration | {closed_ms:.1f} | {eigh_ms / closed_ms:.0f}x "
        f"(99th percentile diff {eig_diff:.3f} deg) |",
        "",
        "| forward + backward, 256x192, batch 4 | CPU ms | ratio | median diff (deg) |",
        "| --- | --- | --- | --- |",
        f"| unfold baseline | {fb['unfold_ms']:.0f} | 1.0x | 0 |",
        f"| separable window sums (default fit) | {fb['ours_ms']:.0f} | {fb['ratio']:.0f}x "
        f"| {fb['median_diff_deg']:.3f} |",
        "",
        f"release fit vs unfold, largest normal component difference on valid pixels: "
        f"{fb['release_max_diff']:.2e}",
    ]
    return "\n".join(rows)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--peak":
        _peak_child(sys.argv[2], sys.argv[3])
    else:
        print(run(quick="--quick" in sys.argv))
