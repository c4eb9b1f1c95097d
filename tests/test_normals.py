"""Local normals from depth: conventions on analytic scenes, the edge gate, the adaptive window, gradients,
equality with the release's unfold formulation, and input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cnmprep.errors import InputError
from cnmprep.geometry.normals import estimate_normals, normals_from_depth, normals_unfold_reference
from cnmprep.geometry.normals import inverse_depth as normals_module

H, W, F = 48, 64, 60.0
CX, CY = (W - 1) / 2, (H - 1) / 2
K = torch.tensor([[F, 0, CX], [0, F, CY], [0, 0, 1]], dtype=torch.float64)


def rays() -> np.ndarray:
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([(u - CX) / F, (v - CY) / F, np.ones((H, W))], axis=-1)


def plane_depth(normal, d: float) -> np.ndarray:
    """(H, W) z of the plane n . X = d along each pixel's ray."""
    return d / (rays() @ np.asarray(normal, dtype=np.float64))


def angles_deg(normals_chw: torch.Tensor, expected_hw3: np.ndarray) -> np.ndarray:
    n = normals_chw.permute(1, 2, 0).double().numpy()
    return np.degrees(np.arccos(np.clip((n * expected_hw3).sum(-1), -1, 1)))


FITS = [dict(window=9), dict(window=9, fit="ray"), dict(window=9, fit="pca"), dict(window=9, fit="release"),
        dict(window=5), dict(window=9, edge_threshold=0.01), dict(adaptive=True)]


