"""``train(config)``: one training run, from its settings to its run folder.

1. Sets up the device (:mod:`cnmnet.train.runtime`: CUDA with autocast and channels-last when available, or CPU;
   DistributedDataParallel when launched by ``torchrun``), the run folder (``config.yaml``, ``log.jsonl``,
   checkpoints: :mod:`cnmnet.train.checkpoint`) and the data.
2. Runs the stages of ``config.train.stage`` in order (:mod:`cnmnet.train.objective`): "depthnet" (DepthNet alone,
   loss l_d + lambda l_n), "refinenet" (DepthNet frozen, occlusion-aware RefineNet loss), "joint" (both
   networks, the sum of both losses), each with its own Adam optimiser (lr 1e-4, betas (0.9, 0.999), weight decay
   1e-5 by default), through the :class:`~cnmnet.train.loop.Trainer` and its callbacks (log, progress,
   validation, checkpoints, interruption).

Resuming restores the model, the optimiser, the RNG states and the data position from ``last.pt``, so a resumed
run reproduces the loss curve of an uninterrupted one.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.distributed as dist

from cnmnet.config import RunConfig, save_config
from cnmnet.data import WindowDataset
from cnmnet.model import CNMNet
from cnmnet.official import load_checkpoint
from cnmnet.runlog import RunLog
from cnmnet.train.checkpoint import CONFIG_NAME, LAST_CHECKPOINT, prepare_run_dir, reconcile_resume, stage_steps
from cnmnet.train.loop import Trainer, TrainingInterrupted, default_callbacks
from cnmnet.train.objective import init_depth_heads
from cnmnet.train.runtime import seed_everything, setup_runtime
from cnmprep.errors import InputError

__all__ = ["build_datasets", "main_torchrun", "train"]


def build_datasets(config: RunConfig) -> tuple[WindowDataset, WindowDataset | None]:
    """Training and (optional) validation datasets of ``config.data``.

    With normal supervision (``train.normal_supervision`` "cnm" or "normal") every shard, the validation ones
    too, must have CNM fields: the validation losses are the training objective's terms. A validation shard
    without them is refused here (InputError naming the windows file and the shard), before any step, not at
    the end of the first stage."""
    d = config.data
    if not d.train_windows:
        raise InputError("data.train_windows is empty: give the windows file to train on")
    size = (d.width, d.height)
    depth_range = (d.depth_range[0], d.depth_range[1]) if d.depth_range else None  # validated: [min, max]
    load_cnm = config.train.normal_supervision != "none"
    train_set = WindowDataset(d.train_windows, size=size, num_sources=d.num_sources, preprocessing=d.preprocessing,
                              depth_range=depth_range, load_cnm=load_cnm, augment=d.augment,
                              jitter_brightness=d.jitter_brightness, jitter_contrast=d.jitter_contrast,
                              seed=config.train.seed, split=d.train_split or None, verify=d.verify)
    val_set = None
    if d.val_windows:
        val_set = WindowDataset(d.val_windows, size=size, num_sources=d.num_sources, preprocessing=d.preprocessing,
                                depth_range=depth_range, load_cnm="auto", augment="none",
                                split=d.val_split or None, verify=d.verify)
        without = sorted(str(p) for p, s in val_set.shards.items() if not s.has_cnm)
        if load_cnm and without:
            raise InputError(f"{d.val_windows}: validation shard {without[0]} has no CNM fields, and "
                             f"train.normal_supervision={config.train.normal_supervision!r} validates the normal "
                             "loss terms against them: run `cnmprep build-cnm` on the validation scans, validate "
                             "on other windows, or set data.val_windows='' (no validation)")
    if len(train_set) == 0:
        raise InputError(f"{d.train_windows}: no training windows (split {d.train_split!r})")
    return train_set, val_set


def train(config: RunConfig, *, resume: bool = False, overwrite: bool = False,
          stop_after_steps: int | None = None) -> Path:
    """Train CNMNet as ``config`` says; returns the run folder.

    Args:
        config: every setting (:class:`cnmnet.config.RunConfig`); saved as ``<run_dir>/config.yaml`` and inside
            every checkpoint.
        resume: continue from ``<run_dir>/last.pt`` (optimiser, RNG, data position restored); a run whose
            stages are all done returns at once.
        overwrite: start again in a run folder that already holds a run.
        stop_after_steps: stop (raising :class:`TrainingInterrupted`) after this many optimiser steps in total,
            with a checkpoint written: a controlled interruption, for tests and time-sliced jobs.
    Returns:
        The run folder, holding ``config.yaml``, ``log.jsonl``, ``last.pt`` and ``<stage>.pt`` per stage done.
    """
    config.validate()
    runtime = setup_runtime(config)
    run_dir = prepare_run_dir(config, resume, overwrite) if runtime.is_main else Path(config.train.run_dir)
    runtime.barrier()
    checkpoint = None
    if resume and (run_dir / LAST_CHECKPOINT).exists():
        model, checkpoint = load_checkpoint(run_dir / LAST_CHECKPOINT, map_location="cpu")
        if model.config != config.model:
            raise InputError(f"{run_dir / LAST_CHECKPOINT}: model {model.config} differs from the config's "
                             f"{config.model}")
    else:
        seed_everything(config.train.seed)
        model = CNMNet(config.model)
        if config.train.init_checkpoint:
            init, _ = load_checkpoint(config.train.init_checkpoint, map_location="cpu")
            if init.config != config.model:
                raise InputError(f"{config.train.init_checkpoint}: model {init.config} differs from {config.model}")
            model.load_state_dict(init.state_dict())
    model.to(runtime.device)
    if runtime.channels_last:
        model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # a documented keyword the stubs lack
    train_set, val_set = build_datasets(config)
    if checkpoint is not None:
        checkpoint = reconcile_resume(run_dir / LAST_CHECKPOINT, config, checkpoint, len(train_set),
                                      runtime.world_size)
        if checkpoint["stage_done"] and not (run_dir / f"{checkpoint['stage']}.pt").exists():
            # an older run killed at the end of a stage (last.pt said done before <stage>.pt was written):
            # the end of the stage (final validation, <stage>.pt) runs again
            checkpoint = {**checkpoint, "stage_done": False}
    if runtime.is_main:
        save_config(config, run_dir / CONFIG_NAME)
    median = float(checkpoint["train_depth_median"]) if checkpoint else train_set.depth_median()
    if checkpoint is None and not config.train.init_checkpoint and config.train.init_depth_bias == "median":
        init_depth_heads(model, median)
    redo_end = None  # a stage resumed with no step left runs its end again: its final validation is redone
    if checkpoint is not None and not checkpoint["stage_done"] and checkpoint["stage"] in config.stages() and \
            int(checkpoint["stage_step"]) == stage_steps(config, checkpoint["stage"], len(train_set),
                                                         runtime.world_size):
        redo_end = str(checkpoint["stage"])
    log = RunLog(run_dir, runtime.is_main, None if checkpoint is None else int(checkpoint["global_step"]),
                 drop_val_of=redo_end)
    global_step = int(checkpoint["global_step"]) if checkpoint else 0
    stages = config.stages()
    if checkpoint is not None and checkpoint["stage"] not in stages:
        raise InputError(f"{run_dir / LAST_CHECKPOINT}: checkpoint of stage {checkpoint['stage']!r}, this run trains "
                         f"{stages}")
    trainer = Trainer(model, config, runtime, train_set, run_dir, median,
                      default_callbacks(log, val_set, stop_after_steps))
    try:
        for stage in stages:
            stage_resume = None
            if checkpoint is not None:
                done_index = stages.index(checkpoint["stage"])
                if stages.index(stage) < done_index or (stage == checkpoint["stage"] and checkpoint["stage_done"]):
                    continue
                if stage == checkpoint["stage"]:
                    stage_resume = checkpoint
            if stop_after_steps is not None and global_step >= stop_after_steps:
                raise TrainingInterrupted(f"stopped after {global_step} steps as asked, before stage {stage}; "
                                          "resume with --resume")
            global_step = trainer.run_stage(stage, global_step, stage_resume)
    finally:
        log.close()
    if runtime.is_main:
        from cnmnet.plots import write_run_curves
        from cnmnet.previews import have_matplotlib, warn_no_matplotlib

        if have_matplotlib():
            write_run_curves(run_dir)
        else:
            warn_no_matplotlib(f"{run_dir / 'curves.png'}")
    return run_dir


def main_torchrun() -> None:
    """Entry point for ``torchrun -m cnmnet.train CONFIG [section.field=value ...]`` (multi-GPU)."""
    import sys

    from cnmnet.config import apply_overrides, load_config

    args = sys.argv[1:]
    if not args:
        raise SystemExit("usage: torchrun --nproc_per_node=N -m cnmnet.train CONFIG.yaml [section.field=value ...]"
                         " [--resume]")
    resume = "--resume" in args
    args = [a for a in args if a != "--resume"]
    config = apply_overrides(load_config(args[0]), args[1:])
    try:
        train(config, resume=resume or Path(config.train.run_dir, LAST_CHECKPOINT).exists())
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
