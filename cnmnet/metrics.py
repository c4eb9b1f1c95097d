"""Depth and normal metrics of one frame, with the CNMNet release's evaluation protocol.

Depth (GUIDE section 2): the prediction is clipped to ``[min_depth, max_depth]``; valid pixels are those
whose ground truth is finite and strictly inside ``(min_depth, max_depth)``; with ``d = ln(gt) - ln(pred)``
over valid pixels::

    abs_rel   = mean |p - g| / g            sq_rel = mean (p - g)^2 / g
    rmse      = sqrt mean (p - g)^2          rmse_log = sqrt mean d^2
    scale_inv = sqrt(mean d^2 - (mean d)^2)  l1 = mean |p - g|
    delta_i   = fraction of pixels with |d| < ln(1.25^i), i = 1, 2, 3   (a fraction in [0, 1])

No median scaling. Metrics are computed per frame; a dataset's numbers are the mean over frames.

Normals: the angle between predicted and ground-truth normals, in degrees, over the masked pixels where
both normals are defined (non-zero): mean, median, rmse, and the percentage of pixels under 11.25, 22.5
and 30 degrees.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cnmprep.errors import InputError

__all__ = [
    "ANGLE_THRESHOLDS", "angular_errors", "DEPTH_KEYS", "depth_metrics", "mean_over_frames", "NORMAL_KEYS",
    "normal_metrics",
]

DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "scale_inv", "delta1", "delta2", "delta3", "l1")
NORMAL_KEYS = ("mean", "median", "rmse", "pct_11_25", "pct_22_5", "pct_30")
ANGLE_THRESHOLDS = (11.25, 22.5, 30.0)


def _as_numpy(name: str, value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # torch tensor
        value = value.detach().cpu().numpy()
    if not isinstance(value, np.ndarray):
        raise InputError(f"{name}: expected a numpy array or torch tensor, got {type(value).__name__}")
    return value


def depth_metrics(pred: Any, gt: Any, min_depth: float = 0.3, max_depth: float = 8.0) -> dict[str, float]:
    """Depth metrics of one frame (the release's clipping and masking; see the module docstring).

    Args:
        pred: (H, W) predicted depth in metres (numpy or torch, any float dtype), already at the ground
            truth's size. Values are clipped to ``[min_depth, max_depth]``; +inf (zero inverse depth) is
            clipped like any large value, NaN on a valid pixel is an error.
        gt: (H, W) ground-truth depth in metres; 0, non-finite and out-of-range values are ignored.
        min_depth, max_depth: evaluation range in metres, ``0 < min_depth < max_depth``.
    Returns:
        dict with keys :data:`DEPTH_KEYS` (float; metres for rmse and l1, fractions for delta1..3).
        Every value is NaN when the frame has no valid pixel.
    """
    pred = _as_numpy("pred", pred)
    gt = _as_numpy("gt", gt)
    if pred.ndim != 2 or gt.ndim != 2:
        raise InputError(f"depth_metrics: expected (H, W) arrays, got pred {pred.shape} and gt {gt.shape}")
    if pred.shape != gt.shape:
        raise InputError(f"depth_metrics: pred shape {pred.shape} differs from gt shape {gt.shape} "
                         "(resize the prediction to the ground truth's size first)")
    if pred.dtype.kind not in "fiu" or gt.dtype.kind not in "fiu":
        raise InputError(f"depth_metrics: expected numeric arrays, got {pred.dtype} and {gt.dtype}")
    if not 0 < min_depth < max_depth:
        raise InputError(f"depth_metrics: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    g64 = gt.astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(g64) & (g64 > min_depth) & (g64 < max_depth)
    if not valid.any():
        return {k: float("nan") for k in DEPTH_KEYS}
    p = pred.astype(np.float64)[valid]
    if np.isnan(p).any():
        raise InputError(f"depth_metrics: prediction is NaN at {int(np.isnan(p).sum())} valid pixels")
    p = np.clip(p, min_depth, max_depth)
    g = g64[valid]
    diff = p - g
    d = np.log(g) - np.log(p)
    mean_d2 = float(np.mean(d * d))
    mean_d = float(np.mean(d))
    abs_d = np.abs(d)
    return {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff * diff / g)),
        "rmse": float(np.sqrt(np.mean(diff * diff))),
        "rmse_log": float(np.sqrt(mean_d2)),
        "scale_inv": float(np.sqrt(max(mean_d2 - mean_d * mean_d, 0.0))),
        "delta1": float(np.mean(abs_d < np.log(1.25))),
        "delta2": float(np.mean(abs_d < np.log(1.25 ** 2))),
        "delta3": float(np.mean(abs_d < np.log(1.25 ** 3))),
        "l1": float(np.mean(np.abs(diff))),
    }


def angular_errors(pred: Any, gt: Any, mask: Any | None = None) -> np.ndarray:
    """Angles in degrees between two normal maps over the pixels where both are defined.

    Args:
        pred, gt: (..., 3) normals (numpy or torch; need not be unit length; zero = undefined).
        mask: (...) bool, the pixels to score, or None for all.
    Returns:
        (M,) float64 angles in [0, 180] degrees of the masked pixels where both normals are non-zero.
    """
    pred = _as_numpy("pred", pred).astype(np.float64)
    gt = _as_numpy("gt", gt).astype(np.float64)
    if pred.shape != gt.shape or pred.ndim < 1 or pred.shape[-1] != 3:
        raise InputError(f"normal maps: expected matching (..., 3) arrays, got pred {pred.shape} and gt {gt.shape}")
    if mask is None:
        mask = np.ones(pred.shape[:-1], dtype=bool)
    mask = _as_numpy("mask", mask)
    if mask.shape != pred.shape[:-1]:
        raise InputError(f"normal mask: expected shape {pred.shape[:-1]}, got {mask.shape}")
    if mask.dtype != bool:
        raise InputError(f"normal mask: expected a bool array, got {mask.dtype}")
    pn = np.linalg.norm(pred, axis=-1)
    gn = np.linalg.norm(gt, axis=-1)
    with np.errstate(invalid="ignore"):
        use = mask & (pn > 1e-6) & (gn > 1e-6) & np.isfinite(pn) & np.isfinite(gn)
    cos = np.sum(pred[use] * gt[use], axis=-1) / (pn[use] * gn[use])
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def normal_metrics(pred: Any, gt: Any, mask: Any | None = None) -> dict[str, float]:
    """Normal metrics of one frame.

    Args:
        pred: (H, W, 3) predicted normals (camera frame; zero = undefined).
        gt: (H, W, 3) ground-truth normals (same frame convention).
        mask: (H, W) bool pixels to score (e.g. valid ground-truth depth), or None for all pixels.
            Pixels where either normal is zero are skipped as well.
    Returns:
        dict with keys :data:`NORMAL_KEYS`: ``mean``, ``median``, ``rmse`` in degrees, ``pct_11_25``,
        ``pct_22_5``, ``pct_30`` in percent. NaN everywhere when no pixel is scored.
    """
    angles = angular_errors(pred, gt, mask)
    if angles.size == 0:
        return {k: float("nan") for k in NORMAL_KEYS}
    out = {
        "mean": float(np.mean(angles)),
        "median": float(np.median(angles)),
        "rmse": float(np.sqrt(np.mean(angles * angles))),
    }
    for key, threshold in zip(NORMAL_KEYS[3:], ANGLE_THRESHOLDS):
        out[key] = float(100.0 * np.mean(angles < threshold))
    return out


def mean_over_frames(per_frame: list[dict[str, float]], keys: tuple[str, ...]) -> dict[str, float]:
    """Mean of each metric over the frames where it is finite (frames without valid pixels are skipped).

    Args:
        per_frame: one metrics dict per frame.
        keys: the metric names to average.
    Returns:
        dict key -> mean (NaN if no frame has a finite value) plus ``frames``: the number of frames averaged
        for the first key.
    """
    out: dict[str, float] = {}
    for k in keys:
        vals = np.array([m[k] for m in per_frame if k in m], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[k] = float(vals.mean()) if vals.size else float("nan")
    first = np.array([m.get(keys[0], np.nan) for m in per_frame], dtype=np.float64)
    out["frames"] = int(np.isfinite(first).sum())
    return out
