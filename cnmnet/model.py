"""CNMNet: DepthNet (per reference/source pair), the occlusion-aware RefineNet, and the multi-view wrapper.

Layer structure, parameter names, shapes and order are the release's (``cnmnet.official`` holds the table
and the test proves equality), so the released weights load unchanged into ``CNMNet(ModelConfig())``.
``ModelConfig.width`` scales every channel count (for small CPU runs) without changing structure or names.

Inputs are ImageNet-normalised RGB images (:func:`normalize_images`), intrinsics in pixels of the input
size, and camera-to-world poses. Input height and width must be multiples of 32.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from cnmnet.costvolume import PlaneSweepConfig, build_cost_volume, relative_poses
from cnmprep.errors import InputError

__all__ = [
    "CNMNet", "CNMNetOutput", "DepthNet", "fuse_pairs", "FUSION_EPS", "IMAGENET_MEAN", "IMAGENET_STD", "ModelConfig",
    "normalize_images", "RefineNet", "SIZE_MULTIPLE", "SUPPORTED_SOURCES",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SIZE_MULTIPLE = 32
SUPPORTED_SOURCES = (2, 4, 6)
FUSION_EPS = 1e-6


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a CNMNet model (saved in every checkpoint as ``model_config``).

    Attributes:
        width: channel multiplier; 1.0 is the release (DepthNet 33.9 M, RefineNet 10.8 M parameters).
            Every channel count ``n`` becomes ``max(1, round(n * width))``.
        num_planes: planes D of the cost volume (release 64); DepthNet takes 3 + D input channels.
        min_inverse_depth, max_inverse_depth: inverse-depth range of the planes in 1/m (release 0.1 .. 3.0).
        idepth_scale: the inverse-depth heads output ``idepth_scale * sigmoid(.)`` in 1/m (release 3).
        pixel_convention: "release" or "centred", see :mod:`cnmnet.costvolume`.
    """

    width: float = 1.0
    num_planes: int = 64
    min_inverse_depth: float = 0.1
    max_inverse_depth: float = 3.0
    idepth_scale: float = 3.0
    pixel_convention: str = "release"

    def __post_init__(self) -> None:
        if not isinstance(self.width, (int, float)) or not 0 < self.width <= 4:
            raise InputError(f"width: expected a number in (0, 4], got {self.width!r}")
        if not self.idepth_scale > 0:
            raise InputError(f"idepth_scale: expected > 0, got {self.idepth_scale!r}")
        _ = self.sweep  # validates the plane settings

    @property
    def sweep(self) -> PlaneSweepConfig:
        return PlaneSweepConfig(self.num_planes, self.min_inverse_depth, self.max_inverse_depth,
                                self.pixel_convention)

    def channels(self, n: int) -> int:
        """Channel count of a layer that has ``n`` channels in the release."""
        return max(1, int(round(n * self.width)))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise InputError."""
        if not isinstance(values, dict):
            raise InputError(f"model_config: expected a dict, got {type(values).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise InputError(f"model_config: unknown fields {unknown}; expected a subset of {sorted(known)}")
        return cls(**values)


def normalize_images(rgb: torch.Tensor) -> torch.Tensor:
    """ImageNet normalisation of RGB images in [0, 1] (the release's preprocessing).

    Args:
        rgb: (..., 3, H, W) float RGB (not BGR) in [0, 1].
    Returns:
        Same shape: ``(rgb - mean) / std`` per channel.
    """
    if not isinstance(rgb, torch.Tensor) or not rgb.dtype.is_floating_point:
        raise InputError(f"rgb: expected a floating-point torch.Tensor, got {getattr(rgb, 'dtype', type(rgb))}")
    if rgb.ndim < 3 or rgb.shape[-3] != 3:
        raise InputError(f"rgb: expected shape (..., 3, H, W), got {tuple(rgb.shape)}")
    mean = torch.tensor(IMAGENET_MEAN, dtype=rgb.dtype, device=rgb.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=rgb.dtype, device=rgb.device)[:, None, None]
    return (rgb - mean) / std


def _conv_bn_relu(in_ch: int, out_ch: int, kernel: int, stride: int = 1) -> list[nn.Module]:
    return [nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=(kernel - 1) // 2, bias=False),
            nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True)]


def _encoder_stage(in_ch: int, out_ch: int, kernel: int) -> nn.Sequential:
    """conv(stride 1) + BN + ReLU, conv(stride 2) + BN + ReLU: keys .0, .1, .3, .4."""
    return nn.Sequential(*_conv_bn_relu(in_ch, out_ch, kernel, 1), *_conv_bn_relu(out_ch, out_ch, kernel, 2))


def _upconv(in_ch: int, out_ch: int) -> nn.Sequential:
    """Bilinear x2 (align_corners False), conv3 + BN + ReLU: keys .1, .2."""
    return nn.Sequential(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                         *_conv_bn_relu(in_ch, out_ch, 3))


def _iconv(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(*_conv_bn_relu(in_ch, out_ch, 3))


def _head(in_ch: int) -> nn.Sequential:
    """conv3 with bias + sigmoid: keys .0."""
    return nn.Sequential(nn.Conv2d(in_ch, 1, 3, padding=1, bias=True), nn.Sigmoid())


def _up_nearest(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2, mode="nearest")


def _check_size(name: str, x: torch.Tensor) -> None:
    h, w = x.shape[-2:]
    if h % SIZE_MULTIPLE or w % SIZE_MULTIPLE or h == 0 or w == 0:
        raise InputError(f"{name}: expected height and width multiples of {SIZE_MULTIPLE}, got {h} x {w}")


class DepthNet(nn.Module):
    """Per-pair network: reference image + plane-sweep costs -> inverse depth at 4 scales + iconv1 feature.

    Input (B, 3 + D, H, W) = cat(reference image, costs of one source). ``forward`` returns
    ``(idepths, feature)``: idepths a tuple (full, 1/2, 1/4, 1/8 resolution), each (B, 1, h, w) in 1/m in
    (0, idepth_scale); feature (B, c(64), H, W), the last decoder feature ("iconv1").
    """

    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        c = config.channels
        self.conv1 = _encoder_stage(3 + config.num_planes, c(128), 7)
        self.conv2 = _encoder_stage(c(128), c(256), 5)
        self.conv3 = _encoder_stage(c(256), c(512), 3)
        self.conv4 = _encoder_stage(c(512), c(512), 3)
        self.conv5 = _encoder_stage(c(512), c(512), 3)
        self.upconv5 = _upconv(c(512), c(512))
        self.iconv5 = _iconv(c(512) + c(512), c(512))
        self.upconv4 = _upconv(c(512), c(512))
        self.iconv4 = _iconv(c(512) + c(512), c(512))
        self.disp4 = _head(c(512))
        self.upconv3 = _upconv(c(512), c(256))
        self.iconv3 = _iconv(c(256) + c(256) + 1, c(256))
        self.disp3 = _head(c(256))
        self.upconv2 = _upconv(c(256), c(128))
        self.iconv2 = _iconv(c(128) + c(128) + 1, c(128))
        self.disp2 = _head(c(128))
        self.upconv1 = _upconv(c(128), c(64))
        self.iconv1 = _iconv(c(64) + 1, c(64))
        self.disp1 = _head(c(64))

    @property
    def feature_channels(self) -> int:
        return self.config.channels(64)

    def forward(self, x: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        expected = 3 + self.config.num_planes
        if x.ndim != 4 or x.shape[1] != expected:
            raise InputError(f"DepthNet input: expected shape (B, {expected}, H, W), got {tuple(x.shape)}")
        _check_size("DepthNet input", x)
        scale = self.config.idepth_scale
        conv1 = self.conv1(x)
        conv2 = self.conv2(conv1)
        conv3 = self.conv3(conv2)
        conv4 = self.conv4(conv3)
        conv5 = self.conv5(conv4)
        iconv5 = self.iconv5(torch.cat([self.upconv5(conv5), conv4], dim=1))
        iconv4 = self.iconv4(torch.cat([self.upconv4(iconv5), conv3], dim=1))
        disp4 = scale * self.disp4(iconv4)
        iconv3 = self.iconv3(torch.cat([self.upconv3(iconv4), conv2, _up_nearest(disp4)], dim=1))
        disp3 = scale * self.disp3(iconv3)
        iconv2 = self.iconv2(torch.cat([self.upconv2(iconv3), conv1, _up_nearest(disp3)], dim=1))
        disp2 = scale * self.disp2(iconv2)
        iconv1 = self.iconv1(torch.cat([self.upconv1(iconv2), _up_nearest(disp2)], dim=1))
        disp1 = scale * self.disp1(iconv1)
        return (disp1, disp2, disp3, disp4), iconv1


class RefineNet(nn.Module):
    """Occlusion-aware refinement of one source pair.

    Input (B, 3 + c(64), H, W) = cat(idepth_1, idepth_2, |idepth_1 - idepth_2|, iconv1_1 + iconv1_2).
    ``forward`` returns ``(idepth, occlusion)``, each (B, 1, H, W): refined inverse depth in 1/m in
    (0, idepth_scale) and the occlusion probability P in (0, 1) (high = occluded).
    """

    disp_refine: nn.Sequential  # the two heads, set in the branch loop of __init__ (checkpoint key order)
    prob: nn.Sequential

    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        c = config.channels
        self.conv1 = _encoder_stage(3 + c(64), c(128), 3)
        self.conv2 = _encoder_stage(c(128), c(256), 3)
        self.conv3 = _encoder_stage(c(256), c(512), 3)
        for branch in ("depth", "prob"):
            setattr(self, f"upconv3_{branch}", _upconv(c(512), c(256)))
            setattr(self, f"iconv3_{branch}", _iconv(c(256) + c(256), c(256)))
            setattr(self, f"upconv2_{branch}", _upconv(c(256), c(128)))
            setattr(self, f"iconv2_{branch}", _iconv(c(128) + c(128), c(128)))
            setattr(self, f"upconv1_{branch}", _upconv(c(128), c(64)))
            setattr(self, f"iconv1_{branch}", _iconv(c(64), c(64)))
            setattr(self, "disp_refine" if branch == "depth" else "prob", _head(c(64)))

    def _decode(self, branch: str, conv1: torch.Tensor, conv2: torch.Tensor, conv3: torch.Tensor) -> torch.Tensor:
        def layer(name: str) -> nn.Module:
            return getattr(self, f"{name}_{branch}")

        iconv3 = layer("iconv3")(torch.cat([layer("upconv3")(conv3), conv2], dim=1))
        iconv2 = layer("iconv2")(torch.cat([layer("upconv2")(iconv3), conv1], dim=1))
        return layer("iconv1")(layer("upconv1")(iconv2))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        expected = 3 + self.config.channels(64)
        if x.ndim != 4 or x.shape[1] != expected:
            raise InputError(f"RefineNet input: expected shape (B, {expected}, H, W), got {tuple(x.shape)}")
        _check_size("RefineNet input", x)
        conv1 = self.conv1(x)
        conv2 = self.conv2(conv1)
        conv3 = self.conv3(conv2)
        idepth = self.config.idepth_scale * self.disp_refine(self._decode("depth", conv1, conv2, conv3))
        occlusion = self.prob(self._decode("prob", conv1, conv2, conv3))
        return idepth, occlusion


@dataclass
class CNMNetOutput:
    """What :class:`CNMNet` returns. Maps are (B, h, w) float (channel axis dropped).

    Attributes:
        initial_idepths: per source (in input order), a tuple of 4 inverse depths in 1/m at full, 1/2, 1/4
            and 1/8 resolution (DepthNet's heads disp1, disp2, disp3, disp4).
        features: per source, the (B, c(64), H, W) iconv1 feature of DepthNet.
        pair_idepths: per source pair (sources 2j, 2j+1), RefineNet's refined inverse depth (B, H, W), 1/m.
        pair_occlusions: per pair, RefineNet's occlusion probability P (B, H, W) in (0, 1), high = occluded.
        idepth: (B, H, W) final inverse depth, 1/m: the single pair's, or the (1 - P)-weighted fusion.
        depth: (B, H, W) ``1 / idepth`` in metres.
        occlusion: (B, H, W) final occlusion probability: the single pair's P, or the product over pairs
            (occluded in every pair). None when the forward ran without refinement.
    """

    initial_idepths: list[tuple[torch.Tensor, ...]]
    features: list[torch.Tensor]
    pair_idepths: list[torch.Tensor]
    pair_occlusions: list[torch.Tensor]
    idepth: torch.Tensor
    depth: torch.Tensor
    occlusion: torch.Tensor | None


def fuse_pairs(pair_idepths: list[torch.Tensor], pair_occlusions: list[torch.Tensor]) -> tuple[torch.Tensor,
                                                                                                torch.Tensor]:
    """Fuse the refined inverse depths of several source pairs.

    Args:
        pair_idepths: list of J (B, H, W) refined inverse depths (1/m).
        pair_occlusions: list of J (B, H, W) occlusion probabilities P in [0, 1].
    Returns:
        ``(idepth, occlusion)``, each (B, H, W): ``idepth = sum_j w_j idepth_j`` with
        ``w_j = (1 - P_j + eps) / sum_k (1 - P_k + eps)`` (eps = 1e-6, so all-occluded pixels average the
        pairs), and ``occlusion = prod_j P_j``. With one pair both are returned unchanged.
    """
    if len(pair_idepths) != len(pair_occlusions) or not pair_idepths:
        raise InputError(f"fuse_pairs: expected equally many (>= 1) idepths and occlusions, got "
                         f"{len(pair_idepths)} and {len(pair_occlusions)}")
    if len(pair_idepths) == 1:
        return pair_idepths[0], pair_occlusions[0]
    idepths = torch.stack(pair_idepths)
    occlusions = torch.stack(pair_occlusions)
    if idepths.shape != occlusions.shape:
        raise InputError(f"fuse_pairs: idepth shape {tuple(idepths.shape[1:])} differs from occlusion shape "
                         f"{tuple(occlusions.shape[1:])}")
    weights = 1.0 - occlusions + FUSION_EPS
    weights = weights / weights.sum(dim=0, keepdim=True)
    return (weights * idepths).sum(dim=0), occlusions.prod(dim=0)


class CNMNet(nn.Module):
    """The multi-view model: plane sweep per source, DepthNet per source, RefineNet per symmetric source pair.

    Sources come in pairs symmetric about the reference: (+k interval, -k interval) for k = 1, 2, 3, i.e.
    source order [+1, -1, +2, -2, +3, -3]. With 2 sources the forward is the release's exactly (source 1
    = +interval feeds idepth_1 / iconv1_1). With 4 or 6, every pair goes through the same RefineNet and
    the refined inverse depths are fused with weights (1 - P) normalised over the pairs
    (:func:`fuse_pairs`). state_dict keys: ``depth_net.*`` and ``refine_net.*`` (the release's names below).
    """

    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        self.depth_net = DepthNet(config)
        self.refine_net = RefineNet(config)

    def forward(self, ref_image: torch.Tensor, src_images: torch.Tensor, K: torch.Tensor,
                ref_cam_to_world: torch.Tensor, src_cam_to_world: torch.Tensor,
                src_K: torch.Tensor | None = None, refine: bool = True) -> CNMNetOutput:
        """Run the model.

        Args:
            ref_image: (B, 3, H, W) float ImageNet-normalised RGB reference, H and W multiples of 32.
            src_images: (B, S, 3, H, W) sources, S in (2, 4, 6), ordered [+1, -1, +2, -2, ...] intervals.
            K: (B, 3, 3) reference intrinsics in pixels of this size (also the sources' unless ``src_K``).
            ref_cam_to_world: (B, 4, 4) reference pose; src_cam_to_world: (B, S, 4, 4) source poses.
            src_K: optional (B, S, 3, 3) source intrinsics.
            refine: False runs DepthNet only (training stage 1): then ``pair_*`` are empty, ``idepth`` is the
                mean over sources of the full-resolution initial inverse depths and ``occlusion`` is None.
        Returns:
            :class:`CNMNetOutput`.
        """
        if not isinstance(src_images, torch.Tensor) or src_images.ndim != 5:
            raise InputError(f"src_images: expected a (B, S, 3, H, W) tensor, got "
                             f"{tuple(getattr(src_images, 'shape', ())) or type(src_images).__name__}")
        num_sources = src_images.shape[1]
        if num_sources not in SUPPORTED_SOURCES:
            raise InputError(f"src_images: expected {SUPPORTED_SOURCES} sources (symmetric pairs), got {num_sources}")
        if not isinstance(ref_image, torch.Tensor) or ref_image.ndim != 4 or ref_image.shape[1] != 3:
            raise InputError(f"ref_image: expected shape (B, 3, H, W), got {tuple(getattr(ref_image, 'shape', ()))}")
        _check_size("ref_image", ref_image)
        src_from_ref = relative_poses(ref_cam_to_world, src_cam_to_world)
        costs = build_cost_volume(ref_image, src_images, K, K if src_K is None else src_K, src_from_ref,
                                  self.config.sweep)  # (B, S, D, H, W)
        b = ref_image.shape[0]
        pairs_in = torch.cat([ref_image[:, None].expand(-1, num_sources, -1, -1, -1), costs], dim=2)
        if self.training:  # one call per source: batch-norm statistics of the release's per-pair calls
            per_source = [self.depth_net(pairs_in[:, s]) for s in range(num_sources)]
        else:  # eval: batch norm is per-sample, so all sources go through DepthNet in one batch
            idepths, feature = self.depth_net(pairs_in.flatten(0, 1))
            per_source = [(tuple(d.unflatten(0, (b, num_sources))[:, s] for d in idepths),
                           feature.unflatten(0, (b, num_sources))[:, s]) for s in range(num_sources)]
        initial = [tuple(d[:, 0] for d in idepths) for idepths, _ in per_source]
        features = [feature for _, feature in per_source]
        if not refine:
            idepth = torch.stack([scales[0] for scales in initial]).mean(dim=0)
            return CNMNetOutput(initial, features, [], [], idepth, 1.0 / idepth, None)
        pair_idepths, pair_occlusions = [], []
        for j in range(num_sources // 2):
            first, second = initial[2 * j][0][:, None], initial[2 * j + 1][0][:, None]
            x = torch.cat([first, second, (first - second).abs(), features[2 * j] + features[2 * j + 1]], dim=1)
            idepth, occlusion = self.refine_net(x)
            pair_idepths.append(idepth[:, 0])
            pair_occlusions.append(occlusion[:, 0])
        idepth, occlusion = fuse_pairs(pair_idepths, pair_occlusions)
        return CNMNetOutput(initial, features, pair_idepths, pair_occlusions, idepth, 1.0 / idepth, occlusion)
