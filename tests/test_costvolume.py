"""Plane-sweep cost volume: plane placement, the release's pixel convention, true-depth minimum, batched == loop."""

from __future__ import annotations

import math

import pytest
import torch

from cnmnet.costvolume import (
    PlaneSweepConfig,
    build_cost_volume,
    build_cost_volume_loop,
    plane_depths,
    relative_poses,
    sampling_grid,
)
from cnmprep.errors import InputError

W, H, F_PX = 64, 48, 60.0


def _K(batch: int = 1) -> torch.Tensor:
    K = torch.tensor([[F_PX, 0.0, (W - 1) / 2], [0.0, F_PX, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return K.expand(batch, 3, 3).clone()


def _texture(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Smooth, non-periodic-looking RGB texture on the plane (world metres) -> (3, ...)."""
    two_pi = 2 * math.pi
    r = torch.sin(two_pi * x / 0.23) + 0.6 * torch.sin(two_pi * (x + 0.4 * y) / 0.41 + 0.3)
    g = torch.cos(two_pi * x / 0.31 + 1.0) + 0.5 * torch.sin(two_pi * y / 0.19)
    b = torch.sin(two_pi * (0.7 * x - y) / 0.53) + 0.4 * torch.cos(two_pi * x / 0.13)
    return torch.stack([r, g, b])


def _render_plane(z: float, cam_x: float, pixel_offset: float) -> torch.Tensor:
    """(3, H, W) image of the fronto-parallel plane Z = z seen by a camera at (cam_x, 0, 0), no rotation.

    ``pixel_offset`` is where pixel index i sits in continuous image coordinates (0 for the pixel-centre
    convention, 0.5 for the one the release's normalisation assumes for sampled images).
    """
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                          indexing="ij")
    x = (u + pixel_offset - (W - 1) / 2) / F_PX * z + cam_x
    y = (v + pixel_offset - (H - 1) / 2) / F_PX * z
    return _texture(x, y).float()


def _stereo_pair(plane_index: int, baseline: float, pixel_offset: float, config: PlaneSweepConfig):
    z = float(plane_depths(config, dtype=torch.float64)[plane_index])
    ref = _render_plane(z, 0.0, 0.0)[None]
    src = _render_plane(z, baseline, pixel_offset)[None, None]
    ref_pose = torch.eye(4, dtype=torch.float64)[None]
    src_pose = torch.eye(4, dtype=torch.float64)[None, None].clone()
    src_pose[0, 0, 0, 3] = baseline
    return ref, src, relative_poses(ref_pose, src_pose).float(), z


def test_plane_depths_are_the_release_planes():
    depths = plane_depths(PlaneSweepConfig(), dtype=torch.float64)
    assert depths.shape == (64,)
    assert depths[0].item() == pytest.approx(10.0)
    assert depths[63].item() == pytest.approx(1 / 3.0)
    assert depths[1].item() == pytest.approx(1 / (0.1 + 2.9 / 63))
    inverse_steps = torch.diff(1 / depths)
    assert torch.allclose(inverse_steps, torch.full_like(inverse_steps, 2.9 / 63))


def test_relative_pose_is_inverse_source_times_reference():
    ref = torch.eye(4, dtype=torch.float64)[None].clone()
    ref[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    src = torch.eye(4, dtype=torch.float64)[None, None].clone()
    src[0, 0, :3, 3] = torch.tensor([1.5, 2.0, 3.0])
    rel = relative_poses(ref, src)
    # a point at the reference camera's origin is 0.5 m to the left (-x) of the source camera
    assert torch.allclose(rel[0, 0] @ torch.tensor([0.0, 0, 0, 1], dtype=torch.float64),
                          torch.tensor([-0.5, 0, 0, 1], dtype=torch.float64))


def test_identity_pose_grid_uses_the_release_normalisation():
    K = torch.tensor([[[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]]])
    rel = torch.eye(4)[None, None]
    depths = torch.tensor([2.0])
    grid = sampling_grid(K, K[:, None], rel, depths, height=6, width=8, pixel_convention="release")
    assert grid.shape == (1, 1, 1, 6, 8, 2)
    # (x - W/2) / (W/2) at integer x, up to the 1e-6 guard of the perspective division
    assert grid[0, 0, 0, 0, 0].tolist() == pytest.approx([-1.0, -1.0], abs=1e-5)
    assert grid[0, 0, 0, 3, 4].tolist() == pytest.approx([0.0, 0.0], abs=1e-5)
    assert grid[0, 0, 0, 5, 7].tolist() == pytest.approx([0.75, 2 / 3], abs=1e-5)
    centred = sampling_grid(K, K[:, None], rel, depths, height=6, width=8, pixel_convention="centred")
    assert centred[0, 0, 0, 0, 0].tolist() == pytest.approx([-0.875, -5 / 6], abs=1e-5)


@pytest.mark.parametrize("convention, pixel_offset", [("centred", 0.0), ("release", 0.5)])
def test_minimum_cost_at_the_true_plane(convention, pixel_offset):
    config = PlaneSweepConfig(pixel_convention=convention)
    plane = 10
    ref, src, rel, z = _stereo_pair(plane, baseline=0.5, pixel_offset=pixel_offset, config=config)
    cost = build_cost_volume(ref, src, _K(), _K()[:, None], rel, config)[0, 0]  # (D, H, W)
    assert cost.shape == (64, H, W)
    disparity = F_PX * 0.5 / z  # pixels: the source sees the plane shifted left by this much
    visible = torch.zeros(H, W, dtype=torch.bool)
    visible[2:-2, int(math.ceil(disparity)) + 2:-2] = True
    best = cost.argmin(dim=0)
    assert (best[visible] == plane).float().mean().item() > 0.97
    assert cost[plane][visible].max().item() < 0.3  # bilinear interpolation of the texture, not misalignment
    assert cost[plane - 1][visible].mean().item() > 10 * cost[plane][visible].mean().item()


def test_release_convention_is_half_a_pixel_off_centred_images():
    mean_costs = {}
    for convention in ("release", "centred"):
        config = PlaneSweepConfig(pixel_convention=convention)
        ref, src, rel, _ = _stereo_pair(10, baseline=0.5, pixel_offset=0.0, config=config)
        cost = build_cost_volume(ref, src, _K(), _K(), rel, config)[0, 0]
        mean_costs[convention] = cost[10, 4:-4, 24:-4].mean().item()
    assert mean_costs["release"] > 4 * mean_costs["centred"]  # the release samples at x - 0.5, not at x


def test_batched_equals_the_per_plane_loop():
    generator = torch.Generator().manual_seed(0)
    b, s = 2, 3
    ref = torch.randn(b, 3, 32, 40, generator=generator)
    src = torch.randn(b, s, 3, 32, 40, generator=generator)
    K = torch.tensor([[[40.0, 0, 20], [0, 40.0, 16], [0, 0, 1]]]).expand(b, 3, 3)
    angle = 0.05
    rot = torch.tensor([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
    rel = torch.eye(4).repeat(b, s, 1, 1)
    rel[:, :, :3, :3] = rot
    rel[:, :, :3, 3] = torch.randn(b, s, 3, generator=generator) * 0.2
    config = PlaneSweepConfig(num_planes=16)
    batched = build_cost_volume(ref, src, K, K, rel, config)
    looped = build_cost_volume_loop(ref, src, K, K, rel, config)
    assert batched.shape == (b, s, 16, 32, 40)
    assert torch.allclose(batched, looped, atol=1e-5)


def test_bad_inputs_raise_input_error():
    ref = torch.zeros(1, 3, 8, 8)
    src = torch.zeros(1, 2, 3, 8, 8)
    K = _K()
    rel = torch.eye(4).repeat(1, 2, 1, 1)
    with pytest.raises(InputError, match="src_images: expected shape"):
        build_cost_volume(ref, torch.zeros(1, 2, 3, 8, 9), K, K, rel)
    with pytest.raises(InputError, match="src_from_ref: expected shape"):
        build_cost_volume(ref, src, K, K, torch.eye(4)[None, None])
    with pytest.raises(InputError, match="K_src"):
        build_cost_volume(ref, src, K, torch.zeros(1, 3, 3, 3), rel)
    bad_pose = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    bad_pose[0, 1] = float("nan")
    with pytest.raises(InputError, match="invalid pose"):
        relative_poses(torch.eye(4, dtype=torch.float64)[None], bad_pose)
    with pytest.raises(InputError, match="num_planes"):
        PlaneSweepConfig(num_planes=1)
    with pytest.raises(InputError, match="pixel_convention"):
        PlaneSweepConfig(pixel_convention="opengl")
