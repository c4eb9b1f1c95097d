"""Losses: literal values of both forms, normal loss minimal at the true plane, gradients, toy training, P."""

from __future__ import annotations

import pytest
import torch

from cnmnet.losses import LossConfig, depth_l1, depthnet_loss, normal_loss, refinement_terms, refinenet_loss
from cnmnet.model import CNMNet, CNMNetOutput, ModelConfig
from cnmprep.errors import InputError

SIZE = 32


def _K(batch: int = 1, size: int = SIZE) -> torch.Tensor:
    f = 0.9 * size
    return torch.tensor([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]]).expand(batch, 3, 3).clone()


def _plane(normal=(0.3, -0.2, -1.0), offset=-1.5, size: int = SIZE) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth (1, H, W) of the plane n . X = offset (n facing the camera) and its (1, 3, H, W) unit normals."""
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    v, u = torch.meshgrid(torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64),
                          indexing="ij")
    K = _K(size=size)[0].double()
    rays = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)])
    depth = offset / torch.einsum("c,chw->hw", n, rays)
    normals = n[:, None, None].expand(3, size, size)
    return depth[None].float(), normals[None].float().clone()


def _constant_scene(depth: float = 2.5):
    gt = torch.full((1, SIZE, SIZE), depth)
    normals = torch.zeros(1, 3, SIZE, SIZE)
    normals[:, 2] = -1.0
    return gt, normals, torch.ones(1, SIZE, SIZE, dtype=torch.bool)


def test_depth_l1_on_valid_pixels_only():
    pred = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    gt = torch.tensor([[[1.0, 0.0], [2.0, 6.0]]])
    assert depth_l1(pred, gt).item() == pytest.approx(1.0)
    weight = torch.tensor([[[1.0, 1.0], [0.5, 0.25]]])
    assert depth_l1(pred, gt, weight).item() == pytest.approx(1 / 3)
    assert depth_l1(pred, torch.zeros_like(gt)).item() == 0.0
    with pytest.raises(InputError, match="gt_depth: expected shape"):
        depth_l1(pred, gt[:, :1])


def test_refinement_terms_literal_values_of_both_forms():
    gt, normals, valid = _constant_scene(2.5)
    idepth = torch.full((1, SIZE, SIZE), 0.5)  # depth 2 m: error 0.5 m, 0.1 / m in inverse depth
    occlusion = torch.full((1, SIZE, SIZE), 0.25)
    paper = refinement_terms(idepth, occlusion, gt, normals, valid, _K(), LossConfig())
    assert paper["depth"].item() == pytest.approx(0.75 * 0.5, abs=1e-5)
    assert paper["normal"].item() == pytest.approx(-0.75, abs=1e-5)
    assert paper["occlusion"].item() == pytest.approx(-0.2 * 0.75, abs=1e-6)
    assert paper["total"].item() == pytest.approx(0.375 - 0.75 - 0.15, abs=1e-5)
    release = refinement_terms(idepth, occlusion, gt, normals, valid, _K(), LossConfig(form="release"))
    assert release["depth"].item() == pytest.approx(0.1 + 0.5, abs=1e-5)
    assert release["normal"].item() == pytest.approx(0.0, abs=1e-5)
    assert release["occlusion"].item() == pytest.approx(5 * (0.25 * 0.1 + 0.25 * 0.5) + 0.75, abs=1e-5)
    assert release["total"].item() == pytest.approx(2.1, abs=1e-5)


def test_depthnet_loss_averages_sources_and_scales():
    gt, normals, valid = _constant_scene(2.5)
    scales = lambda value: tuple(torch.full((1, SIZE // f, SIZE // f), value) for f in (1, 2, 4, 8))  # noqa: E731
    outputs = CNMNetOutput([scales(0.5), scales(0.25)], [], [], [], gt, gt, None)
    terms = depthnet_loss(outputs, gt, normals, valid, _K())
    assert terms["depth"].item() == pytest.approx((0.5 + 1.5) / 2, abs=1e-5)
    assert terms["normal"].item() == pytest.approx(-1.0, abs=1e-5)
    assert terms["total"].item() == pytest.approx(0.0, abs=1e-5)
    release = depthnet_loss(outputs, gt, normals, valid, _K(), LossConfig(form="release", depth_scales=1))
    assert release["depth"].item() == pytest.approx((0.5 + 0.1 + 1.5 + 0.15) / 2, abs=1e-5)
    with pytest.raises(InputError, match="refine=False"):
        refinenet_loss(outputs, gt, normals, valid, _K())


def test_normal_loss_is_minimal_at_the_true_plane():
    depth, normals = _plane()
    valid = torch.ones(1, SIZE, SIZE, dtype=torch.bool)
    true_loss = normal_loss(depth, _K(), normals, valid).item()
    assert true_loss == pytest.approx(-1.0, abs=1e-4)
    u = torch.arange(SIZE, dtype=torch.float32)
    other_plane, _ = _plane(normal=(-0.2, 0.1, -1.0))
    perturbed = {
        "ripple": depth * (1 + 0.03 * torch.sin(u / 2.0))[None, None, :],
        "noise": depth * (1 + 0.05 * torch.randn(depth.shape, generator=torch.Generator().manual_seed(0))),
        "other plane": other_plane,
        "step": torch.where(u[None, None, :] < SIZE / 2, depth, depth * 1.2),
    }
    for name, d in perturbed.items():
        assert normal_loss(d, _K(), normals, valid).item() > true_loss + 1e-3, name
    release_true = normal_loss(depth, _K(), normals, valid, form="release").item()
    assert release_true == pytest.approx(0.0, abs=1e-4)


def test_gradients_flow_through_the_normals():
    depth, normals = _plane()
    valid = torch.ones(1, SIZE, SIZE, dtype=torch.bool)
    u = torch.arange(SIZE, dtype=torch.float32)
    estimate = (depth * (1 + 0.03 * torch.sin(u / 2.0))[None, None, :]).requires_grad_(True)
    optimiser = torch.optim.SGD([estimate], lr=5.0)
    losses = []
    for _ in range(5):
        optimiser.zero_grad()
        loss = normal_loss(estimate, _K(), normals, valid)
        loss.backward()
        assert torch.isfinite(estimate.grad).all() and estimate.grad.abs().max() > 0
        losses.append(loss.item())
        optimiser.step()
    assert losses[-1] < losses[0]


def test_training_loss_decreases_on_a_toy_problem():
    torch.manual_seed(0)
    config = ModelConfig(width=0.125, num_planes=16)
    model = CNMNet(config).train()
    generator = torch.Generator().manual_seed(1)
    size = 64
    ref = torch.randn(2, 3, size, size, generator=generator)
    src = torch.randn(2, 2, 3, size, size, generator=generator)
    ref_pose = torch.eye(4, dtype=torch.float64).expand(2, 4, 4).clone()
    src_pose = torch.eye(4, dtype=torch.float64).expand(2, 2, 4, 4).clone()
    src_pose[:, 0, 0, 3], src_pose[:, 1, 0, 3] = 0.1, -0.1
    gt, normals = _plane(size=size)
    gt, normals = gt.expand(2, -1, -1), normals.expand(2, -1, -1, -1)
    valid = torch.ones(2, size, size, dtype=torch.bool)
    K = _K(2, size)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    totals = []
    for _ in range(6):
        optimiser.zero_grad()
        out = model(ref, src, K, ref_pose, src_pose)
        total = depthnet_loss(out, gt, normals, valid, K)["total"] + refinenet_loss(out, gt, normals, valid, K)["total"]
        total.backward()
        optimiser.step()
        totals.append(total.item())
    assert totals[-1] < totals[0] - 0.05


def _optimal_occlusion(config: LossConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """P minimising the RefineNet loss on a scene whose left third is seen through an occluder."""
    gt, normals, valid = _constant_scene(3.0)  # a fronto-parallel wall at 3 m
    occluded = torch.zeros(1, SIZE, SIZE, dtype=torch.bool)
    occluded[:, :, : SIZE // 3] = True  # the prediction there is the occluder at 1 m
    noise = 0.01 * torch.randn(gt.shape, generator=torch.Generator().manual_seed(0))
    pred_depth = torch.where(occluded, torch.ones_like(gt), gt + noise)
    idepth = 1.0 / pred_depth
    logits = torch.zeros(1, SIZE, SIZE, requires_grad=True)
    optimiser = torch.optim.Adam([logits], lr=0.2)
    for _ in range(150):
        optimiser.zero_grad()
        refinement_terms(idepth, torch.sigmoid(logits), gt, normals, valid, _K(), config)["total"].backward()
        optimiser.step()
    return torch.sigmoid(logits).detach()[0], occluded[0]


def test_occlusion_does_not_collapse_to_all_ones():
    p, occluded = _optimal_occlusion(LossConfig())
    interior_visible = ~occluded.clone()
    interior_visible[:, : SIZE // 3 + 5] = False  # away from the depth edge, where normals straddle it
    interior_visible[:4], interior_visible[-4:], interior_visible[:, -4:] = False, False, False
    assert p[occluded].mean().item() > 0.9
    assert p[interior_visible].max().item() < 0.1
    # without the alpha term (and the normal term) nothing stops P -> 1 everywhere: the loss goes to 0
    collapsed, _ = _optimal_occlusion(LossConfig(occlusion_weight=0.0, refine_normal_weight=0.0))
    assert collapsed.min().item() > 0.9
    depth_only, _ = _optimal_occlusion(LossConfig(refine_normal_weight=0.0))
    assert depth_only[interior_visible].max().item() < 0.1 and depth_only[occluded].mean().item() > 0.9


def test_loss_config_checks():
    with pytest.raises(InputError, match="form"):
        LossConfig(form="other")
    with pytest.raises(InputError, match="occlusion_weight"):
        LossConfig(occlusion_weight=-1)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(InputError, match=r"normal_weight: expected a finite number >= 0, got (nan|inf)"):
            LossConfig(normal_weight=bad)
    with pytest.raises(InputError, match="depth_scales"):
        LossConfig(depth_scales=5)
    assert LossConfig().to_dict()["form"] == "paper"
