"""Evaluation of plane segmentations against ground truth label images.

Label images are (H, W) integer arrays, 0 = not planar, planes > 0 (ids need not be consecutive).

* :func:`plane_iou_scores`: for every GT plane the best IoU with any predicted plane, and their mean.
* :func:`curved_as_planar`: fraction of curved-surface pixels labelled planar.
* :func:`plane_widths`: each plane's width (area over bounding-box diagonal), the measure PlaneRCNN's cleaning
  bounds and :class:`PlaneMeasureAccumulator` classes the GT planes by.
* :func:`rand_index`, :func:`variation_of_information`, :func:`segmentation_covering`: the segmentation
  metrics PlaneNet / PlaneRCNN report. They compare two partitions of the evaluated pixels, in which the
  label 0 is one segment like any other. PlaneRCNN evaluates them on the pixels of GT planes
  (``mask = gt > 0``); :func:`segmentation_scores` does that by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.planes.cleaning import box_diagonals, clean_labels, unique_labels
from cnmprep.geometry.planes.config import REFERENCE_PIXELS
from cnmprep.geometry.planes.labelling import label_bounding_boxes

WIDTH_CLASSES_PX = (20.0, 40.0)
"""Bounds of the width classes of the evaluated GT planes (:func:`plane_widths`, pixels at 640x480): thin below 20
(the cleaning keeps 10 and over: legs, rims, board edges, faces at grazing angles), medium 20-40, wide 40 and over."""
WIDTH_CLASS_NAMES = ("thin", "medium", "wide")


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


def plane_widths(labels: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(K,) float64 width of each plane ``ids`` (K,) of ``labels`` (H, W) int (non-negative ids): its area over its
    bounding-box diagonal, in pixels scaled to 640x480 (PlaneRCNN's cleaning keeps planes of width 10 and over). A
    straight strip of width w and length L >> w has width about w; a square of side a, a / sqrt(2). 0 for an id
    absent from the image."""
    check_array("labels", labels, ndim=2, dtype_kind="iu")
    check_array("ids", ids, ndim=1, dtype_kind="iu")
    if labels.size and int(labels.min()) < 0:
        raise InputError(f"labels: expected non-negative ids, got {int(labels.min())}")
    if len(ids) and int(np.min(ids)) < 0:
        raise InputError(f"ids: expected non-negative ids, got {int(np.min(ids))}")
    if labels.size == 0:
        return np.zeros(len(ids))
    present, inverse = unique_labels(np.asarray(labels))  # compact ids: the boxes' table is (ids, H + W)
    boxes = label_bounding_boxes(inverse, len(present) - 1)
    area = np.bincount(inverse.ravel(), minlength=len(present)).astype(np.float64)
    at = np.minimum(np.searchsorted(present, ids), len(present) - 1)
    found = present[at] == ids
    diagonal = np.where(found, box_diagonals(boxes[at]), 0.0)
    scale = np.sqrt(labels.size / REFERENCE_PIXELS)
    return np.divide(area[at], diagonal * scale, out=np.zeros(len(ids)), where=diagonal > 0)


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


def crossing_merges(pred: np.ndarray, gt: np.ndarray, normal_gt: np.ndarray, angle_deg: float = 60.0,
                    share: float = 0.2) -> int:
    """Pairs of GT planes whose normals differ by more than ``angle_deg`` that one predicted plane covers both
    of (more than ``share`` of each GT plane's pixels), summed over the predicted planes.

    Args:
        pred, gt: (H, W) int label images, 0 = not planar. normal_gt: (H, W, 3) float GT unit normals (any frame,
            the same for both labellings); a GT plane's normal is its renormalised mean.
    """
    check_array("pred", pred, ndim=2, dtype_kind="iu")
    check_array("gt", gt, shape=tuple(pred.shape), dtype_kind="iu")
    check_array("normal_gt", normal_gt, shape=(*pred.shape, 3), dtype_kind="f")
    table, gt_ids, pred_ids = contingency(pred, gt)
    rows, cols = gt_ids > 0, pred_ids > 0
    table, gt_ids = table[np.ix_(rows, cols)], gt_ids[rows]
    if table.size == 0:
        return 0
    sums = np.stack([np.bincount(gt.ravel(), weights=normal_gt[..., k].ravel().astype(np.float64),
                                 minlength=int(gt.max()) + 1)[gt_ids] for k in range(3)], axis=1)
    normals = sums / np.maximum(np.linalg.norm(sums, axis=1, keepdims=True), 1e-12)
    gt_area = np.bincount(gt.ravel(), minlength=int(gt.max()) + 1)[gt_ids]
    covers = table > share * gt_area[:, None]
    apart = normals @ normals.T < np.cos(np.deg2rad(angle_deg))
    bad = 0
    for q in range(table.shape[1]):
        idx = np.flatnonzero(covers[:, q])
        bad += int(np.triu(apart[np.ix_(idx, idx)], 1).sum())
    return bad


