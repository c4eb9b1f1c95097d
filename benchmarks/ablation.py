"""The paper's ablation in miniature: depth-only supervision vs the CNM normal constraint, same budget and seed.

Synthetic rooms (``cnmprep.synth``) are converted to shards and given their CNM by the pipeline's own jobs
(``cnmprep.convert``, ``cnmprep.cnm``); windows are 3 views with interval 10, middle reference. The small
model of the demo preset is trained twice through the three stages (``--stage depthnet``: DepthNet alone),
with ``train.normal_supervision`` ``none`` and ``cnm``, everything else equal (seed, data order, steps).
Both are evaluated on a held-out room with the release's protocol: depth metrics, and the normals of the
predicted depth against the normals of the GT depth and against the CNM. Whichever way the numbers go,
they are reported as measured.

    python -m benchmarks.ablation            # ~5 min on 2 idle CPU cores, < 20 min when they are shared
    python -m benchmarks.ablation --quick    # smoke run, a few minutes
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import click

TRAIN_SEEDS = (11, 12)
TEST_SEED = 13


def prepare_synthetic(root: Path, *, frames: int, size: tuple[int, int], interval: int = 10) -> tuple[Path, Path]:
    """Synthetic rooms -> shards -> CNM shards -> windows. Returns (train windows, test windows) paths."""
    from cnmprep.cnm import CnmConfig, CnmTask, build_cnm_shard
    from cnmprep.convert import ConvertConfig, ScanTask, convert_scan
    from cnmprep.synth import SynthConfig, generate_sequence, write_layout

    files = {}
    for split, seeds in (("train", TRAIN_SEEDS), ("test", (TEST_SEED,))):
        lines = []
        for seed in seeds:
            scan = f"room{seed}_seq-01"
            seq = generate_sequence(SynthConfig(seed=seed, num_frames=frames, width=size[0], height=size[1]))
            scan_dir = write_layout(seq, root / "raw", layout="7scenes", scan_name=scan)
            for job, task in (
                    (convert_scan, ScanTask(source=str(scan_dir), dataset="7scenes", scan=scan,
                                            out_dir=str(root / "shards"), config=ConvertConfig())),
                    (build_cnm_shard, CnmTask(source=str(root / "shards" / f"{scan}.h5"), scan=scan,
                                              out_dir=str(root / "cnm"), config=CnmConfig()))):
                result = job(task)
                if result["status"] != "ok":
                    raise RuntimeError(f"{job.__name__} failed on {scan}: {result}")
            for ref in range(interval, frames - interval):
                lines.append(json.dumps({"scan": scan, "shard": f"cnm/{scan}.h5", "ref": ref,
                                         "sources": [ref + interval, ref - interval], "split": split}))
        files[split] = root / f"{split}.jsonl"
        files[split].write_text("\n".join(lines) + "\n")
    return files["train"], files["test"]


def run(quick: bool = False, *, steps: int | None = None, width: float = 0.125, size: tuple[int, int] = (96, 64),
        stage: str = "all", workdir: str | Path | None = None) -> str:
    """Train both variants and return the markdown table (title line first)."""
    import torch

    from cnmnet.config import apply_overrides, preset
    from cnmnet.evaluate import evaluate, format_table
    from cnmnet.train import train

    torch.set_num_threads(2)
    steps = steps if steps is not None else (10 if quick else 150)
    frames = 30 if quick else 60
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        root = Path(tmp)
        train_windows, test_windows = prepare_synthetic(root, frames=frames, size=(2 * size[0], 2 * size[1]))
        prepared = time.perf_counter() - started
        results, seconds = {}, {}
        for label, supervision in (("depth only", "none"), ("depth + CNM normals", "cnm")):
            config = apply_overrides(preset("demo"), [
                f"data.train_windows={train_windows}", f"data.width={size[0]}", f"data.height={size[1]}",
                f"model.width={width}", f"train.max_steps={steps}", f"train.run_dir={root / supervision}",
                f"train.stage={stage}",
                f"train.normal_supervision={supervision}", "train.progress=false", "train.seed=0"])
            t0 = time.perf_counter()
            run_dir = train(config)
            seconds[label] = time.perf_counter() - t0
            results[label] = evaluate(run_dir / f"{config.stages()[-1]}.pt", test_windows)
        results["constant median (baseline)"] = evaluate(run_dir / f"{config.stages()[-1]}.pt", test_windows,
                                                         baseline="constant-median")
        windows_train = sum(1 for _ in open(train_windows))
        windows_test = results["depth only"]["frames"]
    total = time.perf_counter() - started
    lines = [
        "### Ablation in miniature: depth-only vs CNM-constrained training (synthetic rooms, 2 shared CPU cores)",
        "",
        format_table(results),
        "",
        f"Budget (same for both, seed 0): {steps} steps per stage, stage(s) {stage}, batch 4, {size[0]}x{size[1]}, "
        f"model width {width}, 16 planes, Adam lr 1e-3, depth heads started at the training median; "
        f"{windows_train} training windows from {len(TRAIN_SEEDS)} rooms, "
        f"{windows_test} test windows from a held-out room. Training time: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items())
        + f"; data preparation {prepared:.0f} s; total {total:.0f} s.",
    ]
    return "\n".join(lines)


@click.command()
@click.option("--quick", is_flag=True, help="Smoke run: 10 steps, short scans.")
@click.option("--steps", type=int, default=None, help="Steps per stage (default 150, quick 10).")
@click.option("--width", type=float, default=0.125, show_default=True)
@click.option("--stage", type=click.Choice(["depthnet", "all"]), default="all", show_default=True,
              help="DepthNet alone (where l_d + lambda l_n applies) or the three stages.")
def main(quick: bool, steps: int | None, width: float, stage: str) -> None:
    print(run(quick, steps=steps, width=width, stage=stage))


if __name__ == "__main__":
    main()
