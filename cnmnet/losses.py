"""Losses of CNMNet: depth L1, the CNM normal loss, the DepthNet loss and the occlusion-aware RefineNet loss.

Two forms, recorded in :class:`LossConfig` (saved with every run):

* ``"paper"`` (default, ECCV 2020): ``l_d`` = mean L1 of depth on valid GT pixels, ``l_n`` =
  ``-mean(N_cnm . N_pred)`` over pixels valid in both; DepthNet loss ``l_d + lambda l_n``; RefineNet loss
  ``(l_rd + beta l_rn) - alpha mean(1 - P)`` where ``l_rd`` and ``l_rn`` weight every pixel by ``(1 - P)``.
* ``"release"`` (the public code): L1 on inverse depth and on depth, normal loss ``mean(1 - cos)``, and the
  probability loss ``w_p (mean(P |e_idepth|) + mean(P |e_depth|)) + (1 - mean P)`` with ``w_p = 5`` added to
  unweighted refined terms. Note that this loss drives P *up* where the errors are small: under it the head
  behaves as a confidence, the opposite of the paper's P; we apply the formula literally.

``N_pred`` comes from the predicted depth through the one shared differentiable implementation,
:func:`cnmprep.geometry.normals.normals_from_depth`, so gradients flow through the normals.
All maps are (B, H, W) float, depth in metres with 0 = invalid GT; normals (B, 3, H, W) unit, camera frame.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from cnmnet.model import CNMNetOutput
from cnmprep.errors import InputError, check_number, check_shape
from cnmprep.geometry.normals import normals_from_depth

__all__ = [
    "depth_l1", "depthnet_loss", "LOSS_FORMS", "LossConfig", "masked_mean", "normal_agreement", "normal_loss",
    "refinement_terms", "refinenet_loss",
]

LOSS_FORMS = ("paper", "release")


@dataclass(frozen=True)
class LossConfig:
    """Which loss runs, and its weights.

    Attributes:
        form: "paper" (default) or "release" (see the module docstring).
        normal_weight: lambda of the DepthNet loss ``l_d + lambda l_n`` (1).
        refine_normal_weight: beta of the RefineNet loss (1).
        occlusion_weight: alpha of the paper's ``- alpha mean(1 - P)`` term (0.2).
        probability_weight: the release's factor on ``mean(P |e|)`` terms (5).
        normal_window: window (pixels, odd) of the least-squares normals from depth (9).
        depth_scales: how many DepthNet scales enter its depth term (1..4; 4 = full, 1/2, 1/4, 1/8, each
            upsampled bilinearly to the GT size, averaged). The normal term uses the full resolution.
    """

    form: str = "paper"
    normal_weight: float = 1.0
    refine_normal_weight: float = 1.0
    occlusion_weight: float = 0.2
    probability_weight: float = 5.0
    normal_window: int = 9
    depth_scales: int = 4

    def __post_init__(self) -> None:
        if self.form not in LOSS_FORMS:
            raise InputError(f"form: expected one of {LOSS_FORMS}, got {self.form!r}")
        for name in ("normal_weight", "refine_normal_weight", "occlusion_weight", "probability_weight"):
            check_number(name, getattr(self, name), ">= 0", lambda v: v >= 0)
        if self.normal_window < 3 or self.normal_window % 2 == 0:
            raise InputError(f"normal_window: expected an odd integer >= 3, got {self.normal_window!r}")
        if self.depth_scales not in (1, 2, 3, 4):
            raise InputError(f"depth_scales: expected 1..4, got {self.depth_scales!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def _check_map(name: str, value, shape: tuple | None = None) -> None:
    """A (B, H, W) float tensor, of ``shape`` when given (:func:`cnmprep.errors.check_shape`)."""
    dims = "B H W" if shape is None else " ".join(str(int(n)) for n in shape)
    check_shape(name, value, dims, kind="f", tensor=True)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over ``mask`` (same shapes); 0 (still in the graph) when the mask is empty."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def depth_l1(pred_depth: torch.Tensor, gt_depth: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over valid GT pixels of ``weight * |pred - gt|``.

    Args:
        pred_depth: (B, H, W) predicted depth, metres.
        gt_depth: (B, H, W) ground-truth depth, metres, 0 (or non-finite) = invalid.
        weight: optional (B, H, W) per-pixel weight (e.g. 1 - P); the mean still divides by the number of
            valid pixels, so weights below 1 lower the loss.
    Returns:
        Scalar tensor, metres.
    """
    _check_map("pred_depth", pred_depth)
    _check_map("gt_depth", gt_depth, pred_depth.shape)
    valid = torch.isfinite(gt_depth) & (gt_depth > 0)
    error = (pred_depth - torch.where(valid, gt_depth, torch.zeros_like(gt_depth))).abs()
    if weight is not None:
        _check_map("weight", weight, pred_depth.shape)
        error = error * weight
    return masked_mean(error, valid)


