"""DepthNet / RefineNet / CNMNet: shapes for 2, 4, 6 sources, the release's 2-view forward, fusion, checks."""

from __future__ import annotations

import pytest
import torch

from cnmnet.costvolume import build_cost_volume, relative_poses
from cnmnet.model import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    CNMNet,
    DepthNet,
    ModelConfig,
    RefineNet,
    fuse_pairs,
    normalize_images,
)
from cnmprep.errors import InputError

SMALL = ModelConfig(width=0.125, num_planes=16)


def _window(batch: int, sources: int, height: int, width: int, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    ref = torch.randn(batch, 3, height, width, generator=generator)
    src = torch.randn(batch, sources, 3, height, width, generator=generator)
    K = torch.tensor([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1.0]]).expand(batch, 3, 3)
    ref_pose = torch.eye(4, dtype=torch.float64).expand(batch, 4, 4).clone()
    src_pose = torch.eye(4, dtype=torch.float64).expand(batch, sources, 4, 4).clone()
    for s in range(sources):  # source order [+1, -1, +2, -2, ...] intervals along x
        k = s // 2 + 1
        src_pose[:, s, 0, 3] = 0.05 * k * (1 if s % 2 == 0 else -1)
    return ref, src, K.float(), ref_pose, src_pose


@pytest.fixture(scope="module")
def small_model() -> CNMNet:
    torch.manual_seed(0)
    return CNMNet(SMALL).eval()


