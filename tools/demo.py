"""``make demo``: the whole job end to end on the embedded default, a synthetic scene the package generates.

synth (two raw ScanNet ``.sens`` scans) -> convert -> build-cnm -> make-windows -> a short training ->
evaluation on the held-out scan (with the constant-median baseline) -> QA report -> fused mesh.
Each step runs the same command a user would type, so the demo is also a tour of the CLI:
``python -m tools.demo -o demo_out``. Re-running resumes (finished steps' outputs are kept).
"""

from __future__ import annotations

import os
import shlex
import sys
import time
from pathlib import Path

import click

from cnmnet.cli.main import cli as cnmnet_cli
from cnmprep.cli.main import cli as cnmprep_cli

TRAIN_SCAN, TEST_SCAN = "scene9000_00", "scene9001_00"


def _run(group: click.Group, prog: str, args: list[str]) -> None:
    click.secho(f"\n$ {prog} {shlex.join(args)}", bold=True)
    start = time.perf_counter()
    try:
        group.main(args, prog_name=prog, standalone_mode=False)
    except click.ClickException as exc:
        exc.show()
        raise SystemExit(exc.exit_code) from exc
    click.echo(f"  ({time.perf_counter() - start:.1f} s)")


def steps(out: Path, frames: int, train_steps: int) -> list[tuple[click.Group, str, list[str]]]:
    raw, shards, cnm = out / "raw", out / "shards", out / "cnm"
    train_w, test_w = out / "windows" / "train.jsonl", out / "windows" / "test.jsonl"
    run_dir = out / "run"
    ckpt = run_dir / "last.pt"
    splits = out / "splits"
    return [
        (cnmprep_cli, "cnmprep", ["synth", "-o", str(raw), "--layout", "scannet-sens", "--frames", str(frames),
                                  "--color-size", "648x484", "--seed", "1", "--scan-name", TRAIN_SCAN]),
        (cnmprep_cli, "cnmprep", ["synth", "-o", str(raw), "--layout", "scannet-sens", "--frames", str(frames),
                                  "--color-size", "648x484", "--seed", "2", "--scan-name", TEST_SCAN]),
        (cnmprep_cli, "cnmprep", ["convert", str(raw), "-o", str(shards), "--size", "256x192", "--workers", "1"]),
        (cnmprep_cli, "cnmprep", ["build-cnm", str(shards), "-o", str(cnm), "--planes", "ransac",
                                  "--workers", "1"]),
        (cnmprep_cli, "cnmprep", ["info", str(cnm / f"{TRAIN_SCAN}.h5")]),
        (cnmprep_cli, "cnmprep", ["verify", str(cnm)]),
        (cnmprep_cli, "cnmprep", ["make-windows", str(cnm), "-o", str(train_w), "--split", str(splits / "train.txt"),
                                  "--workers", "1"]),
        (cnmprep_cli, "cnmprep", ["make-windows", str(cnm), "-o", str(test_w), "--split", str(splits / "test.txt"),
                                  "--workers", "1"]),
        (cnmnet_cli, "cnmnet", ["train", "--preset", "demo", "--train-windows", str(train_w), "-o", str(run_dir),
                                "--max-steps", str(train_steps)]),
        (cnmnet_cli, "cnmnet", ["evaluate", "--checkpoint", str(ckpt), "--windows", str(test_w),
                                "-o", str(out / "eval"), "--with-baseline"]),
        (cnmprep_cli, "cnmprep", ["qa", str(cnm), "-o", str(out / "qa"), "--max-frames", "8"]),
        (cnmprep_cli, "cnmprep", ["fuse", str(cnm / f"{TRAIN_SCAN}.h5"), "-o", str(out / "mesh" / "gt_fused.ply"),
                                  "--voxel", "0.02"]),
    ]


def explain(eval_dir: Path) -> list[str]:
    """One line per row of the demo's table (model, constant-median baseline) saying what it is, and a plain
    verdict on depth and normals, from ``eval_dir/metrics.json`` and ``eval_dir/baseline/metrics.json``."""
    from cnmnet.evaluate import load_results

    model, flat = load_results(eval_dir), load_results(eval_dir / "baseline")
    m_rel, f_rel = model["depth"]["abs_rel"], flat["depth"]["abs_rel"]
    m_n, f_n = model["normals_vs_gt_depth"]["mean"], flat["normals_vs_gt_depth"]["mean"]
    lines = [
        f"model: the small CNMNet trained above on {TRAIN_SCAN} alone, scored on the held-out scan {TEST_SCAN} "
        "(release protocol: prediction resized to the GT size, no median scaling).",
        f"constant median: every pixel at the training scan's median depth ({flat['settings']['median']:.2f} m), a "
        "flat wall facing the camera; its normals are all (0, 0, -1), so its normal angle measures how much of "
        "the scene faces the camera, not learnt geometry.",
        f"depth: abs.rel {m_rel:.3f} vs {f_rel:.3f} for the flat wall (ratio {m_rel / f_rel:.2f}): "
        + ("the model uses the views." if m_rel < f_rel else
           "NO BETTER than the flat wall: fitted to its one training scan, the model does not transfer."),
    ]
    if m_n < f_n:
        lines.append(f"normals: mean angle {m_n:.1f} deg vs {f_n:.1f} deg for the flat wall: the model's surfaces "
                     "are oriented better than a wall facing the camera.")
    else:
        lines.append(f"normals: mean angle {m_n:.1f} deg vs {f_n:.1f} deg for the flat wall: WORSE. One training "
                     "scan and a few hundred steps give a depth map that is right on average but bumpy at the "
                     "scale of the 9-pixel normal window; a flat wall is the better guess of orientation in "
                     "these box rooms. `make learn` trains on many rooms and does beat it (docs/training.md).")
    return lines


@click.command()
@click.option("-o", "--output", default="demo_out", show_default=True, type=click.Path(file_okay=False))
@click.option("--frames", default=120, show_default=True, help="Frames per synthetic scan.")
@click.option("--train-steps", default=150, show_default=True, help="Training steps of the small model.")
def main(output: str, frames: int, train_steps: int) -> None:
    """Run the demo pipeline into OUTPUT and print where its outputs are."""
    out = Path(output)
    if os.environ.get("CNM_THREADS"):  # e.g. 1 on a machine shared with other jobs (see benchmarks/learn.py)
        import torch

        torch.set_num_threads(int(os.environ["CNM_THREADS"]))
    start = time.perf_counter()
    (out / "splits").mkdir(parents=True, exist_ok=True)
    (out / "splits" / "train.txt").write_text(TRAIN_SCAN + "\n")
    (out / "splits" / "test.txt").write_text(TEST_SCAN + "\n")
    for group, prog, args in steps(out, frames, train_steps):
        _run(group, prog, args)
        if prog == "cnmnet" and args[0] == "evaluate":
            click.secho("\nwhat the rows are, and what they say:", bold=True)
            for line in explain(out / "eval"):
                click.echo(f"  - {line}")
    click.secho(f"\ndemo finished in {time.perf_counter() - start:.0f} s; outputs:", bold=True)
    for label, path in [("raw synthetic scans", out / "raw"), ("shards", out / "shards"),
                        ("CNM shards", out / "cnm"), ("windows", out / "windows"),
                        ("training run", out / "run"), ("evaluation", out / "eval"),
                        ("QA report", out / "qa" / "index.html"), ("fused mesh", out / "mesh" / "gt_fused.ply")]:
        click.echo(f"  {label:20s} {path}")


if __name__ == "__main__":
    sys.exit(main())