def normal_agreement(pred_depth: torch.Tensor, K: torch.Tensor, gt_normals: torch.Tensor, gt_valid: torch.Tensor,
                     window: int = 9) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine between GT normals and the normals of the predicted depth, per pixel.

    Args:
        pred_depth: (B, H, W) predicted depth in metres (differentiable).
        K: (B, 3, 3) intrinsics in pixels of this size.
        gt_normals: (B, 3, H, W) unit GT normals (e.g. the CNM), camera frame, facing the camera.
        gt_valid: (B, H, W) bool validity of the GT normals.
        window: least-squares window of the normals.
    Returns:
        ``(cos, valid)``: (B, H, W) ``N_gt . N_pred`` and the bool mask of pixels valid in both.
    """
    _check_map("pred_depth", pred_depth)
    b, h, w = pred_depth.shape
    if not isinstance(gt_normals, torch.Tensor) or tuple(gt_normals.shape) != (b, 3, h, w):
        raise InputError(f"gt_normals: expected shape ({b}, 3, {h}, {w}), got "
                         f"{tuple(getattr(gt_normals, 'shape', ())) or type(gt_normals).__name__}")
    if not isinstance(gt_valid, torch.Tensor) or tuple(gt_valid.shape) != (b, h, w):
        raise InputError(f"gt_valid: expected shape ({b}, {h}, {w}), got "
                         f"{tuple(getattr(gt_valid, 'shape', ())) or type(gt_valid).__name__}")
    if not isinstance(K, torch.Tensor) or tuple(K.shape) != (b, 3, 3):
        raise InputError(f"K: expected shape ({b}, 3, 3), got {tuple(getattr(K, 'shape', ())) or type(K).__name__}")
    pred_normals, pred_valid = normals_from_depth(pred_depth, K, window=window)
    cos = (pred_normals * gt_normals.to(pred_normals.dtype)).sum(dim=1)
    return cos, pred_valid & gt_valid.bool()


def normal_loss(pred_depth: torch.Tensor, K: torch.Tensor, gt_normals: torch.Tensor, gt_valid: torch.Tensor,
                weight: torch.Tensor | None = None, form: str = "paper", window: int = 9) -> torch.Tensor:
    """CNM normal loss: ``-mean(w N_gt . N_pred)`` ("paper") or ``mean(w (1 - N_gt . N_pred))`` ("release").

    Same arguments as :func:`normal_agreement`, plus an optional (B, H, W) weight; the mean runs over the
    pixels valid in both. Scalar tensor, in [-1, 1] for "paper" and [0, 2] for "release" when unweighted.
    """
    if form not in LOSS_FORMS:
        raise InputError(f"form: expected one of {LOSS_FORMS}, got {form!r}")
    cos, valid = normal_agreement(pred_depth, K, gt_normals, gt_valid, window)
    per_pixel = -cos if form == "paper" else 1.0 - cos
    if weight is not None:
        _check_map("weight", weight, pred_depth.shape)
        per_pixel = per_pixel * weight
    return masked_mean(per_pixel, valid)


def _idepth_to_depth(idepth: torch.Tensor) -> torch.Tensor:
    return 1.0 / idepth


def _inverse_gt(gt_depth: torch.Tensor) -> torch.Tensor:
    valid = torch.isfinite(gt_depth) & (gt_depth > 0)
    return torch.where(valid, 1.0 / torch.where(valid, gt_depth, torch.ones_like(gt_depth)), torch.zeros_like(gt_depth))


def _upsample_to(idepth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    if tuple(idepth.shape[-2:]) == tuple(size):
        return idepth
    return F.interpolate(idepth[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]


def depthnet_loss(outputs: CNMNetOutput, gt_depth: torch.Tensor, gt_normals: torch.Tensor,
                  gt_normal_valid: torch.Tensor, K: torch.Tensor, config: LossConfig = LossConfig()
                  ) -> dict[str, torch.Tensor]:
    """DepthNet loss ``l_d + lambda l_n`` averaged over the sources' initial predictions.

    Args:
        outputs: the model's output (its ``initial_idepths`` are used).
        gt_depth: (B, H, W) GT depth in metres, 0 = invalid.
        gt_normals: (B, 3, H, W) GT (CNM) normals; gt_normal_valid: (B, H, W) bool.
        K: (B, 3, 3) intrinsics of the H x W images.
        config: loss form and weights.
    Returns:
        {"depth": l_d, "normal": l_n, "total": l_d + lambda l_n}, scalar tensors. With form "release",
        "depth" is the sum of the L1 terms on inverse depth (1/m) and on depth (m).
    """
    _check_map("gt_depth", gt_depth)
    size = (int(gt_depth.shape[-2]), int(gt_depth.shape[-1]))
    gt_idepth = _inverse_gt(gt_depth)
    depth_terms, normal_terms = [], []
    for scales in outputs.initial_idepths:
        per_scale = []
        for idepth in scales[:config.depth_scales]:
            idepth = _upsample_to(idepth, size)
            term = depth_l1(_idepth_to_depth(idepth), gt_depth)
            if config.form == "release":
                term = term + depth_l1(idepth, gt_idepth)
            per_scale.append(term)
        depth_terms.append(torch.stack(per_scale).mean())
        normal_terms.append(normal_loss(_idepth_to_depth(scales[0]), K, gt_normals, gt_normal_valid,
                                        form=config.form, window=config.normal_window))
    depth = torch.stack(depth_terms).mean()
    normal = torch.stack(normal_terms).mean()
    return {"depth": depth, "normal": normal, "total": depth + config.normal_weight * normal}


def refinement_terms(idepth: torch.Tensor, occlusion: torch.Tensor, gt_depth: torch.Tensor,
                     gt_normals: torch.Tensor, gt_normal_valid: torch.Tensor, K: torch.Tensor,
                     config: LossConfig = LossConfig()) -> dict[str, torch.Tensor]:
    """RefineNet loss of one refined prediction.

    Args:
        idepth: (B, H, W) refined inverse depth, 1/m. occlusion: (B, H, W) P in [0, 1].
        gt_depth, gt_normals, gt_normal_valid, K: as in :func:`depthnet_loss`.
        config: loss form and weights.
    Returns:
        "paper": {"depth": mean((1-P)|d - gt|), "normal": -mean((1-P) cos), "occlusion": -alpha mean(1 - P),
        "total": depth + beta normal + occlusion}. "release": {"depth": L1(idepth) + L1(depth), "normal":
        mean(1 - cos), "occlusion": w_p (mean(P e_idepth) + mean(P e_depth)) + (1 - mean P), "total": sum
        with beta on normal}. Scalar tensors.
    """
    _check_map("idepth", idepth)
    _check_map("occlusion", occlusion, idepth.shape)
    _check_map("gt_depth", gt_depth, idepth.shape)
    depth = _idepth_to_depth(idepth)
    if config.form == "paper":
        keep = 1.0 - occlusion
        depth_term = depth_l1(depth, gt_depth, weight=keep)
        normal_term = normal_loss(depth, K, gt_normals, gt_normal_valid, weight=keep, form="paper",
                                  window=config.normal_window)
        occlusion_term = -config.occlusion_weight * keep.mean()
    else:
        gt_idepth = _inverse_gt(gt_depth)
        depth_term = depth_l1(idepth, gt_idepth) + depth_l1(depth, gt_depth)
        normal_term = normal_loss(depth, K, gt_normals, gt_normal_valid, form="release",
                                  window=config.normal_window)
        occlusion_term = (config.probability_weight * (depth_l1(idepth, gt_idepth, weight=occlusion)
                                                       + depth_l1(depth, gt_depth, weight=occlusion))
                          + (1.0 - occlusion.mean()))
    total = depth_term + config.refine_normal_weight * normal_term + occlusion_term
    return {"depth": depth_term, "normal": normal_term, "occlusion": occlusion_term, "total": total}


def refinenet_loss(outputs: CNMNetOutput, gt_depth: torch.Tensor, gt_normals: torch.Tensor,
                   gt_normal_valid: torch.Tensor, K: torch.Tensor, config: LossConfig = LossConfig()
                   ) -> dict[str, torch.Tensor]:
    """:func:`refinement_terms` averaged over the source pairs (each pair's refined idepth and P).

    Raises InputError when ``outputs`` came from a forward without refinement.
    """
    if not outputs.pair_idepths:
        raise InputError("outputs: expected refined pairs, got a forward run with refine=False")
    per_pair = [refinement_terms(i, p, gt_depth, gt_normals, gt_normal_valid, K, config)
                for i, p in zip(outputs.pair_idepths, outputs.pair_occlusions)]
    return {name: torch.stack([terms[name] for terms in per_pair]).mean() for name in per_pair[0]}
