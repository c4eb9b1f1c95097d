"""What a training stage optimises: which sub-networks train ("depthnet", "refinenet", "joint"), their loss
terms, the learning rate schedule, and the inverse-depth heads' starting bias."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, cast

import torch
from torch import nn

from cnmnet.config import RunConfig
from cnmnet.losses import LossConfig, depthnet_loss, refinenet_loss
from cnmnet.model import CNMNet, CNMNetOutput
from cnmprep.errors import InputError

__all__ = ["init_depth_heads", "normal_targets", "set_modes", "set_trainable", "stage_loss_config", "stage_losses",
           "stage_lr"]


def stage_loss_config(config: RunConfig) -> LossConfig:
    """The loss settings that run: ``config.loss`` with the normal weights zeroed for depth-only supervision."""
    if config.train.normal_supervision == "none":
        return dataclasses.replace(config.loss, normal_weight=0.0, refine_normal_weight=0.0)
    return config.loss


def normal_targets(batch: dict[str, Any], config: RunConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, H, W) GT normals and (B, H, W) validity for the normal terms (all invalid when unsupervised)."""
    target = config.train.normal_supervision
    if target == "none":
        b, h, w = batch["depth"].shape
        return (torch.zeros(b, 3, h, w, device=batch["depth"].device),
                torch.zeros(b, h, w, dtype=torch.bool, device=batch["depth"].device))
    return batch[target], batch[f"{target}_valid"]


def init_depth_heads(model: CNMNet, depth: float) -> None:
    """Set the output bias of every inverse-depth head so that, for zero input features, it predicts ``depth``
    metres: ``idepth_scale * sigmoid(b) = 1 / depth``."""
    target = 1.0 / (depth * model.config.idepth_scale)
    if not 0 < target < 1:
        raise InputError(f"init_depth_bias: depth {depth} m is outside the model's range "
                         f"(> {1 / model.config.idepth_scale:.3f} m)")
    bias = math.log(target / (1.0 - target))
    heads = [getattr(model.depth_net, f"disp{i}") for i in range(1, 5)] + [model.refine_net.disp_refine]
    with torch.no_grad():
        for head in heads:
            head[0].bias.fill_(bias)


def set_trainable(model: CNMNet, stage: str) -> list[nn.Parameter]:
    """Freeze / unfreeze the sub-networks for ``stage``; returns the parameters to optimise."""
    train_depth = stage in ("depthnet", "joint")
    train_refine = stage in ("refinenet", "joint")
    for p in model.depth_net.parameters():
        p.requires_grad_(train_depth)
    for p in model.refine_net.parameters():
        p.requires_grad_(train_refine)
    return [p for p in model.parameters() if p.requires_grad]


def set_modes(model: CNMNet, stage: str) -> None:
    """Train mode for the trained sub-networks; a frozen DepthNet stays in eval mode (BatchNorm statistics fixed)."""
    model.train()
    if stage == "refinenet":
        model.depth_net.eval()


def _as_float(out: CNMNetOutput) -> CNMNetOutput:
    """Outputs in float32 (losses and normals always run in full precision)."""
    def f(t: torch.Tensor) -> torch.Tensor:
        return t.float()

    return CNMNetOutput([tuple(f(t) for t in s) for s in out.initial_idepths], [f(t) for t in out.features],
                        [f(t) for t in out.pair_idepths], [f(t) for t in out.pair_occlusions], f(out.idepth),
                        f(out.depth), None if out.occlusion is None else f(out.occlusion))


def stage_losses(stage: str, out: CNMNetOutput, batch: dict[str, Any], config: RunConfig) -> dict[str, torch.Tensor]:
    """Named loss terms of ``stage``; the optimised one is ``"total"``."""
    out = _as_float(out)
    loss_config = stage_loss_config(config)
    normals, normals_valid = normal_targets(batch, config)
    args = (batch["depth"], normals, normals_valid, batch["K"], loss_config)
    terms: dict[str, torch.Tensor] = {}
    if stage in ("depthnet", "joint"):
        terms.update({f"depthnet_{k}": v for k, v in depthnet_loss(out, *args).items()})
    if stage in ("refinenet", "joint"):
        terms.update({f"refinenet_{k}": v for k, v in refinenet_loss(out, *args).items()})
    terms["total"] = cast(torch.Tensor, sum(v for k, v in terms.items() if k.endswith("_total")))
    return terms


def stage_lr(config: RunConfig, stage_step: int, total_steps: int) -> float:
    """Learning rate of the step after ``stage_step`` of ``total_steps`` (``optim.lr_schedule``)."""
    if config.optim.lr_schedule == "cosine" and total_steps > 0:
        return config.optim.lr * 0.5 * (1.0 + math.cos(math.pi * stage_step / total_steps))
    return config.optim.lr


