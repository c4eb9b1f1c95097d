"""Evaluation with the CNMNet release's protocol (GUIDE section 2), for 7-Scenes, SUN3D and ScanNet windows.

For every window (file order): the network-size predicted depth is resized bilinearly to the ground truth's
size (the shard's, 640 x 480 for 7-Scenes), clipped to [0.3, 8] m, and scored on the pixels with
0.3 < gt < 8 (:func:`cnmnet.metrics.depth_metrics`); metrics are averaged over frames, without median scaling.
Normals: the normals of the predicted depth (:func:`cnmprep.geometry.normals.normals_from_depth`, 9 x 9
window, at the ground truth's size) against the normals of the ground-truth depth by the same function, and
against the shard's Combined Normal Map when it has one, over valid ground-truth pixels.

``baseline="constant-median"`` replaces the network by a constant depth equal to the median training depth.
Outputs: ``metrics.json`` (means and settings), ``per_frame.csv``, ``abs_rel_histogram.png`` (per-frame
abs.rel), ``worst/`` (labelled panels of the frames with the highest abs.rel) and a table on the terminal.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F

from cnmnet.data import WindowDataset, denormalize_image
from cnmnet.infer import RELEASE_SIZE, Predictor, resolved_path, settings_changes
from cnmnet.metrics import DEPTH_KEYS, NORMAL_KEYS, depth_metrics, mean_over_frames, normal_metrics
from cnmprep.errors import InputError
from cnmprep.files import atomic_write_text
from cnmprep.geometry.normals import normals_from_depth

__all__ = [
    "BASELINES", "DEPTH_LABELS", "evaluate", "evaluation_changes", "evaluation_request", "format_table",
    "frame_metrics", "HISTOGRAM_NAME", "load_results", "METRICS_NAME", "NORMAL_GROUPS", "NORMAL_LABELS",
    "PER_FRAME_NAME", "WORST_DIR", "write_figures", "write_results",
]

METRICS_NAME = "metrics.json"
PER_FRAME_NAME = "per_frame.csv"
HISTOGRAM_NAME = "abs_rel_histogram.png"
WORST_DIR = "worst"
BASELINES = ("constant-median",)
NORMAL_GROUPS = ("normals_vs_gt_depth", "normals_vs_cnm")


def _resize_to(depth: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """(H, W) -> (H0, W0) bilinear (align_corners False, the pixel-centre convention)."""
    if tuple(depth.shape) == tuple(size_hw):
        return depth
    return F.interpolate(depth[None, None], size=size_hw, mode="bilinear", align_corners=False)[0, 0]


def frame_metrics(pred_depth: torch.Tensor, gt_depth: torch.Tensor, K: torch.Tensor, cnm: torch.Tensor | None = None,
                  *, min_depth: float = 0.3, max_depth: float = 8.0, normals: bool = True,
                  normal_window: int = 9) -> dict[str, float]:
    """All metrics of one frame.

    Args:
        pred_depth: (h, w) predicted depth in metres at any size (resized bilinearly to the GT size).
        gt_depth: (H0, W0) ground-truth depth in metres (0 = invalid).
        K: (3, 3) intrinsics of the ground truth's size.
        cnm: optional (3, H0, W0) CNM normals (camera frame, zero = undefined).
        min_depth, max_depth: the evaluation range (m).
        normals: also compute the normal metrics.
    Returns:
        Flat dict: the depth keys, ``normals_vs_gt_depth.<key>`` and (with ``cnm``) ``normals_vs_cnm.<key>``.
    """
    if pred_depth.ndim != 2 or gt_depth.ndim != 2:
        raise InputError(f"frame_metrics: expected (H, W) depths, got {tuple(pred_depth.shape)} and "
                         f"{tuple(gt_depth.shape)}")
    pred_full = _resize_to(pred_depth.float(), (int(gt_depth.shape[0]), int(gt_depth.shape[1])))
    out = depth_metrics(pred_full, gt_depth, min_depth, max_depth)
    if not normals:
        return out
    gt = gt_depth.float()
    valid = torch.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
    pred_clipped = pred_full.clamp(min_depth, max_depth)
    Kf = K.float()
    pred_n, pred_ok = normals_from_depth(pred_clipped, Kf, window=normal_window)
    gt_n, gt_ok = normals_from_depth(torch.where(valid, gt, torch.zeros_like(gt)), Kf, window=normal_window)
    as_hw3 = lambda n: n.permute(1, 2, 0).numpy()  # noqa: E731
    mask = (valid & pred_ok & gt_ok).numpy()
    out.update({f"normals_vs_gt_depth.{k}": v for k, v in normal_metrics(as_hw3(pred_n), as_hw3(gt_n), mask).items()})
    if cnm is not None:
        mask = (valid & pred_ok).numpy()
        out.update({f"normals_vs_cnm.{k}": v for k, v in
                    normal_metrics(as_hw3(pred_n), as_hw3(cnm.float()), mask).items()})
    return out


def evaluation_request(checkpoint: str | Path | None, windows: str | Path, *, baseline: str | None = None,
                       median: float | None = None, split: str | None = None, size: tuple[int, int] | None = None,
                       min_depth: float = 0.3, max_depth: float = 8.0, normals: bool = True,
                       max_windows: int = 0) -> dict[str, Any]:
    """The settings that decide an evaluation's numbers, as asked (paths resolved; ``size`` None = the
    checkpoint's; ``median`` only for the baseline): ``metrics.json``'s ``settings["request"]``, compared when
    ``cnmnet evaluate`` finds an earlier evaluation in its output folder."""
    return {"checkpoint": resolved_path(checkpoint), "windows": resolved_path(windows), "split": split,
            "baseline": baseline,
            "median": None if baseline is None or median is None else float(median),
            "size": None if size is None else [int(size[0]), int(size[1])], "min_depth": float(min_depth),
            "max_depth": float(max_depth), "normals": bool(normals), "max_windows": int(max_windows)}


def evaluation_changes(settings: dict[str, Any], request: dict[str, Any]) -> list[str]:
    """``"name recorded -> requested"`` for each setting of ``request`` (:func:`evaluation_request`) that differs
    from those an earlier evaluation recorded (``metrics.json``'s ``settings``). A ``metrics.json`` written
    before requests were recorded is compared on what its settings hold: checkpoint, windows, split, baseline,
    depth range, and the median when the request names it. A size asked for is compared with the network size
    the evaluation ran at (the checkpoint's default included)."""
    recorded = settings.get("request")
    if isinstance(recorded, dict):
        recorded = dict(recorded)
    else:
        recorded = {"checkpoint": resolved_path(settings.get("checkpoint")),
                    "windows": resolved_path(settings.get("windows")),
                    **{k: settings.get(k) for k in ("split", "baseline", "min_depth", "max_depth")}}
        if request["median"] is not None:
            recorded["median"] = settings.get("median")
    if request["size"] is not None:
        recorded["size"] = settings.get("network_size")
    return settings_changes(recorded, request)


def evaluate(checkpoint: str | Path | None, windows: str | Path, output_dir: str | Path | None = None, *,
             baseline: str | None = None, median: float | None = None, split: str | None = None,
             size: tuple[int, int] | None = None, device: str = "auto", min_depth: float = 0.3,
             max_depth: float = 8.0, normals: bool = True, max_windows: int = 0, num_workers: int = 0,
             progress: bool = False, verify: bool = False, worst_frames: int = 4) -> dict[str, Any]:
    """Evaluate a checkpoint (or the constant-median baseline) on the windows of ``windows``.

    Args:
        checkpoint: model checkpoint (``cnmnet train`` or ``import-official``); may be None with a baseline
            whose ``median`` is given.
        windows: windows file of the test windows (its shards give the full-size ground truth).
        output_dir: where to write ``metrics.json`` and ``per_frame.csv`` (None = write nothing).
        baseline: None (the model) or "constant-median": depth = ``median``, else the checkpoint's training
            median.
        split: only windows of this split. size: network (width, height) override.
        min_depth, max_depth: evaluation range (the release: 0.3, 8 m).
        normals: also compute normal metrics.
        max_windows: evaluate at most this many windows (0 = all), evenly spread over the file.
        verify: check each shard's sha256 against its folder's manifest first (``cnmnet evaluate`` does by
            default).
        worst_frames: with ``output_dir``, panels of this many frames with the highest abs.rel (0 = none)
            are written under ``worst/``, beside ``abs_rel_histogram.png``.
    Returns:
        ``{"depth": {key: mean}, "normals_vs_gt_depth": {...}, "normals_vs_cnm": {...} (CNM shards),
        "frames": scored frames, "frames_without_valid_depth": n, "per_frame": [...], "settings": {...}}``.
    """
    if baseline is not None and baseline not in BASELINES:
        raise InputError(f"baseline must be one of {BASELINES}, got {baseline!r}")
    requested_median = median
    predictor = None
    constant_depth: float | None = None  # the baseline's depth, metres
    if checkpoint is not None:
        predictor = Predictor(checkpoint, device=device, size=size)
    if baseline == "constant-median":
        if median is None:
            if predictor is None or predictor.train_depth_median is None:
                raise InputError("constant-median baseline: give median= or a checkpoint that records its "
                                 "training median (train_depth_median)")
            median = predictor.train_depth_median
        if not median > 0:
            raise InputError(f"constant-median baseline: median must be > 0 m, got {median}")
        constant_depth = float(median)
    elif predictor is None:
        raise InputError("evaluate: a checkpoint is required unless baseline='constant-median'")
    if predictor is not None:
        dataset = predictor.dataset(windows, split=split, full_res=True, load_cnm="auto", verify=verify)
    else:
        dataset = WindowDataset(windows, size=size or RELEASE_SIZE, full_res=True, load_cnm="auto", split=split,
                                verify=verify)
    if len(dataset) == 0:
        raise InputError(f"{windows}: no windows to evaluate (split {split!r})")
    picks = np.arange(len(dataset))
    if max_windows and max_windows < len(dataset):
        picks = np.unique(np.linspace(0, len(dataset) - 1, max_windows).round().astype(int))
    # WindowDataset items are (window, source set) pairs, which Subset's annotation (int indices) does not know
    subset = torch.utils.data.Subset(dataset, cast(list[int], [(int(i), 0) for i in picks]))
    loader = torch.utils.data.DataLoader(subset, batch_size=1, num_workers=num_workers)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(picks), desc="evaluate", unit="window", disable=None, mininterval=2.0)
    per_frame: list[dict[str, Any]] = []
    worst: list[tuple[float, int, dict[str, Any]]] = []  # (abs.rel, position, what a panel needs)
    for batch in loader:
        gt = batch["depth_full"][0]
        occlusion = None
        if constant_depth is not None:
            pred = torch.full(batch["depth"].shape[1:], constant_depth)
        else:
            depths, occlusions = cast(Predictor, predictor).predict(batch)  # no baseline: a checkpoint was given
            pred, occlusion = depths[0], None if occlusions is None else occlusions[0]
        cnm = batch["cnm_full"][0] if "cnm_full" in batch else None
        m = frame_metrics(pred, gt, batch["K_full"][0], cnm, min_depth=min_depth, max_depth=max_depth,
                          normals=normals)
        per_frame.append({"scan": batch["scan"][0], "ref": int(batch["ref_id"][0]), **m})
        if output_dir is not None and worst_frames and math.isfinite(m["abs_rel"]):
            worst.append((m["abs_rel"], len(per_frame) - 1, {
                "image": denormalize_image(batch["ref_image"][0]), "pred": pred.numpy(),
                "gt": batch["depth"][0].numpy(), "occlusion": None if occlusion is None else occlusion.numpy()}))
            worst = sorted(worst, key=lambda item: -item[0])[:worst_frames]
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    result: dict[str, Any] = {"depth": mean_over_frames(per_frame, DEPTH_KEYS)}
    result["frames"] = result["depth"].pop("frames")
    result["frames_without_valid_depth"] = len(per_frame) - result["frames"]
    for group in NORMAL_GROUPS:
        keys = tuple(f"{group}.{k}" for k in NORMAL_KEYS)
        if normals and any(keys[0] in m for m in per_frame):
            means = mean_over_frames(per_frame, keys)
            means.pop("frames")
            result[group] = {k.split(".", 1)[1]: v for k, v in means.items()}
    result["settings"] = {
        "checkpoint": None if checkpoint is None else str(checkpoint), "windows": str(windows), "split": split,
        "baseline": baseline, "median": median, "min_depth": min_depth, "max_depth": max_depth,
        "network_size": list(predictor.size if predictor else dataset.size),
        "preprocessing": predictor.preprocessing if predictor else dataset.preprocessing,
        "refined": bool(predictor.refined) if predictor else False, "windows_evaluated": len(per_frame),
        "checksums": ("not verified" if not verify else
                      f"verified against manifests, {len(dataset.unverified)} shards without one"),
        "protocol": "pred resized bilinearly to GT size, clipped [min, max], valid min < gt < max, per-frame mean, "
                    "no median scaling",
        "request": evaluation_request(checkpoint, windows, baseline=baseline, median=requested_median, split=split,
                                      size=size, min_depth=min_depth, max_depth=max_depth, normals=normals,
                                      max_windows=max_windows),
    }
    result["per_frame"] = per_frame
    if output_dir is not None:
        write_results(result, output_dir)
        from cnmnet.previews import have_matplotlib, warn_no_matplotlib

        if have_matplotlib():
            write_figures(result, output_dir, worst)
        else:
            warn_no_matplotlib(f"{Path(output_dir) / HISTOGRAM_NAME} and the worst frames' panels")
    return result


def write_figures(result: dict[str, Any], output_dir: str | Path,
                  worst: list[tuple[float, int, dict[str, Any]]]) -> list[Path]:
    """``abs_rel_histogram.png`` (per-frame abs.rel, mean marked) and ``worst/NN_<scan>_<ref>.png`` panels
    (:func:`cnmnet.previews.write_panel`, network size) of the frames with the highest abs.rel; returns the
    paths written."""
    from cnmnet.previews import write_histogram, write_panel
    from cnmprep.names import check_scan_name, path_under

    output_dir = Path(output_dir)
    rows = result["per_frame"]
    values = np.array([r.get("abs_rel", np.nan) for r in rows], dtype=np.float64)
    name = "constant median" if result["settings"]["baseline"] else "model"
    paths = [write_histogram(output_dir / HISTOGRAM_NAME, values, marks={"mean": result["depth"]["abs_rel"]},
                             title=f"{name}: abs.rel per frame")]
    for rank, (abs_rel, position, data) in enumerate(worst, start=1):
        row = rows[position]
        scan = check_scan_name(row["scan"], result["settings"]["windows"])
        title = f"worst {rank}: {scan} frame {row['ref']}, abs.rel {abs_rel:.3f} (GT size)"
        if "normals_vs_gt_depth.mean" in row:
            title += f", normal angle {row['normals_vs_gt_depth.mean']:.1f} deg"
        paths.append(write_panel(path_under(output_dir / WORST_DIR, f"{rank:02d}_{scan}_{row['ref']:06d}.png"),
                                 data["image"], data["pred"], data["gt"], data["occlusion"], title=title))
    return paths


def write_results(result: dict[str, Any], output_dir: str | Path) -> Path:
    """``metrics.json`` (everything but the per-frame rows) and ``per_frame.csv`` in ``output_dir``."""
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    rows = result["per_frame"]
    columns = ["scan", "ref"] + sorted({k for r in rows for k in r} - {"scan", "ref"},
                                       key=lambda k: (k.count("."), k))
    tmp = output_dir / f".{PER_FRAME_NAME}.tmp"
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(output_dir / PER_FRAME_NAME)
    summary = {k: v for k, v in result.items() if k != "per_frame"}
    atomic_write_text(output_dir / METRICS_NAME, json.dumps(_finite_or_none(summary), indent=2))
    return output_dir / METRICS_NAME


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


DEPTH_LABELS = {"abs_rel": "abs.rel", "sq_rel": "sq.rel", "rmse": "rmse", "rmse_log": "rmse log",
                "scale_inv": "scale.inv", "delta1": "d<1.25", "delta2": "d<1.25^2", "delta3": "d<1.25^3", "l1": "l1"}
NORMAL_LABELS = {"mean": "mean", "median": "median", "rmse": "rmse", "pct_11_25": "<11.25", "pct_22_5": "<22.5",
                 "pct_30": "<30"}


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """Markdown table of one or more results (``{column name: evaluate() result}``) side by side.

    Depth errors in metres (rmse, l1) or unitless, delta as percent, normal angles in degrees and percent.
    """
    names = list(results)
    lines = ["| metric | " + " | ".join(names) + " |", "| --- |" + " ---: |" * len(names)]

    def fmt(v: Any, percent: bool = False, digits: int = 4) -> str:
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return "-"
        return f"{100 * v:.2f}" if percent else f"{v:.{digits}f}"

    for key, label in DEPTH_LABELS.items():
        pct = key.startswith("delta")
        lines.append(f"| {label}{' (%)' if pct else ''} | " +
                     " | ".join(fmt(results[n]["depth"].get(key), pct) for n in names) + " |")
    for group, title in (("normals_vs_gt_depth", "normal vs GT-depth normals"), ("normals_vs_cnm", "normal vs CNM")):
        if not any(group in results[n] for n in names):
            continue
        for key, label in NORMAL_LABELS.items():
            unit = "deg" if key in ("mean", "median", "rmse") else "%"
            lines.append(f"| {title} {label} ({unit}) | " +
                         " | ".join(fmt(results[n].get(group, {}).get(key), digits=2) for n in names) + " |")
    lines.append("| frames | " + " | ".join(str(results[n]["frames"]) for n in names) + " |")
    return "\n".join(lines)


def load_results(output_dir: str | Path) -> dict[str, Any]:
    """The ``metrics.json`` of an earlier evaluation."""
    path = Path(output_dir) / METRICS_NAME
    if not path.is_file():
        raise InputError(f"{path}: no metrics.json")
    return json.loads(path.read_text())
