"""Learning curves of training runs: ``curves.png`` of one run and ``cnmnet plot RUN... -o out.png`` overlays.

The curves come from a run's ``log.jsonl`` (:func:`cnmnet.runlog.read_log`): the training loss (``total``, the
optimised loss of the stage) against the global step, and the validation records' abs.rel and mean normal
angle of the predicted depth (against the normals of the GT depth) against the same step. Stage boundaries
are dotted vertical lines. A fourth panel shows the depth L1 term alone: the total includes the
(negative) normal term, so totals of runs with different normal weights are not comparable. matplotlib
(Agg backend, no display needed) draws them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from cnmprep.errors import InputError

__all__ = ["CURVES_NAME", "PANELS", "plot_runs", "run_curves", "write_run_curves"]

CURVES_NAME = "curves.png"
PANELS = (("train", "total", "training loss (stage total)"),
          ("train", "depth_term", "training depth L1 term (m)"),
          ("val", "abs_rel", "validation abs.rel"),
          ("val", "normals_vs_gt_depth.mean", "validation normal angle, mean (deg)"))
"""(record kind, key, title) of each panel."""


def run_curves(run_dir: str | Path) -> dict[str, Any]:
    """The curves of one run.

    Args:
        run_dir: a training run folder (holding ``log.jsonl``).
    Returns:
        ``{"train": [(step, {key: value})...], "val": [...], "stage_starts": [(step, stage)...]}``; steps are
        global optimiser steps. Raises InputError when the folder has no log.
    """
    from cnmnet.runlog import read_log

    train, val = read_log(run_dir, "train"), read_log(run_dir, "val")
    for record in train:  # the stage's depth term (joint: DepthNet's), comparable across normal weights
        depth = record.get(f"{record['stage']}_depth", record.get("depthnet_depth"))
        if depth is not None:
            record["depth_term"] = depth
    starts: list[tuple[int, str]] = []
    for record in train:
        if not starts or starts[-1][1] != record["stage"]:
            starts.append((int(record["step"]) - int(record.get("stage_step", record["step"])), record["stage"]))
    return {"train": [(int(r["step"]), r) for r in train], "val": [(int(r["step"]), r) for r in val],
            "stage_starts": starts}


def plot_runs(run_dirs: list[str | Path], output: str | Path, labels: list[str] | None = None,
              title: str = "") -> Path:
    """Overlay the learning curves of several runs in one PNG (four panels side by side).

    Args:
        run_dirs: training run folders (one or more).
        output: PNG path (written atomically: a temporary file, then renamed).
        labels: legend label of each run (default: the folder names).
        title: figure title.
    Returns:
        The PNG path. Raises InputError for an empty list, mismatched labels or a folder without a log.
    """
    if not run_dirs:
        raise InputError("plot_runs: give at least one run folder")
    labels = labels or [Path(r).name or str(r) for r in run_dirs]
    if len(labels) != len(run_dirs):
        raise InputError(f"plot_runs: {len(labels)} labels for {len(run_dirs)} runs")
    curves = [run_curves(r) for r in run_dirs]

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.4), dpi=100)
    for ax, (kind, key, panel_title) in zip(axes, PANELS):
        for index, (curve, label) in enumerate(zip(curves, labels)):
            points = [(s, float(r[key])) for s, r in curve[kind] if isinstance(r.get(key), (int, float))
                      and math.isfinite(float(r[key]))]
            if points:
                xs, ys = zip(*points)
                ax.plot(xs, ys, marker="o" if kind == "val" else None, markersize=3, linewidth=1.2,
                        color=f"C{index}", label=label)
            if index == 0:
                for step, stage in curve["stage_starts"][1:]:
                    ax.axvline(step, color="grey", linestyle=":", linewidth=0.8)
                    ax.text(step, 1.0, f" {stage}", transform=ax.get_xaxis_transform(), fontsize=7,
                            va="top", color="grey")
        ax.set_title(panel_title, fontsize=10)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(output)
    return output


def write_run_curves(run_dir: str | Path) -> Path:
    """``<run_dir>/curves.png``: the learning curves of one run."""
    return plot_runs([run_dir], Path(run_dir) / CURVES_NAME, title=str(Path(run_dir).name))
