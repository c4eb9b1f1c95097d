"""Training of CNMNet from shards and windows, in the paper's three stages.

Read top to bottom:

1. ``train(config)`` sets up the device (CUDA with autocast and channels-last when available, or CPU;
   DistributedDataParallel when launched by ``torchrun``), the run folder (``config.yaml``, ``log.jsonl``,
   checkpoints) and the data.
2. It runs the stages of ``config.train.stage`` in order: "depthnet" (DepthNet alone, loss l_d + lambda l_n),
   "refinenet" (DepthNet frozen, occlusion-aware RefineNet loss), "joint" (both networks, the sum of both
   losses). Each stage has its own Adam optimiser (lr 1e-4, betas (0.9, 0.999), weight decay 1e-5 by default).
3. Within a stage, ``_run_stage`` loops over epochs and batches: forward, losses, backward, step, a log line
   every ``log_every`` steps, validation every ``val_every`` steps and at the end of the stage, and a
   checkpoint every ``checkpoint_every`` steps and at the end of the stage.

Checkpoints (``last.pt`` to resume, ``<stage>.pt`` when a stage ends) use the layout of
:func:`cnmnet.official.save_checkpoint` plus the run state: ``run_config``, ``optimizer``, ``stage``,
``epoch``, ``batch_in_epoch``, ``stage_step``, ``global_step``, ``rng`` (torch, CUDA, numpy, python) and
``train_depth_median``. Resuming restores all of it and the data order (a pure function of seed, epoch and
position), so a resumed run reproduces the loss curve of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from cnmnet.config import RunConfig, save_config
from cnmnet.data import WindowDataset, batches_per_epoch, make_loader
from cnmnet.losses import LossConfig, depthnet_loss, refinenet_loss
from cnmnet.model import CNMNet, CNMNetOutput
from cnmnet.official import load_checkpoint, save_checkpoint
from cnmnet.runlog import LOG_NAME, RunLog
from cnmprep.errors import InputError

LAST_CHECKPOINT = "last.pt"
CONFIG_NAME = "config.yaml"


class TrainingInterrupted(Exception):
    """Raised by :func:`train` when ``stop_after_steps`` is reached (a checkpoint was written first)."""


# --------------------------------------------------------------------------------------------- device setup
@dataclasses.dataclass
class Runtime:
    """Where and how this process trains."""

    device: torch.device
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    amp_dtype: torch.dtype | None = None
    channels_last: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_runtime(config: RunConfig) -> Runtime:
    """Pick the device; join the process group when launched by ``torchrun`` (WORLD_SIZE > 1)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    want = config.train.device
    if want == "auto":
        want = "cuda" if torch.cuda.is_available() else "cpu"
    if want.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"train.device is {config.train.device!r} but CUDA is not available")
    if want == "cuda":
        want = f"cuda:{local_rank}"
    device = torch.device(want)
    if world_size > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    amp_dtype = None
    if device.type == "cuda" and config.train.amp:
        amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return Runtime(device=device, rank=rank, world_size=world_size, local_rank=local_rank, amp_dtype=amp_dtype,
                   channels_last=device.type == "cuda" and config.train.channels_last)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Every RNG state, in types a weights-only ``torch.load`` accepts."""
    np_state = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]), int(np_state[3]),
                  float(np_state[4])],
        "python": list(random.getstate()[1]),
        "python_version": int(random.getstate()[0]),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate((state["python_version"], tuple(state["python"]), None))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ------------------------------------------------------------------------------------------------- data
def build_datasets(config: RunConfig) -> tuple[WindowDataset, WindowDataset | None]:
    """Training and (optional) validation datasets of ``config.data``."""
    d = config.data
    if not d.train_windows:
        raise InputError("data.train_windows is empty: give the windows file to train on")
    size = (d.width, d.height)
    depth_range = tuple(d.depth_range) if d.depth_range else None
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
    if len(train_set) == 0:
        raise InputError(f"{d.train_windows}: no training windows (split {d.train_split!r})")
    return train_set, val_set


def to_device(batch: dict[str, Any], runtime: Runtime) -> dict[str, Any]:
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            v = v.to(runtime.device, non_blocking=True)
            if v.dtype == torch.float32 and runtime.channels_last and v.ndim == 4 and k == "ref_image":
                v = v.contiguous(memory_format=torch.channels_last)
        out[k] = v
    return out


# ------------------------------------------------------------------------------------------------ model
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


def forward(model: nn.Module, batch: dict[str, Any], refine: bool, runtime: Runtime) -> CNMNetOutput:
    amp = torch.autocast(runtime.device.type, dtype=runtime.amp_dtype) if runtime.amp_dtype else nullcontext()
    with amp:
        return model(batch["ref_image"], batch["src_images"], batch["K"], batch["ref_cam_to_world"],
                     batch["src_cam_to_world"], refine=refine)


def _as_float(out: CNMNetOutput) -> CNMNetOutput:
    """Outputs in float32 (losses and normals always run in full precision)."""
    f = lambda t: None if t is None else t.float()  # noqa: E731
    return CNMNetOutput([tuple(f(t) for t in s) for s in out.initial_idepths], [f(t) for t in out.features],
                        [f(t) for t in out.pair_idepths], [f(t) for t in out.pair_occlusions], f(out.idepth),
                        f(out.depth), f(out.occlusion))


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
    terms["total"] = sum(v for k, v in terms.items() if k.endswith("_total"))
    return terms


# ----------------------------------------------------------------------------------------- checkpoints
def write_checkpoint(path: Path, model: CNMNet, config: RunConfig, optimizer: torch.optim.Optimizer | None,
                     state: dict[str, Any]) -> Path:
    extra = {"run_config": config.to_dict(), "loss_config": stage_loss_config(config).to_dict(), **state,
             "rng": rng_state()}
    if optimizer is not None:
        extra["optimizer"] = optimizer.state_dict()
    return save_checkpoint(path, model, model.config, **extra)


def _raw(model: nn.Module) -> CNMNet:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


VAL_METRICS = ("abs_rel", "rmse", "delta1", "normals_vs_gt_depth.mean", "normals_vs_gt_depth.median",
               "normals_vs_gt_depth.pct_11_25", "normals_vs_cnm.mean")
"""Metrics logged by each validation (``kind: "val"`` records)."""


@torch.no_grad()
def validate(model: CNMNet, val_set: WindowDataset, config: RunConfig, runtime: Runtime, stage: str
             ) -> dict[str, float]:
    """Mean losses, depth metrics and the normal angles of the predicted depth over the validation set.

    Metrics are those of :func:`cnmnet.evaluate.frame_metrics` at the network size (the protocol's depth range;
    normals of the predicted depth against the normals of the GT depth and against the CNM), averaged over
    frames: keys ``loss_<term>``, :data:`VAL_METRICS` and ``frames``.
    """
    from cnmnet.evaluate import frame_metrics

    model.eval()
    loader = make_loader(val_set, batch_size=config.train.batch_size, shuffle=False, drop_last=False,
                         num_workers=0)
    sums: dict[str, float] = {}
    metric_sums: dict[str, float] = {}
    metric_counts: dict[str, int] = {}
    count = frames = 0
    for b, batch in enumerate(loader):
        if config.train.val_batches and b >= config.train.val_batches:
            break
        batch = to_device(batch, runtime)
        out = forward(model, batch, refine=stage != "depthnet", runtime=runtime)
        for k, v in stage_losses(stage, out, batch, config).items():
            sums[k] = sums.get(k, 0.0) + float(v)
        count += 1
        cnms = batch["cnm"].cpu() if "cnm" in batch else [None] * len(batch["depth"])
        for pred, gt, K, cnm in zip(out.depth.float().cpu(), batch["depth"].cpu(), batch["K"].cpu(), cnms):
            m = frame_metrics(pred, gt, K, cnm, normal_window=config.loss.normal_window)
            if math.isfinite(m["abs_rel"]):
                frames += 1
                for k in VAL_METRICS:
                    if k in m and math.isfinite(m[k]):
                        metric_sums[k] = metric_sums.get(k, 0.0) + m[k]
                        metric_counts[k] = metric_counts.get(k, 0) + 1
    result = {f"loss_{k}": v / max(count, 1) for k, v in sums.items()}
    result.update({k: v / metric_counts[k] for k, v in metric_sums.items()})
    result["frames"] = frames
    return result


# ---------------------------------------------------------------------------------------------- stages
def stage_lr(config: RunConfig, stage_step: int, total_steps: int) -> float:
    """Learning rate of the step after ``stage_step`` of ``total_steps`` (``optim.lr_schedule``)."""
    if config.optim.lr_schedule == "cosine" and total_steps > 0:
        return config.optim.lr * 0.5 * (1.0 + math.cos(math.pi * stage_step / total_steps))
    return config.optim.lr


def _run_stage(stage: str, model: CNMNet, config: RunConfig, runtime: Runtime, train_set: WindowDataset,
               val_set: WindowDataset | None, log: RunLog, run_dir: Path, resume: dict[str, Any] | None,
               global_step: int, stop_after_steps: int | None, median: float) -> int:
    """Train one stage; returns the global step at its end."""
    t = config.train
    params = set_trainable(model, stage)
    optimizer = torch.optim.Adam(params, lr=config.optim.lr, betas=tuple(config.optim.betas),
                                 weight_decay=config.optim.weight_decay)
    epoch = batch_in_epoch = stage_step = 0
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        epoch, batch_in_epoch, stage_step = resume["epoch"], resume["batch_in_epoch"], resume["stage_step"]
        set_rng_state(resume["rng"])
    net: nn.Module = model
    if runtime.distributed:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[runtime.device.index] if runtime.device.type == "cuda" else None)
    scaler = torch.amp.GradScaler("cuda") if runtime.amp_dtype == torch.float16 else None
    per_epoch = batches_per_epoch(len(train_set), t.batch_size, runtime.world_size)
    if per_epoch == 0:
        raise InputError(f"{len(train_set)} training windows are fewer than one batch of {t.batch_size} per process")
    total_steps = per_epoch * config.epochs(stage)
    if t.max_steps:
        total_steps = min(total_steps, t.max_steps)
    refine = stage != "depthnet"

    def state(done: bool) -> dict[str, Any]:
        return {"stage": stage, "stage_done": done, "epoch": epoch, "batch_in_epoch": batch_in_epoch,
                "stage_step": stage_step, "global_step": global_step, "train_depth_median": median}

    progress = None
    if t.progress and runtime.is_main:
        from tqdm import tqdm
        progress = tqdm(total=total_steps, initial=stage_step, desc=stage, unit="step", dynamic_ncols=True,
                        disable=None, mininterval=2.0)
    started = time.perf_counter()
    while stage_step < total_steps:
        loader = make_loader(train_set, batch_size=t.batch_size, seed=t.seed, epoch=epoch,
                             start_batch=batch_in_epoch, num_workers=config.data.num_workers,
                             multiprocessing_context=config.data.multiprocessing_context or None,
                             rank=runtime.rank, world_size=runtime.world_size,
                             pin_memory=runtime.device.type == "cuda")
        for batch in loader:
            set_modes(model, stage)
            for group in optimizer.param_groups:
                group["lr"] = stage_lr(config, stage_step, total_steps)
            batch = to_device(batch, runtime)
            out = forward(net, batch, refine, runtime)
            terms = stage_losses(stage, out, batch, config)
            optimizer.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(terms["total"]).backward()
                scaler.unscale_(optimizer)
            else:
                terms["total"].backward()
            if config.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, config.optim.grad_clip)
            if scaler is not None:
                scaler.step(optimizer)
                scaler.update()
            else:
                optimizer.step()
            stage_step += 1
            global_step += 1
            batch_in_epoch += 1
            if batch_in_epoch == per_epoch:
                epoch, batch_in_epoch = epoch + 1, 0
            if progress is not None:
                progress.update(1)
                progress.set_postfix(loss=f"{float(terms['total'].detach()):.4f}")
            if stage_step % t.log_every == 0 or stage_step == total_steps:
                log.write({"kind": "train", "stage": stage, "step": global_step, "stage_step": stage_step,
                           "epoch": epoch, "time": time.perf_counter() - started,
                           "lr": float(optimizer.param_groups[0]["lr"]),
                           **{k: float(v.detach()) for k, v in terms.items()}})
                if t.progress and runtime.is_main and (progress is None or progress.disable):
                    print(f"{stage} step {stage_step}/{total_steps} loss {float(terms['total'].detach()):.4f} "
                          f"({time.perf_counter() - started:.0f} s)", flush=True)
            if val_set is not None and t.val_every and stage_step % t.val_every == 0 and stage_step < total_steps:
                log.write({"kind": "val", "stage": stage, "step": global_step,
                           **validate(model, val_set, config, runtime, stage)})
            done = stage_step == total_steps
            if runtime.is_main and (stage_step % t.checkpoint_every == 0 or done):
                write_checkpoint(run_dir / LAST_CHECKPOINT, model, config, optimizer, state(done))
            if runtime.distributed:
                dist.barrier()
            if stop_after_steps is not None and global_step >= stop_after_steps and not done:
                if runtime.is_main and stage_step % t.checkpoint_every:
                    write_checkpoint(run_dir / LAST_CHECKPOINT, model, config, optimizer, state(False))
                if progress is not None:
                    progress.close()
                raise TrainingInterrupted(f"stopped after {global_step} steps as asked; resume with --resume")
            if done:
                break
    if progress is not None:
        progress.close()
    if val_set is not None:
        log.write({"kind": "val", "stage": stage, "step": global_step,
                   **validate(model, val_set, config, runtime, stage)})
    if runtime.is_main:
        write_checkpoint(run_dir / f"{stage}.pt", model, config, None, state(True))
    return global_step


# ------------------------------------------------------------------------------------------------ main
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
    if runtime.distributed:
        dist.barrier()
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
        model.to(memory_format=torch.channels_last)
    train_set, val_set = build_datasets(config)
    if checkpoint is not None:
        checkpoint = reconcile_resume(run_dir / LAST_CHECKPOINT, config, checkpoint, len(train_set),
                                      runtime.world_size)
    if runtime.is_main:
        save_config(config, run_dir / CONFIG_NAME)
    median = float(checkpoint["train_depth_median"]) if checkpoint else train_set.depth_median()
    if checkpoint is None and not config.train.init_checkpoint and config.train.init_depth_bias == "median":
        init_depth_heads(model, median)
    log = RunLog(run_dir, runtime.is_main, None if checkpoint is None else int(checkpoint["global_step"]))
    global_step = int(checkpoint["global_step"]) if checkpoint else 0
    stages = config.stages()
    if checkpoint is not None and checkpoint["stage"] not in stages:
        raise InputError(f"{run_dir / LAST_CHECKPOINT}: checkpoint of stage {checkpoint['stage']!r}, this run trains "
                         f"{stages}")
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
            global_step = _run_stage(stage, model, config, runtime, train_set, val_set, log, run_dir, stage_resume,
                                     global_step, stop_after_steps, median)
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


if __name__ == "__main__":
    main_torchrun()