@dataclass
class PlaneMeasures:
    """The plane measures of a sequence (see :class:`PlaneMeasureAccumulator`).

    Attributes:
        mean_iou: mean over frames of the per-frame mean best IoU over the evaluated GT planes (unweighted).
        recall: share of evaluated GT plane occurrences whose best IoU is at least 0.5.
        curved_planar_max, curved_planar_mean: share of curved pixels (valid depth) labelled planar: the worst
            frame and the mean over frames with curved pixels.
        crossing_merges: predicted planes covering two GT planes more than 60 deg apart (all frames).
        id_consistency: mean over GT planes matched (IoU >= 0.5) in at least two frames of the share of their
            matched occurrences carrying their most frequent predicted id; ``id_consistency_pooled`` weights each
            occurrence equally.
        cnm_deg: mean angle (degrees) of the CNM against the GT normal over valid pixels that are GT planar and
            labelled planar (NaN when no CNM was given).
        frames: frames measured; gt_planes: evaluated GT plane occurrences.
        iou_thin, iou_medium, iou_wide: mean best IoU of the evaluated GT plane occurrences of each width class
            (:data:`WIDTH_CLASSES_PX`, :func:`plane_widths`), pooled over frames (NaN for a class without any);
            deficit_thin_share: the thin ones' share of the summed deficit ``1 - best IoU`` of all occurrences.
        dominant_id: per GT plane id, its most frequent predicted id among its matched occurrences.
    """

    mean_iou: float
    recall: float
    curved_planar_max: float
    curved_planar_mean: float
    crossing_merges: int
    id_consistency: float
    id_consistency_pooled: float
    cnm_deg: float
    frames: int
    gt_planes: int
    iou_thin: float
    iou_medium: float
    iou_wide: float
    deficit_thin_share: float
    dominant_id: dict


