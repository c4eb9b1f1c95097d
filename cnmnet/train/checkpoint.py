"""Checkpoints and the run folder: writing a checkpoint with the run state (atomically, through
:func:`cnmnet.official.save_checkpoint`), the checks before a run resumes from one, and the folder's rules.

A checkpoint (``last.pt`` to resume, ``<stage>.pt`` when a stage ends) has the layout of
:func:`cnmnet.official.save_checkpoint` plus the run state: ``run_config``, ``loss_config``, ``optimizer``,
``stage``, ``stage_done``, ``epoch``, ``batch_in_epoch``, ``stage_step``, ``global_step``, ``rng`` (torch, CUDA,
numpy, python) and ``train_depth_median``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from cnmnet.config import RunConfig
from cnmnet.data import batches_per_epoch
from cnmnet.model import CNMNet
from cnmnet.official import save_checkpoint
from cnmnet.runlog import LOG_NAME
from cnmnet.train.objective import stage_loss_config
from cnmnet.train.runtime import rng_state
from cnmprep.errors import InputError

__all__ = ["CONFIG_NAME", "LAST_CHECKPOINT", "RESUMABLE_CHANGES", "prepare_run_dir", "reconcile_resume",
           "stage_steps", "write_checkpoint"]

LAST_CHECKPOINT = "last.pt"
CONFIG_NAME = "config.yaml"


def write_checkpoint(path: Path, model: CNMNet, config: RunConfig, optimizer: torch.optim.Optimizer | None,
                     state: dict[str, Any]) -> Path:
    extra = {"run_config": config.to_dict(), "loss_config": stage_loss_config(config).to_dict(), **state,
             "rng": rng_state()}
    if optimizer is not None:
        extra["optimizer"] = optimizer.state_dict()
    return save_checkpoint(path, model, model.config, **extra)


RESUMABLE_CHANGES = ("train.max_steps", "train.epochs_depthnet", "train.epochs_refinenet", "train.epochs_joint",
                     "train.progress", "train.device", "train.run_dir", "data.num_workers",
                     "data.multiprocessing_context", "data.verify", "train.val_every", "train.log_every",
                     "train.checkpoint_every")
"""Settings a resumed run may change; any other difference from the checkpoint's settings is refused."""


def _flat(values: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in values.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def stage_steps(config: RunConfig, stage: str, num_windows: int, world_size: int = 1) -> int:
    """Optimiser steps of ``stage`` under ``config``: whole epochs, capped by ``train.max_steps`` (> 0)."""
    total = batches_per_epoch(num_windows, config.train.batch_size, world_size) * config.epochs(stage)
    return min(total, config.train.max_steps) if config.train.max_steps else total


def reconcile_resume(path: Path, config: RunConfig, checkpoint: dict[str, Any], num_windows: int,
                     world_size: int = 1) -> dict[str, Any]:
    """Check that a run can resume from ``checkpoint`` under ``config``; returns the checkpoint to resume from.

    Only the :data:`RESUMABLE_CHANGES` may differ from the settings the checkpoint was trained with. A new
    step budget (``--max-steps``, epochs) continues the checkpoint's stage to its new total, also after that
    stage had finished; it is refused (InputError) when a stage already finished would change its length
    (it cannot be re-opened once a later stage started from it) or when the stage has already trained
    past the new total. So ``config.yaml`` only ever describes what was trained.
    """
    from cnmnet.config import config_from_dict

    saved = config_from_dict(checkpoint["run_config"], str(path))
    old, new = _flat(json.loads(json.dumps(saved.to_dict()))), _flat(json.loads(json.dumps(config.to_dict())))
    changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
    refused = [k for k in changed if k not in RESUMABLE_CHANGES]
    if refused:
        diff = "; ".join(f"{k} {old.get(k)!r} -> {new.get(k)!r}" for k in refused[:6])
        raise InputError(f"{path}: the run was trained with other settings ({diff}); resume with the same "
                         "settings, or start again with --overwrite or another -o folder")
    stages = config.stages()
    current = checkpoint["stage"]
    if current not in stages:
        return checkpoint
    for stage in stages[: stages.index(current)]:
        before, after = stage_steps(saved, stage, num_windows, world_size), stage_steps(config, stage, num_windows,
                                                                                        world_size)
        if before != after:
            raise InputError(f"{path}: stage {stage} finished after {before} steps; the new settings make it "
                             f"{after} steps, and a finished stage cannot be re-opened once {current} started "
                             "from it: start again with --overwrite or another -o folder")
    total = stage_steps(config, current, num_windows, world_size)
    done = int(checkpoint["stage_step"])
    if total < done:
        raise InputError(f"{path}: stage {current} has already trained {done} steps, more than the new total "
                         f"{total}; start again with --overwrite or another -o folder")
    if checkpoint["stage_done"] and total > done:
        checkpoint = {**checkpoint, "stage_done": False}  # continue the stage to its new total
    return checkpoint


def prepare_run_dir(config: RunConfig, resume: bool, overwrite: bool) -> Path:
    """Create the run folder; refuse to clobber a finished or started run unless ``resume``/``overwrite``."""
    run_dir = Path(config.train.run_dir)
    has_run = (run_dir / CONFIG_NAME).exists() or (run_dir / LAST_CHECKPOINT).exists()
    if has_run and not resume and not overwrite:
        raise InputError(f"{run_dir}: already holds a run; use --resume to continue it or --overwrite to restart")
    if overwrite and not resume:
        for name in (LAST_CHECKPOINT, LOG_NAME, CONFIG_NAME, *(f"{s}.pt" for s in ("depthnet", "refinenet", "joint"))):
            (run_dir / name).unlink(missing_ok=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


