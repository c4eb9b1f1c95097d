"""Evaluation of plane segmentations against ground truth label images.

Label images are (H, W) integer arrays, 0 = not planar, planes > 0 (ids need not be consecutive).

* :func:`plane_iou_scores`: for every GT plane the best IoU with any predicted plane, and their mean.
* :func:`curved_as_planar`: fraction of curved-surface pixels labelled planar.
* :func:`rand_index`, :func:`variation_of_information`, :func:`segmentation_covering`: the segmentation
  metrics PlaneNet / PlaneRCNN report. They compare two partitions of the evaluated pixels, in which the
  label 0 is one segment like any other. PlaneRCNN evaluates them on the pixels of GT planes
  (``mask = gt > 0``); :func:`segmentation_scores` does that by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cnmprep.errors import InputError, check_array


@dataclass(frozen=True)
class PlaneIouScores:
    """Best-match IoU of each GT plane.

    Attributes:
        mean_iou: mean of ``best_iou`` (NaN when there is no GT plane).
        gt_ids: (G,) int64 the GT plane ids evaluated (ascending).
        best_iou: (G,) float64 best IoU of each with any predicted plane (0 when none overlaps).
        best_match: (G,) int64 the predicted id achieving it (0 when none overlaps).
    """

    mean_iou: float
    gt_ids: np.ndarray
    best_iou: np.ndarray
    best_match: np.ndarray


def _check_pair(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    check_array("pred", pred, ndim=2, dtype_kind="iu")
    check_array("gt", gt, shape=tuple(pred.shape), dtype_kind="iu")
    if mask is None:
        return np.ones(pred.shape, dtype=bool)
    check_array("mask", mask, shape=tuple(pred.shape), dtype_kind="b")
    return np.asarray(mask, dtype=bool)


def contingency(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contingency table of two flat label arrays: ``(table (G, Q) int64, gt ids (G,), pred ids (Q,))``,
    ``table[i, j]`` = number of elements with gt id ``gt_ids[i]`` and pred id ``pred_ids[j]``."""
    gt_ids, gt_inv = np.unique(np.asarray(gt).ravel(), return_inverse=True)
    pred_ids, pred_inv = np.unique(np.asarray(pred).ravel(), return_inverse=True)
    table = np.bincount(gt_inv * len(pred_ids) + pred_inv, minlength=len(gt_ids) * len(pred_ids))
    return table.reshape(len(gt_ids), len(pred_ids)).astype(np.int64), gt_ids, pred_ids


def plane_iou_scores(pred: np.ndarray, gt: np.ndarray, min_area: int = 0, mask: np.ndarray | None = None
                     ) -> PlaneIouScores:
    """Mean over GT planes of the best IoU with any predicted plane.

    Args:
        pred, gt: (H, W) int label images, 0 = not planar.
        min_area: GT planes with fewer pixels (inside ``mask``) are not evaluated.
        mask: optional (H, W) bool, pixels to evaluate (e.g. valid depth); default all.
    Returns:
        :class:`PlaneIouScores`. IoU counts pixels: |pred == p and gt == g| / |pred == p or gt == g|.
    """
    keep = _check_pair(pred, gt, mask)
    if not isinstance(min_area, int | np.integer) or min_area < 0:
        raise InputError(f"min_area: expected an integer >= 0, got {min_area!r}")
    table, gt_ids, pred_ids = contingency(pred[keep], gt[keep])
    gt_area = table.sum(axis=1)
    pred_area = table.sum(axis=0)
    rows = (gt_ids > 0) & (gt_area >= max(min_area, 1))
    cols = pred_ids > 0
    inter = table[np.ix_(rows, cols)].astype(np.float64)
    union = gt_area[rows, None] + pred_area[None, cols] - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    if iou.shape[1]:
        best = iou.argmax(axis=1)
        best_iou = iou[np.arange(len(best)), best]
        best_match = np.where(best_iou > 0, pred_ids[cols][best], 0)
    else:
        best_iou = np.zeros(int(rows.sum()))
        best_match = np.zeros(int(rows.sum()), dtype=np.int64)
    mean = float(best_iou.mean()) if len(best_iou) else float("nan")
    return PlaneIouScores(mean_iou=mean, gt_ids=gt_ids[rows].astype(np.int64), best_iou=best_iou,
                          best_match=np.asarray(best_match, dtype=np.int64))


