"""Validation during training: mean losses and depth / normal metrics over the validation windows."""

from __future__ import annotations

import math

import torch

from cnmnet.config import RunConfig
from cnmnet.data import WindowDataset, make_loader
from cnmnet.model import CNMNet
from cnmnet.train.objective import stage_losses
from cnmnet.train.runtime import Runtime, forward, to_device

__all__ = ["VAL_METRICS", "validate"]

VAL_METRICS = ("abs_rel", "rmse", "delta1", "normals_vs_gt_depth.mean", "normals_vs_gt_depth.median",
               "normals_vs_gt_depth.pct_11_25", "normals_vs_cnm.mean")
"""Metrics logged by each validation (``kind: "val"`` records)."""


@torch.no_grad()
def validate(model: CNMNet, val_set: WindowDataset, config: RunConfig, runtime: Runtime, stage: str
             ) -> dict[str, float]:
    """Mean losses, depth metrics and the normal angles of the predicted depth over the validation set.

    Metrics are those of :func:`cnmnet.evaluate.frame_metrics` at the network size (the protocol's depth range;
    normals of the predicted depth against the normals of the GT depth and against the CNM), averaged over
    frames: keys ``loss_<term>`` (batch means weighted by the batch size: each window counts once),
    :data:`VAL_METRICS`, ``frames`` (those with a finite abs.rel, i.e. with valid GT depth in the protocol's
    range) and ``frames_without_valid_depth`` (the others, counted, not silently dropped).
    """
    from cnmnet.evaluate import frame_metrics

    model.eval()
    loader = make_loader(val_set, batch_size=config.train.batch_size, shuffle=False, drop_last=False,
                         num_workers=0)
    sums: dict[str, float] = {}
    metric_sums: dict[str, float] = {}
    metric_counts: dict[str, int] = {}
    count = frames = skipped = 0
    for b, batch in enumerate(loader):
        if config.train.val_batches and b >= config.train.val_batches:
            break
        batch = to_device(batch, runtime)
        out = forward(model, batch, refine=stage != "depthnet", runtime=runtime)
        size = len(batch["depth"])
        for k, v in stage_losses(stage, out, batch, config).items():
            sums[k] = sums.get(k, 0.0) + float(v) * size
        count += size
        cnms = batch["cnm"].cpu() if "cnm" in batch else [None] * len(batch["depth"])
        for pred, gt, K, cnm in zip(out.depth.float().cpu(), batch["depth"].cpu(), batch["K"].cpu(), cnms):
            m = frame_metrics(pred, gt, K, cnm, normal_window=config.loss.normal_window)
            if not math.isfinite(m["abs_rel"]):
                skipped += 1
            else:
                frames += 1
                for k in VAL_METRICS:
                    if k in m and math.isfinite(m[k]):
                        metric_sums[k] = metric_sums.get(k, 0.0) + m[k]
                        metric_counts[k] = metric_counts.get(k, 0) + 1
    result = {f"loss_{k}": v / max(count, 1) for k, v in sums.items()}
    result.update({k: v / metric_counts[k] for k, v in metric_sums.items()})
    result["frames"] = frames
    result["frames_without_valid_depth"] = skipped
    return result


