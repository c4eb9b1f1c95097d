"""The paper's ablation in miniature: depth-only supervision vs the CNM normal constraint, over several seeds.

Data: the learning run's synthetic rooms (:mod:`benchmarks.learn`, :mod:`benchmarks.synthetic_rooms`: the
pipeline's own jobs, cached in ``<workdir>/data``, shared with ``make learn`` when given the same folder):
training rooms, and held-out test rooms with other seeds. For each training seed (weights, data order,
augmentation) the ``learn`` preset's small model is trained twice with the same budget, once with
``train.normal_supervision=none`` and once with ``cnm``, everything else equal. Both are evaluated on the test
rooms with the release's protocol. Reported: per-seed values, and mean +- standard deviation (over seeds,
ddof 1) of abs.rel, delta1 and the normal metrics of the predicted depth. A difference of means is called an
effect only when it is larger than the spread: ``|mean_cnm - mean_depth| > std_cnm + std_depth``.

    python -m benchmarks.ablation -o ablation_out --data learn_out/data   # 3 seeds x 2 variants x 400 steps
    python -m benchmarks.ablation --quick    # smoke run

Measured times: docs/training.md.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import click

from benchmarks.learn import LearnConfig
from benchmarks.synthetic_rooms import prepare_rooms
from cnmprep.files import atomic_write_text

VARIANTS = (("depth only", "none"), ("depth + CNM normals", "cnm"))
METRICS = (("depth", "abs_rel", "abs.rel", 1.0, "lower"), ("depth", "delta1", "d<1.25 (%)", 100.0, "higher"),
           ("normals_vs_gt_depth", "mean", "normal angle mean (deg)", 1.0, "lower"),
           ("normals_vs_gt_depth", "median", "normal angle median (deg)", 1.0, "lower"),
           ("normals_vs_gt_depth", "pct_11_25", "normals < 11.25 deg (%)", 1.0, "higher"),
           ("normals_vs_cnm", "mean", "angle to the CNM, mean (deg)", 1.0, "lower"))
"""(result group, key, label, scale, better) of each reported metric."""


def effect(a: list[float], b: list[float]) -> tuple[float, float, bool]:
    """(mean of b - mean of a, the spread std(a) + std(b), whether the difference is larger than the spread).

    Args:
        a, b: per-seed values of one metric for two variants (>= 2 each).
    """
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"effect: need at least 2 seeds per variant, got {len(a)} and {len(b)}")
    diff = statistics.fmean(b) - statistics.fmean(a)
    spread = statistics.stdev(a) + statistics.stdev(b)
    return diff, spread, abs(diff) > spread


def run(quick: bool = False, *, seeds: tuple[int, ...] = (0, 1, 2), steps: int | None = None,
        workdir: str | Path = "ablation_out", data: str | Path | None = None, stage: str = "depthnet") -> str:
    """Train every variant for every seed, evaluate on the test rooms and return the markdown report.

    ``data``: the rooms' cache folder (default ``<workdir>/data``; ``make ablation`` shares ``learn_out/data``
    with ``make learn``)."""
    import torch

    from cnmnet.config import apply_overrides, preset
    from cnmnet.evaluate import evaluate
    from cnmnet.train import train

    # one thread by default: on a shared 2-core machine, two OpenMP threads per process spin against the other
    # jobs and a step took 6x longer (measured); set CNM_THREADS=2 on an idle machine
    torch.set_num_threads(int(os.environ.get("CNM_THREADS", "1")))
    learn = LearnConfig()
    if quick:
        learn = LearnConfig(train_seeds=(100, 101), val_seeds=(), test_seeds=(300,), frames=24, interval=5)
    steps = steps if steps is not None else (4 if quick else 400)
    root = Path(workdir)
    started = time.perf_counter()
    files = prepare_rooms(Path(data) if data else root / "data", {"train": learn.train_seeds, "test": learn.test_seeds},
                          frames=learn.frames, size=learn.shard_size, interval=learn.interval)
    prepared = time.perf_counter() - started
    per_seed: dict[str, list[dict[str, Any]]] = {label: [] for label, _ in VARIANTS}
    seconds: dict[str, float] = {label: 0.0 for label, _ in VARIANTS}
    for seed in seeds:
        for label, supervision in VARIANTS:
            run_dir = root / f"{supervision}_seed{seed}"
            config = apply_overrides(preset("learn"), [
                f"data.train_windows={files['train']}", f"train.run_dir={run_dir}", f"train.max_steps={steps}",
                f"train.stage={stage}", f"train.normal_supervision={supervision}", f"train.seed={seed}",
                "train.progress=false", "train.val_every=0"])
            t0 = time.perf_counter()
            train(config, overwrite=True)
            result = evaluate(run_dir / f"{config.stages()[-1]}.pt", files["test"], root / f"eval_{run_dir.name}",
                              worst_frames=0)
            seconds[label] += time.perf_counter() - t0
            per_seed[label].append(result)
    baseline = evaluate(run_dir / f"{config.stages()[-1]}.pt", files["test"], None, baseline="constant-median")
    total = time.perf_counter() - started
    (a_label, _), (b_label, _) = VARIANTS
    lines = [f"### Ablation: depth-only vs CNM-constrained, seeds {', '.join(map(str, seeds))} "
             f"(test rooms {', '.join(map(str, learn.test_seeds))}, held out)", "",
             f"| metric | {a_label} mean +- std | {b_label} mean +- std | difference | spread (sum of stds) | effect? "
             f"| constant median | {a_label} per seed | {b_label} per seed |",
             "| --- | ---: | ---: | ---: | ---: | --- | ---: | --- | --- |"]
    summary: dict[str, Any] = {"seeds": list(seeds), "steps": steps, "stage": stage, "metrics": {}}
    for group, key, label, scale, better in METRICS:
        a = [scale * r[group][key] for r in per_seed[a_label]]
        b = [scale * r[group][key] for r in per_seed[b_label]]
        diff, spread, real = effect(a, b)
        verdict = "no (within the spread)"
        if real:
            good = (diff < 0) == (better == "lower")
            verdict = f"yes: CNM {'better' if good else 'worse'}"
        flat = scale * baseline[group][key]
        lines.append(f"| {label} | {statistics.fmean(a):.3f} +- {statistics.stdev(a):.3f} | "
                     f"{statistics.fmean(b):.3f} +- {statistics.stdev(b):.3f} | {diff:+.3f} | {spread:.3f} | "
                     f"{verdict} | {flat:.3f} | {', '.join(f'{v:.3f}' for v in a)} | "
                     f"{', '.join(f'{v:.3f}' for v in b)} |")
        summary["metrics"][f"{group}.{key}"] = {"depth_only": a, "cnm": b, "difference": diff, "spread": spread,
                                                "effect": real, "constant_median": flat}
    windows_train = sum(1 for _ in open(files["train"]))
    lines += ["", f"Budget per model: {steps} steps of stage(s) {stage}, batch 4, 96x64, width 0.125, 16 planes, "
              f"Adam lr 1e-3, heads started at the training median; {windows_train} training windows from "
              f"{len(learn.train_seeds)} rooms; {per_seed[a_label][0]['frames']} test windows from "
              f"{len(learn.test_seeds)} held-out rooms. Time: data {prepared:.0f} s (cached after the first run), "
              + ", ".join(f"{k} {v:.0f} s in all" for k, v in seconds.items()) + f"; total {total:.0f} s."]
    report = "\n".join(lines)
    summary["report"] = report
    summary["seconds"] = {"data": prepared, **seconds, "total": total}
    atomic_write_text(root / "ablation.json", json.dumps(summary, indent=1))
    atomic_write_text(root / "ablation.md", report + "\n")
    return report


@click.command()
@click.option("--quick", is_flag=True, help="Smoke run: 2 training rooms, 4 steps.")
@click.option("--steps", type=int, default=None, help="Steps per model (default 400, quick 4).")
@click.option("--seeds", default="0,1,2", show_default=True, help="Comma-separated training seeds (>= 2).")
@click.option("--stage", type=click.Choice(["depthnet", "all"]), default="depthnet", show_default=True,
              help="DepthNet alone (where l_d + lambda l_n applies) or the three stages.")
@click.option("-o", "--output", default="ablation_out", show_default=True, type=click.Path(file_okay=False),
              help="Work folder (runs, evaluations, ablation.md and ablation.json).")
@click.option("--data", default=None, type=click.Path(file_okay=False),
              help="Cache folder of the synthetic rooms (default OUTPUT/data; make ablation uses learn_out/data).")
def main(quick: bool, steps: int | None, seeds: str, stage: str, output: str, data: str | None) -> None:
    parsed = tuple(int(s) for s in seeds.split(",") if s.strip())
    if len(parsed) < 2:
        raise click.BadParameter("give at least 2 seeds", param_hint="--seeds")
    print(run(quick, seeds=parsed, steps=steps, workdir=output, data=data, stage=stage))


if __name__ == "__main__":
    main()