@pytest.mark.parametrize("sources", [2, 4, 6])
@pytest.mark.parametrize("height, width", [(64, 64), (64, 96)])
def test_output_shapes(small_model, sources, height, width):
    with torch.no_grad():
        out = small_model(*_window(2, sources, height, width))
    assert len(out.initial_idepths) == sources and len(out.features) == sources
    for scales in out.initial_idepths:
        assert [tuple(t.shape) for t in scales] == [(2, height // f, width // f) for f in (1, 2, 4, 8)]
        assert all(((t > 0) & (t < 3)).all() for t in scales)
    assert all(tuple(f.shape) == (2, 8, height, width) for f in out.features)
    assert len(out.pair_idepths) == len(out.pair_occlusions) == sources // 2
    for name in ("idepth", "depth", "occlusion"):
        assert tuple(getattr(out, name).shape) == (2, height, width)
    assert torch.allclose(out.depth, 1 / out.idepth)
    assert ((out.occlusion > 0) & (out.occlusion < 1)).all()


def test_two_source_forward_is_the_release_composition(small_model):
    ref, src, K, ref_pose, src_pose = _window(1, 2, 64, 64, seed=1)
    with torch.no_grad():
        out = small_model(ref, src, K, ref_pose, src_pose)
        costs = build_cost_volume(ref, src, K, K, relative_poses(ref_pose, src_pose), SMALL.sweep)
        (d1, *_), f1 = small_model.depth_net(torch.cat([ref, costs[:, 0]], 1))
        (d2, *_), f2 = small_model.depth_net(torch.cat([ref, costs[:, 1]], 1))
        idepth, prob = small_model.refine_net(torch.cat([d1, d2, (d1 - d2).abs(), f1 + f2], 1))
    assert torch.allclose(out.idepth, idepth[:, 0], atol=1e-6)
    assert torch.allclose(out.occlusion, prob[:, 0], atol=1e-6)
    assert torch.allclose(out.initial_idepths[0][0], d1[:, 0], atol=1e-6)
    assert torch.allclose(out.features[1], f2, atol=1e-6)
    with torch.no_grad():
        swapped = small_model(ref, src.flip(1), K, ref_pose, src_pose.flip(1))
    assert (swapped.idepth - out.idepth).abs().max() > 1e-6  # RefineNet is not symmetric in its sources


def test_depthnet_decoder_resolutions():
    net = DepthNet(SMALL).eval()
    with torch.no_grad():
        idepths, feature = net(torch.randn(1, 3 + 16, 32, 64))
    assert [tuple(t.shape) for t in idepths] == [(1, 1, 32, 64), (1, 1, 16, 32), (1, 1, 8, 16), (1, 1, 4, 8)]
    assert tuple(feature.shape) == (1, 8, 32, 64)
    refine = RefineNet(SMALL).eval()
    with torch.no_grad():
        idepth, prob = refine(torch.randn(1, 3 + 8, 32, 64))
    assert tuple(idepth.shape) == tuple(prob.shape) == (1, 1, 32, 64)
    assert float(idepth.max()) < 3.0 and float(prob.max()) < 1.0


def test_width_changes_channels_not_names():
    with torch.device("meta"):
        full, small = CNMNet(ModelConfig()), CNMNet(ModelConfig(width=0.125))
    assert list(full.state_dict()) == list(small.state_dict())
    assert small.depth_net.conv1[0].weight.shape == (16, 67, 7, 7)
    assert small.refine_net.conv1[0].weight.shape == (16, 3 + 8, 3, 3)


def test_fusion_weights_by_one_minus_p():
    idepths = [torch.full((1, 1, 2), 1.0), torch.full((1, 1, 2), 2.0)]
    occlusions = [torch.tensor([[[0.0, 1.0]]]), torch.tensor([[[0.5, 1.0]]])]
    idepth, occlusion = fuse_pairs(idepths, occlusions)
    # pixel 0: weights 1 and 0.5 -> (1 + 1) / 1.5; pixel 1: both occluded -> plain mean
    assert idepth[0, 0].tolist() == pytest.approx([4 / 3, 1.5], abs=1e-5)
    assert occlusion[0, 0].tolist() == pytest.approx([0.0, 1.0])
    single_idepth, single_occlusion = fuse_pairs(idepths[:1], occlusions[:1])
    assert single_idepth is idepths[0] and single_occlusion is occlusions[0]


def test_per_source_intrinsics(small_model):
    ref, src, K, ref_pose, src_pose = _window(1, 2, 32, 64, seed=5)
    with torch.no_grad():
        shared = small_model(ref, src, K, ref_pose, src_pose)
        explicit = small_model(ref, src, K, ref_pose, src_pose, src_K=K[:, None].expand(-1, 2, -1, -1))
        zoomed_K = K.clone()[:, None].repeat(1, 2, 1, 1)
        zoomed_K[:, 1, :2] *= 1.5
        zoomed = small_model(ref, src, K, ref_pose, src_pose, src_K=zoomed_K)
    assert torch.allclose(shared.idepth, explicit.idepth, atol=1e-6)
    assert not torch.equal(shared.initial_idepths[1][0], zoomed.initial_idepths[1][0])
    assert torch.allclose(shared.initial_idepths[0][0], zoomed.initial_idepths[0][0], atol=1e-6)


def test_depthnet_only_forward(small_model):
    with torch.no_grad():
        out = small_model(*_window(1, 2, 64, 64), refine=False)
    assert out.pair_idepths == [] and out.occlusion is None
    assert torch.allclose(out.idepth, (out.initial_idepths[0][0] + out.initial_idepths[1][0]) / 2)


def test_train_mode_calls_depthnet_per_source_like_the_release():
    model = CNMNet(SMALL).train()
    ref, src, K, ref_pose, src_pose = _window(2, 2, 32, 32, seed=4)
    torch.manual_seed(0)
    out = model(ref, src, K, ref_pose, src_pose)
    costs = build_cost_volume(ref, src, K, K, relative_poses(ref_pose, src_pose), SMALL.sweep)
    (d2, *_), _ = model.depth_net(torch.cat([ref, costs[:, 1]], 1))  # batch statistics of source 2 alone
    assert torch.allclose(out.initial_idepths[1][0], d2[:, 0], atol=1e-6)


def test_gradients_reach_both_networks():
    model = CNMNet(SMALL).train()
    out = model(*_window(2, 2, 32, 32))
    (out.depth.mean() + out.occlusion.mean()).backward()
    assert model.depth_net.conv1[0].weight.grad.abs().sum() > 0
    assert model.refine_net.conv1[0].weight.grad.abs().sum() > 0
    assert model.refine_net.prob[0].weight.grad.abs().sum() > 0


def test_bad_inputs_raise_input_error(small_model):
    ref, src, K, ref_pose, src_pose = _window(1, 2, 64, 64)
    with pytest.raises(InputError, match="multiples of 32"):
        small_model(ref[..., :48], src[..., :48], K, ref_pose, src_pose)
    with pytest.raises(InputError, match="sources"):
        small_model(ref, src[:, :1], K, ref_pose, src_pose[:, :1])
    three = _window(1, 3, 64, 64)
    with pytest.raises(InputError, match=r"\(2, 4, 6\) sources"):
        small_model(*three)
    bad_pose = src_pose.clone()
    bad_pose[0, 0] = float("nan")
    with pytest.raises(InputError, match="invalid pose"):
        small_model(ref, src, K, ref_pose, bad_pose)
    with pytest.raises(InputError, match="DepthNet input"):
        small_model.depth_net(torch.zeros(1, 10, 32, 32))
    with pytest.raises(InputError, match="width"):
        ModelConfig(width=0)


def test_config_round_trip_and_normalisation():
    config = ModelConfig(width=0.25, num_planes=32)
    assert ModelConfig.from_dict(config.to_dict()) == config
    with pytest.raises(InputError, match="unknown fields"):
        ModelConfig.from_dict({"width": 1.0, "depth": 3})
    rgb = torch.tensor(IMAGENET_MEAN)[:, None, None].expand(3, 2, 2) + torch.tensor(IMAGENET_STD)[:, None, None]
    assert torch.allclose(normalize_images(rgb), torch.ones(3, 2, 2))
    with pytest.raises(InputError, match=r"\(\.\.\., 3, H, W\)"):
        normalize_images(torch.zeros(4, 2, 2))