def curved_as_planar(pred: np.ndarray, curved_mask: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Fraction of curved-surface pixels (``curved_mask`` (H, W) bool, restricted to ``mask``) that
    ``pred`` (H, W) int labels planar (> 0); 0.0 when there is no curved pixel."""
    check_array("pred", pred, ndim=2, dtype_kind="iu")
    check_array("curved_mask", curved_mask, shape=tuple(pred.shape), dtype_kind="b")
    curved = np.asarray(curved_mask, dtype=bool)
    if mask is not None:
        check_array("mask", mask, shape=tuple(pred.shape), dtype_kind="b")
        curved = curved & mask
    total = int(curved.sum())
    return float((pred[curved] > 0).sum() / total) if total else 0.0


def rand_index(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Rand index: fraction of unordered pixel pairs (inside ``mask``) on which the two segmentations
    agree (same segment in both, or different in both). 1.0 for fewer than two pixels."""
    keep = _check_pair(pred, gt, mask)
    table, _, _ = contingency(pred[keep], gt[keep])
    n = float(table.sum())
    if n < 2:
        return 1.0
    pairs = n * (n - 1) / 2

    def same(counts: np.ndarray) -> float:
        c = counts.astype(np.float64)
        return float((c * (c - 1) / 2).sum())

    disagreements = same(table.sum(axis=1)) + same(table.sum(axis=0)) - 2 * same(table)
    return 1.0 - disagreements / pairs


def variation_of_information(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Variation of information ``H(pred | gt) + H(gt | pred)`` in nats over the pixels inside ``mask``
    (0 for identical partitions; 0.0 when no pixel is evaluated)."""
    keep = _check_pair(pred, gt, mask)
    table, _, _ = contingency(pred[keep], gt[keep])
    n = float(table.sum())
    if n == 0:
        return 0.0
    joint = table[table > 0] / n
    p_gt = table.sum(axis=1) / n
    p_pred = table.sum(axis=0) / n
    h_joint = -float((joint * np.log(joint)).sum())
    h_gt = -float((p_gt[p_gt > 0] * np.log(p_gt[p_gt > 0])).sum())
    h_pred = -float((p_pred[p_pred > 0] * np.log(p_pred[p_pred > 0])).sum())
    return max(0.0, 2 * h_joint - h_gt - h_pred)


def segmentation_covering(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                          symmetric: bool = False) -> float:
    """Covering of ``gt`` by ``pred``: ``sum over GT segments R of |R| max over pred segments R' of
    IoU(R, R')``, divided by the number of evaluated pixels. ``symmetric`` averages it with the covering
    of ``pred`` by ``gt``. 1.0 when no pixel is evaluated."""
    keep = _check_pair(pred, gt, mask)
    table, _, _ = contingency(pred[keep], gt[keep])
    n = float(table.sum())
    if n == 0:
        return 1.0
    gt_area = table.sum(axis=1)
    pred_area = table.sum(axis=0)
    iou = table / (gt_area[:, None] + pred_area[None, :] - table)
    gt_cover = float((gt_area * iou.max(axis=1)).sum() / n)
    if not symmetric:
        return gt_cover
    return 0.5 * (gt_cover + float((pred_area * iou.max(axis=0)).sum() / n))


def segmentation_scores(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """``{"ri", "voi", "sc"}`` of ``pred`` against ``gt`` over ``mask`` (default: the GT planes' pixels,
    as PlaneRCNN evaluates them)."""
    if mask is None:
        check_array("gt", gt, ndim=2, dtype_kind="iu")
        mask = np.asarray(gt) > 0
    return {"ri": rand_index(pred, gt, mask), "voi": variation_of_information(pred, gt, mask),
            "sc": segmentation_covering(pred, gt, mask)}
