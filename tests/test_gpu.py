"""The normals' GPU path: the torch code that runs on CUDA agrees with the CPU path.

Without CUDA, the CUDA code path still runs on CPU tensors (``CPU_SHORTCUTS = False``: torch integral
images, masks and upsampling instead of OpenCV and numpy) and is compared with the CPU path; the tests on a
real GPU skip cleanly. Tolerance: the two compute the same float64 window sums in another order, so a
window whose admissibility test sits exactly on its threshold may go either way; at least 99.5 % of the
valid pixels agree within 0.01 deg, and the mean difference stays under 0.05 deg.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cnmprep.geometry.normals import NormalConfig, estimate_normals, normals_from_depth, window_fits
from cnmprep.synth import SynthConfig, generate_sequence

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.fixture(scope="module")
def frame():
    seq = generate_sequence(SynthConfig(seed=4, num_frames=1, width=320, height=240, color_width=320,
                                        color_height=240))
    return seq.frames[0].depth, seq.K


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Accurate small angles (atan2 of the cross and dot products: arccos of a float32 dot product cannot
    resolve less than about 0.03 deg)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def assert_agree(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> None:
    (na, va), (nb, vb) = a, b
    assert (va == vb).mean() > 0.999
    both = va & vb
    diff = angle_deg(na[both], nb[both])
    assert (diff < 0.01).mean() > 0.995, np.percentile(diff, [50, 99, 99.9])
    assert diff.mean() < 0.05


def test_cuda_code_path_on_cpu_agrees_with_the_cpu_path(frame, monkeypatch):
    depth, K = frame
    cpu = estimate_normals(depth, K, adaptive=True)
    monkeypatch.setattr(window_fits, "CPU_SHORTCUTS", False)
    torch_path = estimate_normals(depth, K, adaptive=True)
    assert cpu[1].mean() > 0.9
    assert_agree(cpu, torch_path)


@needs_cuda
def test_adaptive_normals_on_cuda_agree_with_cpu(frame):
    depth, K = frame
    assert_agree(estimate_normals(depth, K, adaptive=True), estimate_normals(depth, K, adaptive=True, device="cuda"))


@needs_cuda
def test_fixed_window_normals_on_cuda_agree_with_cpu(frame):
    depth, K = frame
    config = NormalConfig(window=9)
    cpu = normals_from_depth(torch.from_numpy(depth), torch.from_numpy(K), config=config)
    gpu = normals_from_depth(torch.from_numpy(depth).cuda(), torch.from_numpy(K).cuda(), config=config)
    torch.testing.assert_close(gpu[0].cpu(), cpu[0], atol=1e-4, rtol=0)
    assert torch.equal(gpu[1].cpu(), cpu[1])


@needs_cuda
def test_build_cnm_on_cuda_agrees_with_cpu(frame):
    from cnmprep.cnm import CnmConfig, compute_frame_cnm

    depth, K = frame
    cpu = compute_frame_cnm(depth, K, CnmConfig(), 0, device="cpu")
    gpu = compute_frame_cnm(depth, K, CnmConfig(), 0, device="cuda")
    assert abs(cpu["stats"]["planar_coverage"] - gpu["stats"]["planar_coverage"]) < 0.01
    assert abs(cpu["stats"]["num_planes"] - gpu["stats"]["num_planes"]) <= 1
