"""Where and how a training process runs: the device, DistributedDataParallel under ``torchrun``, mixed precision
(autocast, gradient scaling), the RNG states a checkpoint carries, and moving batches to the device."""

from __future__ import annotations

import dataclasses
import os
import random
from contextlib import nullcontext
from typing import Any, cast

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from cnmnet.config import RunConfig
from cnmnet.model import CNMNet, CNMNetOutput
from cnmprep.errors import InputError

__all__ = ["Runtime", "forward", "rng_state", "seed_everything", "set_rng_state", "setup_runtime", "to_device"]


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

    def wrap(self, model: CNMNet) -> nn.Module:
        """The module the training steps call: ``model`` itself, or DistributedDataParallel over it."""
        if not self.distributed:
            return model
        return nn.parallel.DistributedDataParallel(
            model, device_ids=[self.device.index] if self.device.type == "cuda" else None)

    def grad_scaler(self) -> torch.amp.GradScaler | None:
        """A gradient scaler for float16 autocast (bfloat16 and float32 need none)."""
        return torch.amp.GradScaler("cuda") if self.amp_dtype == torch.float16 else None

    def ranks_where(self, flag: bool) -> list[int]:
        """The ranks whose ``flag`` is true, the same list on every process (one all-reduce when distributed):
        a decision every process must take together, such as stopping."""
        if not self.distributed:
            return [self.rank] if flag else []
        flags = torch.zeros(self.world_size, dtype=torch.int32, device=self.device)
        flags[self.rank] = int(flag)
        dist.all_reduce(flags, op=dist.ReduceOp.SUM)
        return [int(r) for r in torch.nonzero(flags).flatten().tolist()]

    def barrier(self) -> None:
        """Wait for every process (a no-op in a single process)."""
        if self.distributed:
            dist.barrier()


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
    np_state = cast(tuple[Any, ...], np.random.get_state())  # the legacy tuple form (the default)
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


def to_device(batch: dict[str, Any], runtime: Runtime) -> dict[str, Any]:
    """The batch's tensors on the runtime's device (the reference image channels-last when the runtime is)."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            v = v.to(runtime.device, non_blocking=True)
            if v.dtype == torch.float32 and runtime.channels_last and v.ndim == 4 and k == "ref_image":
                v = v.contiguous(memory_format=torch.channels_last)
        out[k] = v
    return out


def forward(model: nn.Module, batch: dict[str, Any], refine: bool, runtime: Runtime) -> CNMNetOutput:
    """The network on a batch (on the device), under autocast when the runtime uses mixed precision."""
    amp = torch.autocast(runtime.device.type, dtype=runtime.amp_dtype) if runtime.amp_dtype else nullcontext()
    with amp:
        return model(batch["ref_image"], batch["src_images"], batch["K"], batch["ref_cam_to_world"],
                     batch["src_cam_to_world"], refine=refine)
