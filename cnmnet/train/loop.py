"""The training loop of one stage: a :class:`Trainer` runs the optimiser steps; everything around them (the
log, the progress bar, validation, checkpoints, a controlled interruption) is a :class:`Callback`, as in
nerfstudio's ``engine/callbacks.py``.

Per step, in this order: forward, losses, backward (gradient scaling under float16 autocast), gradient clipping,
optimiser step, the counters, then each callback's :meth:`Callback.on_step_end` in list order. At the end of a
stage each callback's :meth:`Callback.on_stage_end`; when a step raises (an interruption included), each
callback's :meth:`Callback.on_abort` before the exception goes on. The data order is a pure function of seed,
epoch and position, so a stage resumed from a checkpoint continues the loss curve of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from cnmnet.config import RunConfig
from cnmnet.data import WindowDataset, batches_per_epoch, make_loader
from cnmnet.model import CNMNet
from cnmnet.runlog import RunLog
from cnmnet.train.checkpoint import LAST_CHECKPOINT, stage_steps, write_checkpoint
from cnmnet.train.objective import set_modes, set_trainable, stage_losses, stage_lr
from cnmnet.train.runtime import Runtime, forward, set_rng_state, to_device
from cnmnet.train.validation import validate
from cnmprep.errors import CnmprepError, InputError

__all__ = ["Callback", "Checkpointing", "Interruption", "Progress", "StageState", "Trainer", "TrainingDiverged",
           "TrainingInterrupted", "TrainLogging", "Validation", "default_callbacks"]


class TrainingDiverged(CnmprepError):
    """A step's loss is not finite: raised before its backward pass, so the weights (and any checkpoint the
    callbacks write on the way out) are those of the last good step."""


class TrainingInterrupted(Exception):
    """Raised by :func:`cnmnet.train.train` when ``stop_after_steps`` is reached (a checkpoint was written first)."""


@dataclasses.dataclass
class StageState:
    """Where a stage is: its name, step budget and counters (all counted in optimiser steps)."""

    stage: str
    total_steps: int
    per_epoch: int
    global_step: int
    median: float
    epoch: int = 0
    batch_in_epoch: int = 0
    stage_step: int = 0
    started: float = 0.0

    @property
    def done(self) -> bool:
        return self.stage_step == self.total_steps

    def checkpoint_state(self, done: bool) -> dict[str, Any]:
        """The run state a checkpoint stores (see :mod:`cnmnet.train.checkpoint`)."""
        return {"stage": self.stage, "stage_done": done, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
                "stage_step": self.stage_step, "global_step": self.global_step, "train_depth_median": self.median}


class Callback:
    """Hooks of :class:`Trainer`; the trainer passes itself (``trainer.state``, ``trainer.optimizer``, ...)."""

    def on_stage_start(self, trainer: Trainer) -> None:
        """Before the first step of a stage (also when it resumes, or has no step left)."""

    def on_step_end(self, trainer: Trainer, terms: dict[str, torch.Tensor]) -> None:
        """After an optimiser step and the counters' update; ``terms``: the step's named loss terms."""

    def on_stage_end(self, trainer: Trainer) -> None:
        """After the last step of a stage."""

    def on_abort(self, trainer: Trainer) -> None:
        """When a step raised (an interruption included), before the exception goes on."""


class Trainer:
    """Trains the stages of one run, one :meth:`run_stage` call each.

    Args:
        model: the network (on ``runtime.device``), trained in place.
        config, runtime: the run's settings and where it runs.
        train_set: the training windows.
        run_dir: the run folder (checkpoints).
        median: the training depth median stored in each checkpoint (metres).
        callbacks: called in this order at each hook (:func:`default_callbacks`).
    """

    def __init__(self, model: CNMNet, config: RunConfig, runtime: Runtime, train_set: WindowDataset, run_dir: Path,
                 median: float, callbacks: list[Callback]) -> None:
        self.model, self.config, self.runtime = model, config, runtime
        self.train_set, self.run_dir, self.median = train_set, run_dir, median
        self.callbacks = callbacks
        self._optimizer: torch.optim.Optimizer | None = None
        self._scaler: torch.amp.GradScaler | None = None  # float16 autocast only
        self._state: StageState | None = None

    @property
    def state(self) -> StageState:
        """The state of the stage being trained (set by :meth:`run_stage`)."""
        if self._state is None:
            raise RuntimeError("Trainer.state is read outside a stage")
        return self._state

    @property
    def optimizer(self) -> torch.optim.Optimizer:
        """The optimiser of the stage being trained (set by :meth:`run_stage`)."""
        if self._optimizer is None:
            raise RuntimeError("Trainer.optimizer is read outside a stage")
        return self._optimizer

    def save(self, path: Path, done: bool, with_optimizer: bool = True) -> None:
        """A checkpoint of the model and the stage's state at ``path`` (the optimiser's too unless told not)."""
        state = self.state.checkpoint_state(done)
        if with_optimizer and self._scaler is not None:
            state["grad_scaler"] = self._scaler.state_dict()
        write_checkpoint(path, self.model, self.config, self.optimizer if with_optimizer else None, state)

    def run_stage(self, stage: str, global_step: int, resume: dict[str, Any] | None) -> int:
        """Train ``stage`` from ``resume`` (a checkpoint of this stage) or from its start; returns the global step
        at its end."""
        config, runtime, t = self.config, self.runtime, self.config.train
        params = set_trainable(self.model, stage)
        optimizer = torch.optim.Adam(params, lr=config.optim.lr, betas=(config.optim.betas[0], config.optim.betas[1]),
                                     weight_decay=config.optim.weight_decay)
        self._optimizer = optimizer
        per_epoch = batches_per_epoch(len(self.train_set), t.batch_size, runtime.world_size)
        state = StageState(stage=stage, total_steps=0, per_epoch=per_epoch, global_step=global_step,
                           median=self.median)
        if resume is not None:
            optimizer.load_state_dict(resume["optimizer"])
            state.epoch, state.batch_in_epoch = resume["epoch"], resume["batch_in_epoch"]
            state.stage_step = resume["stage_step"]
            set_rng_state(resume["rng"])
        net = runtime.wrap(self.model)
        scaler = runtime.grad_scaler()
        if per_epoch == 0:
            raise InputError(f"{len(self.train_set)} training windows are fewer than one batch of {t.batch_size} "
                             "per process")
        state.total_steps = stage_steps(config, stage, len(self.train_set), runtime.world_size)
        if resume is not None and scaler is not None and resume.get("grad_scaler"):
            scaler.load_state_dict(resume["grad_scaler"])  # float16: the loss scale goes on where it was
        self._scaler = scaler
        self._state = state
        for callback in self.callbacks:
            callback.on_stage_start(self)
        state.started = time.perf_counter()
        try:
            while state.stage_step < state.total_steps:
                loader = make_loader(self.train_set, batch_size=t.batch_size, seed=t.seed, epoch=state.epoch,
                                     start_batch=state.batch_in_epoch, num_workers=config.data.num_workers,
                                     multiprocessing_context=config.data.multiprocessing_context or None,
                                     rank=runtime.rank, world_size=runtime.world_size,
                                     pin_memory=runtime.device.type == "cuda")
                for batch in loader:
                    terms = self._step(net, batch, params, scaler)
                    state.stage_step += 1
                    state.global_step += 1
                    state.batch_in_epoch += 1
                    if state.batch_in_epoch == per_epoch:
                        state.epoch, state.batch_in_epoch = state.epoch + 1, 0
                    for callback in self.callbacks:
                        callback.on_step_end(self, terms)
                    if state.done:
                        break
        except BaseException:
            for callback in self.callbacks:
                callback.on_abort(self)
            raise
        for callback in self.callbacks:
            callback.on_stage_end(self)
        return state.global_step

    def _step(self, net: nn.Module, batch: dict[str, Any], params: list[nn.Parameter],
              scaler: torch.amp.GradScaler | None) -> dict[str, torch.Tensor]:
        """One optimiser step on ``batch``; returns the loss terms."""
        state, optimizer = self.state, self.optimizer
        set_modes(self.model, state.stage)
        for group in optimizer.param_groups:
            group["lr"] = stage_lr(self.config, state.stage_step, state.total_steps)
        batch = to_device(batch, self.runtime)
        out = forward(net, batch, state.stage != "depthnet", self.runtime)
        terms = stage_losses(state.stage, out, batch, self.config)
        finite = bool(torch.isfinite(terms["total"]).all())  # one check per step; the terms only to name them
        # every process stops together: one that went on alone would wait in backward's all-reduce for ever
        diverged = self.runtime.ranks_where(not finite)
        if diverged:
            where = ""
            if self.runtime.distributed:
                where = (f"on process{'es' if len(diverged) > 1 else ''} {', '.join(map(str, diverged))} of "
                         f"{self.runtime.world_size}")
            if finite:
                what = where
            else:
                bad = [name for name, value in terms.items() if not bool(torch.isfinite(value).all())]
                what = f"(terms {', '.join(bad)}{'; ' + where if where else ''})"
            raise TrainingDiverged(f"stage {state.stage}, step {state.stage_step + 1}: the loss is not finite "
                                   f"{what}; the weights of step {state.stage_step} are kept")
        optimizer.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(terms["total"]).backward()
            scaler.unscale_(optimizer)
        else:
            terms["total"].backward()
        if self.config.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, self.config.optim.grad_clip)
        if scaler is not None:
            scaler.step(optimizer)
            scaler.update()
        else:
            optimizer.step()
        return terms


def _logged(trainer: Trainer) -> bool:
    """Whether this step is one of the logged ones (every ``train.log_every`` steps, and the stage's last)."""
    state = trainer.state
    return state.stage_step % trainer.config.train.log_every == 0 or state.done


class Progress(Callback):
    """The progress bar on the main process (``train.progress``), or a printed line per logged step where no
    bar shows (not a terminal)."""

    def __init__(self) -> None:
        self.bar: Any = None

    def on_stage_start(self, trainer: Trainer) -> None:
        state = trainer.state
        self.bar = None
        if trainer.config.train.progress and trainer.runtime.is_main:
            from tqdm import tqdm
            self.bar = tqdm(total=state.total_steps, initial=state.stage_step, desc=state.stage, unit="step",
                            dynamic_ncols=True, disable=None, mininterval=2.0)

    def on_step_end(self, trainer: Trainer, terms: dict[str, torch.Tensor]) -> None:
        state = trainer.state
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{float(terms['total'].detach()):.4f}")
        if _logged(trainer) and trainer.config.train.progress and trainer.runtime.is_main and (
                self.bar is None or self.bar.disable):
            print(f"{state.stage} step {state.stage_step}/{state.total_steps} loss "
                  f"{float(terms['total'].detach()):.4f} ({time.perf_counter() - state.started:.0f} s)", flush=True)

    def on_stage_end(self, trainer: Trainer) -> None:
        self.on_abort(trainer)

    def on_abort(self, trainer: Trainer) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class TrainLogging(Callback):
    """A ``kind: "train"`` record in the run log every ``train.log_every`` steps and at the stage's last step."""

    def __init__(self, log: RunLog) -> None:
        self.log = log

    def on_step_end(self, trainer: Trainer, terms: dict[str, torch.Tensor]) -> None:
        state, optimizer = trainer.state, trainer.optimizer
        if _logged(trainer):
            self.log.write({"kind": "train", "stage": state.stage, "step": state.global_step,
                            "stage_step": state.stage_step, "epoch": state.epoch,
                            "time": time.perf_counter() - state.started, "lr": float(optimizer.param_groups[0]["lr"]),
                            **{k: float(v.detach()) for k, v in terms.items()}})


class Validation(Callback):
    """A ``kind: "val"`` record (:func:`cnmnet.train.validation.validate`) every ``train.val_every`` steps inside
    a stage and at its end."""

    def __init__(self, log: RunLog, val_set: WindowDataset) -> None:
        self.log, self.val_set = log, val_set

    def _validate(self, trainer: Trainer) -> None:
        state = trainer.state
        self.log.write({"kind": "val", "stage": state.stage, "step": state.global_step,
                        **validate(trainer.model, self.val_set, trainer.config, trainer.runtime, state.stage)})

    def on_step_end(self, trainer: Trainer, terms: dict[str, torch.Tensor]) -> None:
        state, every = trainer.state, trainer.config.train.val_every
        if every and state.stage_step % every == 0 and state.stage_step < state.total_steps:
            self._validate(trainer)

    def on_stage_end(self, trainer: Trainer) -> None:
        self._validate(trainer)


class Checkpointing(Callback):
    """``last.pt`` (with the optimiser) every ``train.checkpoint_every`` steps and at the stage's last step,
    ``<stage>.pt`` (without) after the stage's last step; written by the main process while the others wait.

    A stage is recorded as done (``last.pt``'s ``stage_done``) only in :meth:`on_stage_end`, after every
    callback before this one (the stage's final validation) has run and ``<stage>.pt`` is written: a run
    killed in between resumes the stage with no step left, which runs the end of the stage again."""

    def __init__(self) -> None:
        self._stage_saved = False  # <stage>.pt written by this process for the stage being trained

    def on_stage_start(self, trainer: Trainer) -> None:
        self._stage_saved = False

    def on_step_end(self, trainer: Trainer, terms: dict[str, torch.Tensor]) -> None:
        state = trainer.state
        if trainer.runtime.is_main:
            if state.done:  # the stage's weights, before its final validation
                trainer.save(trainer.run_dir / f"{state.stage}.pt", True, with_optimizer=False)
                self._stage_saved = True
            if state.stage_step % trainer.config.train.checkpoint_every == 0 or state.done:
                trainer.save(trainer.run_dir / LAST_CHECKPOINT, False)
        trainer.runtime.barrier()

    def on_stage_end(self, trainer: Trainer) -> None:
        state = trainer.state
        if trainer.runtime.is_main:
            if not self._stage_saved:  # a stage resumed with no step left
                trainer.save(trainer.run_dir / f"{state.stage}.pt", True, with_optimizer=False)
            trainer.save(trainer.run_dir / LAST_CHECKPOINT, True)
        trainer.runtime.barrier()


class Interruption(Callback):
    """Stops the run (:class:`TrainingInterrupted`) once ``stop_after_steps`` steps are done in total, after
    writing ``last.pt`` unless this step just wrote it: a controlled interruption for tests and time-sliced
    jobs."""

    def __init__(self, stop_after_steps: int) -> None:
        self.stop_after_steps = stop_after_steps

    def on_step_end(self, trainer: Trainer, terms: dict[str, torch.Tensor]) -> None:
        state = trainer.state
        if state.global_step >= self.stop_after_steps and not state.done:
            if trainer.runtime.is_main and state.stage_step % trainer.config.train.checkpoint_every:
                trainer.save(trainer.run_dir / LAST_CHECKPOINT, False)
            raise TrainingInterrupted(f"stopped after {state.global_step} steps as asked; resume with --resume")


def default_callbacks(log: RunLog, val_set: WindowDataset | None, stop_after_steps: int | None) -> list[Callback]:
    """The callbacks of ``cnmnet train``, in their order: progress, log, validation (with a validation set),
    checkpoints, interruption (with ``stop_after_steps``)."""
    callbacks: list[Callback] = [Progress(), TrainLogging(log)]
    if val_set is not None:
        callbacks.append(Validation(log, val_set))
    callbacks.append(Checkpointing())
    if stop_after_steps is not None:
        callbacks.append(Interruption(stop_after_steps))
    return callbacks