class PlaneMeasureAccumulator:
    """Accumulates the measures of issue 11 over the frames of a sequence (bounded memory: per GT plane a
    histogram of the predicted ids it was matched with).

    The evaluated GT planes of a frame are those PlaneRCNN's per-frame cleaning keeps
    (:func:`cnmprep.geometry.planes.clean_labels`: >= 500 px at 640x480 scaled with the resolution, >= 50 %
    valid depth, area >= 10 x bounding-box diagonal).
    """

    def __init__(self, config=None) -> None:
        self.config = config
        self._ious: list[float] = []
        self._hits = 0
        self._occurrences = 0
        self._curved: list[float] = []
        self._merges = 0
        self._ids: dict[int, dict[int, int]] = {}
        self._cnm_sum, self._cnm_count = 0.0, 0
        self._width_iou = np.zeros(len(WIDTH_CLASS_NAMES))  # per width class: summed best IoU, occurrences
        self._width_count = np.zeros(len(WIDTH_CLASS_NAMES), dtype=np.int64)

    def add(self, pred: np.ndarray, gt: np.ndarray, depth_valid: np.ndarray, curved_mask: np.ndarray,
            normal_gt: np.ndarray, cnm: np.ndarray | None = None) -> PlaneIouScores:
        """Add one frame: ``pred``, ``gt`` (H, W) int labels (GT ids global per scene), ``depth_valid`` and
        ``curved_mask`` (H, W) bool, ``normal_gt`` and ``cnm`` (H, W, 3) float unit normals in one frame.
        Returns the frame's :class:`PlaneIouScores` over the evaluated GT planes."""
        check_array("depth_valid", depth_valid, shape=tuple(np.shape(pred)), dtype_kind="b")
        evaluated = clean_labels(gt, depth_valid, self.config)
        scores = plane_iou_scores(pred, evaluated)
        if len(scores.gt_ids):
            self._ious.append(scores.mean_iou)
        matched = scores.best_iou >= 0.5
        self._hits += int(matched.sum())
        self._occurrences += len(scores.gt_ids)
        width_class = np.searchsorted(WIDTH_CLASSES_PX, plane_widths(evaluated, scores.gt_ids), side="right")
        self._width_iou += np.bincount(width_class, weights=scores.best_iou, minlength=len(WIDTH_CLASS_NAMES))
        self._width_count += np.bincount(width_class, minlength=len(WIDTH_CLASS_NAMES))
        for g, p in zip(scores.gt_ids[matched], scores.best_match[matched], strict=True):
            hist = self._ids.setdefault(int(g), {})
            hist[int(p)] = hist.get(int(p), 0) + 1
        if np.any(curved_mask & depth_valid):
            self._curved.append(curved_as_planar(pred, curved_mask, depth_valid))
        self._merges += crossing_merges(pred, evaluated, normal_gt)
        if cnm is not None:
            check_array("cnm", cnm, shape=(*np.shape(pred), 3), dtype_kind="f")
            planar = depth_valid & (gt > 0) & (pred > 0)
            cos = np.clip(np.sum(cnm[planar].astype(np.float64) * normal_gt[planar], axis=-1), -1.0, 1.0)
            self._cnm_sum += float(np.degrees(np.arccos(cos)).sum())
            self._cnm_count += int(planar.sum())
        return scores

    def result(self) -> PlaneMeasures:
        shares, top_total, all_total = [], 0, 0
        dominant = {}
        for g, hist in sorted(self._ids.items()):
            total = sum(hist.values())
            best_id, best = max(sorted(hist.items()), key=lambda kv: kv[1])
            dominant[g] = best_id
            top_total += best
            all_total += total
            if total >= 2:
                shares.append(best / total)
        nan = float("nan")
        width_iou = [float(s / c) if c else nan for s, c in zip(self._width_iou, self._width_count, strict=True)]
        deficit = self._width_count - self._width_iou
        return PlaneMeasures(
            mean_iou=float(np.mean(self._ious)) if self._ious else nan,
            recall=self._hits / self._occurrences if self._occurrences else nan,
            curved_planar_max=max(self._curved) if self._curved else 0.0,
            curved_planar_mean=float(np.mean(self._curved)) if self._curved else 0.0,
            crossing_merges=self._merges,
            id_consistency=float(np.mean(shares)) if shares else nan,
            id_consistency_pooled=top_total / all_total if all_total else nan,
            cnm_deg=self._cnm_sum / self._cnm_count if self._cnm_count else nan,
            frames=len(self._ious), gt_planes=self._occurrences, iou_thin=width_iou[0], iou_medium=width_iou[1],
            iou_wide=width_iou[2], deficit_thin_share=float(deficit[0] / deficit.sum()) if deficit.sum() > 0 else nan,
            dominant_id=dominant)


def plane_normal_errors(planes: np.ndarray, gt_normals: dict[int, np.ndarray], dominant_id: dict[int, int]
                        ) -> dict[int, float]:
    """Angle (degrees) between each GT plane's world normal and the normal of the scan plane it is most often
    matched with.

    Args:
        planes: (P, 4) float world rows of a scan plane table (id i + 1 is row i); gt_normals: GT id -> (3,) unit
            world normal; dominant_id: GT id -> scan plane id (:attr:`PlaneMeasures.dominant_id`).
    Returns:
        GT id -> angle in degrees (the sign of the normals is ignored), for the GT planes with a finite scan plane.
    """
    check_array("planes", planes, ndim=2, dtype_kind="f")
    out = {}
    for g, p in dominant_id.items():
        if g not in gt_normals or not 1 <= p <= len(planes) or not np.all(np.isfinite(planes[p - 1])):
            continue
        cos = abs(float(np.asarray(gt_normals[g], np.float64) @ planes[p - 1, :3]))
        out[g] = float(np.degrees(np.arccos(min(cos, 1.0))))
    return out
