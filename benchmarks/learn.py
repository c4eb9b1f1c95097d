"""``make learn``: a learning run that shows the trainer learns geometry, on many synthetic rooms, on a CPU.

Data (:mod:`benchmarks.synthetic_rooms`, cached in ``<out>/data`` between runs): training rooms, validation
rooms (the learning curves, and the only ones used to tune these settings) and test rooms (reported, never used
in tuning), each room its own synthetic seed. Two models are trained with the same budget, seed and data
order: the CNM-constrained one (``train.normal_supervision=cnm``, the paper) and the depth-only one (``none``).
Both, and the constant training-median baseline, are evaluated on the test rooms with the release's protocol
(:func:`cnmnet.evaluate.evaluate`). Targets checked and printed:

* abs.rel of the CNM model <= half the constant baseline's;
* mean normal angle of its predicted depth (against the normals of the GT depth) below the flat baseline's
  and the depth-only model's.

Outputs in ``<out>``: ``cnm/`` and ``depth_only/`` runs (``log.jsonl``, ``curves.png``, ``tensorboard/``,
checkpoints), ``eval_<name>/`` (``metrics.json``, ``per_frame.csv``, histogram, worst frames), ``curves.png``
(both runs overlaid), ``summary.md`` and ``summary.json``.

    python -m benchmarks.learn -o learn_out          # measured times: docs/training.md (rooms cached after)
    python -m benchmarks.learn -o /tmp/l --quick     # smoke run: 2.5 min measured on the loaded machine
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click

from benchmarks.synthetic_rooms import prepare_rooms
from cnmprep.files import atomic_write_text


@dataclass
class LearnConfig:
    """Settings of the learning run (saved in ``summary.json``).

    Attributes:
        train_seeds, val_seeds, test_seeds: synthetic room seeds of each split (disjoint).
        frames: frames per room; windows use references ``interval .. frames - interval - 1``.
        interval: frames between the reference and each source.
        shard_size: (width, height) of the rooms' images and shards (the evaluation's GT size), pixels.
        overrides: ``section.field=value`` settings applied to the ``learn`` preset for both models.
        variants: run name -> ``train.normal_supervision`` of that model.
    """

    train_seeds: tuple[int, ...] = tuple(range(100, 132))
    val_seeds: tuple[int, ...] = (200, 201)
    test_seeds: tuple[int, ...] = (300, 301, 302, 303)
    frames: int = 40
    interval: int = 10
    shard_size: tuple[int, int] = (192, 128)
    overrides: tuple[str, ...] = ()
    variants: dict[str, str] = field(default_factory=lambda: {"cnm": "cnm", "depth_only": "none"})


def quick_config() -> LearnConfig:
    """A smoke run: few rooms, a few steps."""
    return LearnConfig(train_seeds=(100, 101), val_seeds=(200,), test_seeds=(300,), frames=24, interval=5,
                       overrides=("train.max_steps=6", "train.val_every=3", "train.log_every=2"))


def run(out: str | Path, config: LearnConfig, *, overwrite: bool = False) -> dict[str, Any]:
    """Prepare the data, train every variant, evaluate on the test rooms, write the figures; returns the summary.

    A finished run folder is reused (evaluated again) unless ``overwrite``.
    """
    import torch

    from cnmnet.config import apply_overrides, preset
    from cnmnet.evaluate import evaluate, format_table
    from cnmnet.plots import plot_runs
    from cnmnet.train import train

    # one thread by default: on a shared 2-core machine, two OpenMP threads per process spin against the other
    # jobs and a step took 6x longer (measured); set CNM_THREADS=2 on an idle machine
    torch.set_num_threads(int(os.environ.get("CNM_THREADS", "1")))
    out = Path(out)
    started = time.perf_counter()
    files = prepare_rooms(out / "data", {"train": config.train_seeds, "val": config.val_seeds,
                                         "test": config.test_seeds},
                          frames=config.frames, size=config.shard_size, interval=config.interval)
    prepared = time.perf_counter() - started
    results: dict[str, Any] = {}
    seconds: dict[str, float] = {}
    run_dirs = {}
    for name, supervision in config.variants.items():
        run_config = apply_overrides(preset("learn"), [
            f"data.train_windows={files['train']}", f"data.val_windows={files['val']}",
            f"train.run_dir={out / name}", f"train.normal_supervision={supervision}", *config.overrides])
        t0 = time.perf_counter()
        finished = (out / name / f"{run_config.stages()[-1]}.pt").is_file()
        run_dirs[name] = out / name if finished and not overwrite else train(run_config, overwrite=True)
        seconds[name] = time.perf_counter() - t0
        checkpoint = run_dirs[name] / f"{run_config.stages()[-1]}.pt"
        results[name] = evaluate(checkpoint, files["test"], out / f"eval_{name}")
    results["constant median"] = evaluate(checkpoint, files["test"], out / "eval_constant_median",
                                          baseline="constant-median")
    plot_runs(list(run_dirs.values()), out / "curves.png", labels=list(run_dirs),
              title="learning run: validation rooms " + ", ".join(map(str, config.val_seeds)))
    total = time.perf_counter() - started
    summary = {"config": dataclasses.asdict(config), "run_config": run_config.to_dict(),
               "seconds": {"data": prepared, **{f"train+eval {k}": v for k, v in seconds.items()}, "total": total},
               "test": {k: {g: v.get(g) for g in ("depth", "normals_vs_gt_depth", "normals_vs_cnm", "frames")}
                        for k, v in results.items()},
               "targets": targets(results)}
    lines = [f"### Learning run: {len(config.train_seeds)} training rooms, test rooms "
             f"{', '.join(map(str, config.test_seeds))} (held out)", "", format_table(results), ""]
    for target in summary["targets"]:
        lines.append(f"- {'MET' if target['met'] else 'NOT MET'}: {target['text']}")
    lines.append("")
    lines.append(f"Time: data {prepared:.0f} s (cached after the first run), "
                 + ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items()) + f"; total {total:.0f} s.")
    summary["table"] = "\n".join(lines)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1, default=float))
    atomic_write_text(out / "summary.md", summary["table"] + "\n")
    return summary


def targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets, checked on the test results (``cnm``, ``depth_only``, ``constant median``)."""
    model, flat = results["cnm"], results["constant median"]
    out = []
    a, b = model["depth"]["abs_rel"], flat["depth"]["abs_rel"]
    out.append({"met": a <= 0.5 * b, "text": f"abs.rel {a:.3f} <= half the constant baseline's {b:.3f} "
                                             f"(ratio {a / b:.2f})"})
    n, nf = model["normals_vs_gt_depth"]["mean"], flat["normals_vs_gt_depth"]["mean"]
    out.append({"met": n < nf, "text": f"mean normal angle {n:.1f} deg < flat baseline's {nf:.1f} deg"})
    if "depth_only" in results:
        nd = results["depth_only"]["normals_vs_gt_depth"]["mean"]
        out.append({"met": n < nd, "text": f"mean normal angle {n:.1f} deg < depth-only model's {nd:.1f} deg"})
    return out


@click.command()
@click.option("-o", "--output", default="learn_out", show_default=True, type=click.Path(file_okay=False))
@click.option("--quick", is_flag=True, help="Smoke run: 2 training rooms, 6 steps.")
@click.option("--set", "overrides", multiple=True, help="section.field=value for both models (repeatable).")
@click.option("--overwrite", is_flag=True, help="Train again even where a finished run exists.")
def main(output: str, quick: bool, overrides: tuple[str, ...], overwrite: bool) -> None:
    """Train the CNM and depth-only models on many synthetic rooms and check the targets on held-out rooms."""
    config = quick_config() if quick else LearnConfig()
    config = dataclasses.replace(config, overrides=config.overrides + tuple(overrides))
    summary = run(output, config, overwrite=overwrite)
    print(summary["table"])
    print(f"\nlearning curves: {Path(output) / 'curves.png'}; TensorBoard: tensorboard --logdir {output}")


if __name__ == "__main__":
    main()