@pytest.mark.parametrize("kwargs", FITS)
def test_fronto_parallel_plane_faces_camera_exactly(kwargs):
    normals, valid = normals_from_depth(torch.full((H, W), 2.0), K, **kwargs)
    assert normals.shape == (3, H, W) and normals.dtype == torch.float32
    assert valid.shape == (H, W) and bool(valid.all())
    expected = torch.tensor([0.0, 0.0, -1.0])[:, None, None].expand(3, H, W)
    torch.testing.assert_close(normals, expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize("kwargs", FITS)
def test_plane_tilted_about_x(kwargs):
    # Floor-like plane tilted 30 deg about the x axis: n = (0, sin 30, -cos 30), n . X = -2 cos 30.
    tilt = math.radians(30)
    n = np.array([0.0, math.sin(tilt), -math.cos(tilt)])
    depth = torch.tensor(plane_depth(n, -2 * math.cos(tilt)), dtype=torch.float32)
    normals, valid = normals_from_depth(depth, K, **kwargs)
    assert bool(valid.all())
    torch.testing.assert_close(normals[:, 24, 32], torch.tensor([0.0, 0.5, -0.8660254]), atol=2e-5, rtol=0)
    # float32 output: arccos of a float32 dot product resolves ~0.01 deg near 0.
    assert angles_deg(normals, np.broadcast_to(n, (H, W, 3))).max() < 0.03


def sphere_depth(centre=(0.0, 0.0, 3.0), radius=1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth of the near side of a sphere, its outward unit normals and the ray discriminant."""
    c = np.asarray(centre)
    r = rays()
    b, a = r @ c, (r * r).sum(-1)
    disc = b * b - a * (c @ c - radius * radius)
    t = (b - np.sqrt(np.maximum(disc, 0))) / a
    depth = np.where(disc > 0, t, 0.0)
    outward = (r * t[..., None] - c) / radius
    return depth, outward, disc


@pytest.mark.parametrize("kwargs, max_median", [(dict(window=5), 0.5), (dict(window=5, fit="pca"), 0.5),
                                                (dict(window=5, fit="ray"), 0.5),
                                                (dict(adaptive=True, noise_sigma0=1e-6), 0.5)])
def test_sphere_gives_radial_normals_towards_the_camera(kwargs, max_median):
    depth, outward, disc = sphere_depth()
    normals, valid = normals_from_depth(torch.tensor(depth, dtype=torch.float32), K, **kwargs)
    inner = (disc > 0.3) & valid.numpy()
    assert inner.sum() > 800
    # The visible hemisphere's outward normal points back to the camera side: n . X < 0.
    n = normals.permute(1, 2, 0).numpy()
    points = rays() * depth[..., None]
    assert np.all((n * points).sum(-1)[inner] < 0)
    error = angles_deg(normals, outward)[inner]
    assert np.median(error) < max_median
    assert error.max() < 3.0
    assert not bool(valid[depth == 0].any())


def step_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left half: fronto-parallel plane at z = 1; right half: a plane tilted 40 deg about y, 1 m behind."""
    tilt = math.radians(40)
    right_n = np.array([math.sin(tilt), 0.0, -math.cos(tilt)])
    right = plane_depth(right_n, -2.0 * math.cos(tilt))
    depth = np.where(np.arange(W)[None, :] < W // 2, 1.0, right)
    expected = np.where((np.arange(W) < W // 2)[None, :, None], np.array([0.0, 0.0, -1.0]), right_n)
    return depth, expected, right_n


@pytest.mark.parametrize("kwargs", [dict(window=9, edge_threshold=0.01), dict(window=9, fit="ray", edge_threshold=0.01),
                                    dict(adaptive=True)])
def test_step_edge_does_not_smear(kwargs):
    depth, expected, _ = step_scene()
    normals, valid = normals_from_depth(torch.tensor(depth, dtype=torch.float32), K, **kwargs)
    assert bool(valid.all())
    error = angles_deg(normals, expected)
    # The columns right next to the step keep their own side's normal.
    next_to_step = error[:, W // 2 - 2: W // 2 + 2]
    assert next_to_step.max() < 0.05


def test_step_edge_smears_without_the_gate():
    # The same scene without the gate: the window straddles the step, so the test above can fail.
    depth, expected, _ = step_scene()
    normals, _ = normals_from_depth(torch.tensor(depth, dtype=torch.float32), K, window=9)
    assert angles_deg(normals, expected)[:, W // 2 - 2: W // 2 + 2].max() > 10


def test_adaptive_window_keeps_a_crease_sharp():
    # Floor (y = 0.5 m, normal (0, -1, 0)) meeting a back wall (z = 3 m, normal (0, 0, -1)): depth is
    # continuous across the crease, so only the residual test and the shifted windows keep it sharp.
    floor_z = np.where(rays()[..., 1] > 0, 0.5 / np.maximum(rays()[..., 1], 1e-9), np.inf)
    depth = np.minimum(3.0, floor_z)
    expected = np.where((floor_z < 3.0)[..., None], np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, -1.0]))
    depth_t = torch.tensor(depth, dtype=torch.float32)
    normals, valid = normals_from_depth(depth_t, K, adaptive=True)
    assert bool(valid.all())
    assert angles_deg(normals, expected).max() < 0.05
    fixed, _ = normals_from_depth(depth_t, K, window=9)
    assert angles_deg(fixed, expected)[30:38].max() > 30  # a fixed window rounds the crease off


def test_adaptive_window_beats_fixed_on_kinect_noise():
    tilt = math.radians(30)
    n = np.array([0.0, math.sin(tilt), -math.cos(tilt)])
    clean = plane_depth(n, -3.0 * math.cos(tilt))
    rng = np.random.default_rng(0)
    noisy = clean + rng.normal(size=clean.shape) * 1.425e-3 * clean ** 2
    depth = torch.tensor(noisy, dtype=torch.float32)
    expected = np.broadcast_to(n, (H, W, 3))
    fixed = angles_deg(normals_from_depth(depth, K, window=9)[0], expected)
    adaptive = angles_deg(normals_from_depth(depth, K, adaptive=True)[0], expected)
    assert np.mean(adaptive) < np.mean(fixed) / 2
    assert np.median(adaptive) < 3.0


def test_all_invalid_depth_gives_no_normals():
    for depth in (torch.zeros(H, W), torch.full((H, W), float("nan")), torch.full((H, W), 12.0)):
        for kwargs in FITS:
            normals, valid = normals_from_depth(depth, K, **kwargs)
            assert not bool(valid.any())
            assert bool((normals == 0).all())


def test_holes_are_invalid_and_ignored():
    depth = torch.full((H, W), 2.0)
    depth[10:14, 20:30] = 0
    normals, valid = normals_from_depth(depth, K, window=9)
    assert not bool(valid[10:14, 20:30].any())
    assert bool(valid[~(depth == 0)].all())
    torch.testing.assert_close(normals[:, 9, 25], torch.tensor([0.0, 0.0, -1.0]), atol=1e-6, rtol=0)


def test_batched_matches_single_frames_and_per_frame_intrinsics():
    depth_a = torch.full((H, W), 2.0)
    depth_b = torch.tensor(sphere_depth()[0], dtype=torch.float32)
    K2 = K.clone()
    K2[0, 0] = K2[1, 1] = 80.0
    batch_n, batch_v = normals_from_depth(torch.stack([depth_a, depth_b]), torch.stack([K, K2]))
    assert batch_n.shape == (2, 3, H, W) and batch_v.shape == (2, H, W)
    single_b = normals_from_depth(depth_b, K2)
    torch.testing.assert_close(batch_n[1], single_b[0])
    assert torch.equal(batch_v[1], single_b[1])


def test_release_fit_equals_unfold_reference():
    depth, _, _ = step_scene()
    rng = np.random.default_rng(1)
    noisy = (depth + rng.normal(size=depth.shape) * 1.425e-3 * depth ** 2).astype(np.float32)
    noisy[5:9, 5:12] = 0
    depth_t = torch.tensor(noisy)[None]
    reference = normals_unfold_reference(depth_t, K)[0]
    ours, valid = normals_from_depth(depth_t[0], K, fit="release")
    diff = angles_deg(ours, reference.permute(1, 2, 0).double().numpy())[valid.numpy()]
    assert np.median(diff) < 0.01
    assert np.percentile(diff, 99) < 0.5
    # The default inverse-depth fit weights the same equations differently (1 instead of z^2): close.
    default, valid = normals_from_depth(depth_t[0], K)
    diff = angles_deg(default, reference.permute(1, 2, 0).double().numpy())[valid.numpy()]
    assert np.median(diff) < 0.5


def test_gradients_match_unfold_reference():
    torch.manual_seed(0)
    depth = torch.tensor(plane_depth([0.2, 0.3, -0.93], -1.5), dtype=torch.float32)[None, :24, :32]
    depth = (depth + 0.003 * torch.randn_like(depth)).contiguous()
    K_small = K.clone()
    target = torch.nn.functional.normalize(torch.randn(1, 3, 24, 32), dim=1)
    grads = []
    for fn in (lambda d: normals_from_depth(d, K_small, fit="release")[0],
               lambda d: normals_unfold_reference(d, K_small)):
        d = depth.clone().requires_grad_(True)
        (fn(d) * target).sum().backward()
        grads.append(d.grad)
    rel = (grads[0] - grads[1]).norm() / grads[1].norm()
    assert rel < 1e-2


def test_fixed_window_is_differentiable_gradcheck():
    torch.manual_seed(0)
    depth = (2.0 + 0.05 * torch.rand(1, 6, 7, dtype=torch.float64)).requires_grad_(True)
    for fit in ("inverse_depth", "ray", "pca", "release"):
        assert torch.autograd.gradcheck(lambda d, fit=fit: normals_from_depth(d, K, window=3, fit=fit)[0],
                                        (depth,), eps=1e-6, atol=1e-4, rtol=1e-3)


def test_half_precision_input_is_computed_in_float32():
    depth = torch.tensor(plane_depth([0.0, 0.5, -0.8660254], -1.7), dtype=torch.float16)
    normals, valid = normals_from_depth(depth, K)
    assert normals.dtype == torch.float16 and bool(valid.all())
    torch.testing.assert_close(normals[:, 24, 32].float(), torch.tensor([0.0, 0.5, -0.8660254]), atol=2e-3, rtol=0)


def test_estimate_normals_numpy_layout():
    depth = np.full((H, W), 2.0, dtype=np.float32)
    normals, valid = estimate_normals(depth, K.numpy(), window=9)
    assert normals.shape == (H, W, 3) and normals.dtype == np.float32
    assert valid.shape == (H, W) and valid.dtype == bool
    np.testing.assert_allclose(normals[20, 30], [0, 0, -1], atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    depth = torch.tensor(sphere_depth()[0], dtype=torch.float32)
    cpu = normals_from_depth(depth, K)
    gpu = normals_from_depth(depth.cuda(), K.cuda())
    torch.testing.assert_close(gpu[0].cpu(), cpu[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("depth, K_in, window, message", [
    (torch.zeros(2, 3, 4, 5), K, 9, "expected shape (H, W) or (B, H, W), got (2, 3, 4, 5)"),
    (torch.zeros(0, 5), K, 9, "expected a non-empty frame, got shape (1, 0, 5)"),
    (torch.zeros(4, 5), torch.full((3, 3), float("nan")), 9, "expected finite intrinsics"),
    (torch.zeros(4, 5), torch.eye(4), 9, "K: expected shape (3, 3) or (B=1, 3, 3), got (4, 4)"),
    (torch.zeros(4, 5), K, 4, "window: expected an odd integer >= 3, got 4"),
    (torch.zeros(4, 5, dtype=torch.int32), K, 9, "depth: expected dtype kind in 'f', got torch.int32"),
    (np.zeros((4, 5)), K, 9, "depth: expected a torch.Tensor, got ndarray"),
])
def test_bad_inputs_raise_input_error(depth, K_in, window, message):
    with pytest.raises(InputError) as info:
        normals_from_depth(depth, K_in, window=window)
    assert message in str(info.value)


def test_bad_options_raise_input_error():
    with pytest.raises(InputError, match="fit: expected one of"):
        normals_from_depth(torch.ones(4, 5), K, fit="svd")
    with pytest.raises(InputError, match="windows: expected odd sizes"):
        normals_from_depth(torch.ones(4, 5), K, adaptive=True, windows=(4, 9))
    with pytest.raises(InputError, match="depth: expected an"):
        estimate_normals(np.zeros((2, 3, 4)), K.numpy())
    with pytest.raises(InputError, match="depth: expected a floating-point array in metres, got dtype uint16"):
        estimate_normals(np.zeros((4, 5), np.uint16), K.numpy())


@pytest.mark.parametrize("radius", [1, 4, 7])
def test_opencv_and_torch_window_sums_agree(radius):
    """The two kernels of the regression's window sums (OpenCV on CPU without gradients, shifted slices
    in torch otherwise) compute the same direct sums, zeros outside the image."""
    rng = np.random.default_rng(radius)
    depth = torch.from_numpy(rng.uniform(0.5, 4.0, (2, H, W)).astype(np.float32))
    depth[:, 10:20, 30:40] = 0
    depth[0, :, :3] = 0
    weight = (depth > 0).float()
    rho = torch.where(depth > 0, depth, 1.0).reciprocal() * weight
    fast = normals_module._regression_sums_opencv(weight, rho, radius)
    with torch.enable_grad():
        slices = normals_module._regression_sums(weight.requires_grad_(True), rho, radius)
    assert len(fast) == len(slices) == 9
    for a, b in zip(fast, slices):
        assert a.shape == b.shape == (2, H, W) and a.dtype == torch.float32
        torch.testing.assert_close(a, b.detach(), rtol=1e-6, atol=1e-4)
    # one literal value: the plain box sum of the validity at an interior, fully valid pixel
    assert float(fast[0][1, 24, 10]) == (2 * radius + 1) ** 2


def test_cpu_fast_path_gives_the_same_normals_as_the_differentiable_path():
    depth = torch.from_numpy(plane_depth([0.3, -0.2, -0.93], -2.0).astype(np.float32))
    depth[5:9, 5:12] = 0
    with torch.no_grad():
        fast, fast_valid = normals_from_depth(depth, K, window=9)
    slow, slow_valid = normals_from_depth(depth.clone().requires_grad_(True), K, window=9)
    assert torch.equal(fast_valid, slow_valid)
    torch.testing.assert_close(fast, slow.detach(), rtol=0, atol=1e-4)  # float32 summation order


def test_normal_config_is_frozen_validated_and_overridable():
    import dataclasses

    from cnmprep.geometry.normals import NormalConfig

    config = NormalConfig(adaptive=True, windows=(9, 5, 9))
    assert config.windows == (5, 9) and config.to_dict()["windows"] == [5, 9]
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.window = 5
    depth = torch.from_numpy(plane_depth([0.0, 0.0, -1.0], -2.0).astype(np.float32))
    by_config = normals_from_depth(depth, K, config=NormalConfig(window=5))
    by_keyword = normals_from_depth(depth, K, window=5)
    assert torch.equal(by_config[0], by_keyword[0])
    override = normals_from_depth(depth, K, config=NormalConfig(window=5), window=7)
    assert torch.equal(override[0], normals_from_depth(depth, K, window=7)[0])
    with pytest.raises(InputError, match=r"unknown normal option\(s\) \['windw'\]"):
        normals_from_depth(depth, K, windw=5)
    with pytest.raises(InputError, match="the adaptive estimator fits inverse depth"):
        NormalConfig(adaptive=True, fit="ray")
    with pytest.raises(InputError, match="min_depth, max_depth"):
        NormalConfig(min_depth=3.0, max_depth=2.0)
    with pytest.raises(InputError, match="config: expected a NormalConfig"):
        normals_from_depth(depth, K, config={"window": 5})
