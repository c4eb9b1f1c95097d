"""GPU readiness check, prepared to run in one short call where a CUDA device is available.

1. CUDA forward/backward of the full paper-preset CNMNet (256 x 192, 2 sources) in float32; the gradient of
   every trainable parameter must be finite.
2. The same under autocast bfloat16 (where supported) and float16 (with a gradient scaler), channels-last,
   compared with float32: relative difference of the predicted depth.
3. A few hundred optimiser steps of the paper preset (``cnmnet.train.train`` itself: batch 4, autocast,
   channels-last, the three stages' losses through the joint stage) on synthetic rooms prepared by the
   pipeline's own jobs (:mod:`benchmarks.synthetic_rooms`), timed after warm-up: steps/s and peak memory.
4. Projected GPU-hours of the paper's full ScanNet schedule: 3 stages x 6 epochs over
   ``--scannet-windows`` training windows (~200 k: ScanNet's ~2 M training frames, one window per 10th frame;
   an assumption stated in the output) at the measured steps/s, batch 4, one GPU.

Without CUDA it prints why and exits 0 (nothing to check). ``python -m benchmarks.gpu_check [--steps 300]``.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path

import click


def check_forward_backward(device, amp_dtype=None, channels_last: bool = False, seed: int = 0) -> dict:
    """One forward/backward of the paper-size model on random inputs; returns depth, finiteness and timings."""
    import torch

    from cnmnet.config import default_model_config
    from cnmnet.model import CNMNet

    torch.manual_seed(seed)
    model = CNMNet(default_model_config()).to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    b, w, h = 2, 256, 192
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(b, 3, h, w, generator=g).to(device)
    src = torch.randn(b, 2, 3, h, w, generator=g).to(device)
    K = torch.tensor([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]]).expand(b, 3, 3).contiguous().to(device)
    ref_pose = torch.eye(4, dtype=torch.float64).expand(b, 4, 4).contiguous().to(device)
    src_pose = ref_pose[:, None].repeat(1, 2, 1, 1)
    src_pose[:, 0, 0, 3], src_pose[:, 1, 0, 3] = 0.1, -0.1
    if channels_last:
        ref = ref.contiguous(memory_format=torch.channels_last)
    torch.cuda.reset_peak_memory_stats(device)
    torch.cuda.synchronize(device)
    start = time.perf_counter()
    context = torch.autocast("cuda", dtype=amp_dtype) if amp_dtype is not None else torch.autocast("cuda",
                                                                                                   enabled=False)
    with context:
        out = model(ref, src, K, ref_pose, src_pose, refine=True)
    loss = out.depth.float().mean() + out.occlusion.float().mean()
    loss.backward()
    torch.cuda.synchronize(device)
    grads_finite = all(torch.isfinite(p.grad).all().item() for p in model.parameters() if p.grad is not None)
    return {"depth": out.depth.float().detach(), "grads_finite": bool(grads_finite),
            "seconds": time.perf_counter() - start, "peak_mib": torch.cuda.max_memory_allocated(device) / 2 ** 20}


def timed_training(root: Path, steps: int) -> dict:
    """``steps`` steps of the paper preset's joint stage (DepthNet + RefineNet, autocast, channels-last) through
    :func:`cnmnet.train.train`; the steps/s is measured from the log's per-record times after the first 20."""
    import torch

    from benchmarks.synthetic_rooms import prepare_rooms
    from cnmnet.config import apply_overrides, preset
    from cnmnet.runlog import read_log
    from cnmnet.train import train

    files = prepare_rooms(root / "data", {"train": (100, 101, 102, 103)}, frames=60, size=(256, 192))
    config = apply_overrides(preset("paper"), [
        f"data.train_windows={files['train']}", f"train.run_dir={root / 'run'}", "train.stage=joint",
        f"train.max_steps={steps}", "train.log_every=10", "train.progress=false", "train.checkpoint_every=100000",
        "data.num_workers=4"])
    torch.cuda.reset_peak_memory_stats()
    train(config)
    records = read_log(root / "run", "train")
    warm = [r for r in records if r["stage_step"] >= 20]
    rate = (warm[-1]["stage_step"] - warm[0]["stage_step"]) / max(warm[-1]["time"] - warm[0]["time"], 1e-9)
    return {"steps": steps, "steps_per_s": rate, "peak_mib": torch.cuda.max_memory_allocated() / 2 ** 20,
            "batch_size": config.train.batch_size, "final_loss": records[-1]["total"]}


def projected_gpu_hours(steps_per_s: float, windows: int, batch_size: int = 4, epochs: int = 6,
                        stages: int = 3) -> float:
    """GPU-hours of ``stages`` x ``epochs`` epochs over ``windows`` windows at ``steps_per_s`` (one GPU)."""
    if steps_per_s <= 0 or windows <= 0 or batch_size <= 0:
        raise ValueError(f"need positive steps/s, windows, batch size; got {steps_per_s}, {windows}, {batch_size}")
    steps = stages * epochs * math.ceil(windows / batch_size)
    return steps / steps_per_s / 3600.0


@click.command()
@click.option("--steps", default=300, show_default=True, help="Timed training steps of the paper preset.")
@click.option("--scannet-windows", default=200_000, show_default=True,
              help="Training windows of the full ScanNet schedule (assumption for the projection).")
@click.option("-o", "--output", default=None, help="Write the results as JSON here too.")
def main(steps: int, scannet_windows: int, output: str | None) -> None:
    """Run the GPU checks (skips with exit 0 without CUDA)."""
    import torch

    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; nothing checked (skipped)")
        return
    device = torch.device("cuda")
    report: dict = {"device": torch.cuda.get_device_name(device), "torch": torch.__version__}
    fp32 = check_forward_backward(device)
    report["fp32"] = {k: v for k, v in fp32.items() if k != "depth"}
    dtypes = [("bf16", torch.bfloat16)] if torch.cuda.is_bf16_supported() else []
    dtypes.append(("fp16", torch.float16))
    for name, dtype in dtypes:
        r = check_forward_backward(device, dtype, channels_last=True)
        rel = ((r["depth"] - fp32["depth"]).abs() / fp32["depth"].abs().clamp_min(1e-6)).mean().item()
        report[f"{name}_channels_last"] = {**{k: v for k, v in r.items() if k != "depth"},
                                           "mean_rel_diff_vs_fp32": rel}
    with tempfile.TemporaryDirectory() as tmp:
        report["training"] = timed_training(Path(tmp), steps)
    rate = report["training"]["steps_per_s"]
    report["projection"] = {
        "scannet_windows": scannet_windows, "schedule": "3 stages x 6 epochs, batch 4, one GPU",
        "gpu_hours": projected_gpu_hours(rate, scannet_windows, report["training"]["batch_size"])}
    text = json.dumps(report, indent=1)
    print(text)
    if output:
        Path(output).write_text(text)
    ok = report["fp32"]["grads_finite"] and all(report[f"{n}_channels_last"]["grads_finite"] for n, _ in dtypes)
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
