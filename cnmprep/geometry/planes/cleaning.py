"""PlaneRCNN's per-frame cleaning, in one copy of its rules (:func:`planercnn_keep`): applied to the merged
pieces of a segmentation (with the rejection of curved regions and the final fit, :func:`clean_and_fit`) and to
any label image (:func:`clean_labels`: ground truth, rendered scan planes).
"""

from __future__ import annotations

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.planes.config import REFERENCE_PIXELS, PlaneConfig
from cnmprep.geometry.planes.curvature import curvature_sample, is_curved
from cnmprep.geometry.planes.fitting import planes_from_moments
from cnmprep.geometry.planes.frame import Frame
from cnmprep.geometry.planes.labelling import label_bounding_boxes
from cnmprep.geometry.planes.merging import Pieces


def box_diagonals(boxes: np.ndarray) -> np.ndarray:
    """(L,) float64 diagonal lengths (pixels) of (L, 4) int bounding boxes ``(row0, row1, col0, col1)`` (half
    open, :func:`~cnmprep.geometry.planes.labelling.label_bounding_boxes`): what PlaneRCNN's width rule divides the
    area by."""
    return np.hypot(boxes[:, 1] - boxes[:, 0], boxes[:, 3] - boxes[:, 2])


def planercnn_keep(area: np.ndarray, valid_area: np.ndarray, boxes: np.ndarray, area_scale: float,
                   config: PlaneConfig) -> np.ndarray:
    """PlaneRCNN's per-frame cleaning rules (the only copy): which planes to keep.

    A plane is kept when it has at least ``min_area_px`` pixels, at least ``min_valid_fraction`` of them with
    valid depth, and an area of at least ``min_width_px`` times its bounding-box diagonal (sizes given at
    640x480, scaled by ``area_scale`` for areas and its square root for lengths).

    Args:
        area: (L,) int pixels of each plane; valid_area: (L,) int its pixels with valid depth.
        boxes: (L, 4) int bounding boxes ``(row0, row1, col0, col1)`` (half open) in the same pixels.
        area_scale: pixels of the image the counts are taken on / (640 * 480).
        config: the thresholds.
    Returns:
        (L,) bool.
    """
    diagonal = box_diagonals(boxes)
    return ((area >= config.min_area_px * area_scale)
            & (valid_area >= config.min_valid_fraction * np.maximum(area, 1))
            & (area >= config.min_width_px * float(np.sqrt(area_scale)) * np.maximum(diagonal, 1e-9)))


def clean_and_fit(labels: np.ndarray, pieces: Pieces, frame: Frame, dense: Frame, factor: int, config: PlaneConfig,
                  stats: dict
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop regions failing PlaneRCNN's cleaning and curved ones, keep the ``max_planes`` largest,
    renumber by decreasing area, and return the plane of each fitted on its inliers (``pieces.labels``,
    before hole filling). ``frame`` is the labelling grid, ``dense`` the ``factor`` times
    denser grid the curvature test samples."""
    num = pieces.num
    by_validity = np.bincount((labels * 2 + frame.depth_valid).ravel(), minlength=2 * num + 2).reshape(-1, 2)
    area = by_validity[1:].sum(axis=1)
    valid_area = by_validity[1:, 1]
    boxes = pieces.boxes
    keep = planercnn_keep(area, valid_area, boxes, frame.area_scale, config) & (pieces.count >= 3)
    normals, offsets, _ = planes_from_moments(pieces.wsum, pieces.first, pieces.second)
    stats["num_cleaned"] = int(num - keep.sum())
    curved = 0
    for label in np.flatnonzero(keep) + 1:
        points, weights, local_normals, interior = curvature_sample(dense, factor, pieces.labels, int(label),
                                                                    boxes[label - 1], normals[label - 1],
                                                                    offsets[label - 1], config)
        if is_curved(points, weights, normals[label - 1], config, local_normals, interior):
            keep[label - 1] = False
            curved += 1
    stats["num_curved"] = curved
    kept = np.flatnonzero(keep)
    kept = kept[np.argsort(-area[kept], kind="stable")][: config.max_planes]
    lut = np.zeros(num + 1, dtype=np.int32)
    lut[kept + 1] = np.arange(1, len(kept) + 1, dtype=np.int32)
    params = np.concatenate([normals[kept], offsets[kept, None]], axis=1).reshape(-1, 4).astype(np.float64)
    final_sub = lut[pieces.labels.ravel()]
    table = np.concatenate([np.zeros((1, 4)), params]).T.copy()
    nx, ny, nz, offset = (column[final_sub] for column in table)
    x, y, z = (c.ravel() for c in frame.xyz)
    dist = np.abs(x * nx + y * ny + z * nz - offset)
    sums = np.bincount(final_sub, weights=dist, minlength=len(kept) + 1)[1:]
    residuals = sums / np.maximum(np.bincount(final_sub, minlength=len(kept) + 1)[1:], 1)
    return lut[labels], params, residuals


def clean_labels(labels: np.ndarray, depth_valid: np.ndarray, config: PlaneConfig | None = None,
                 extent: np.ndarray | None = None, image_pixels: int | None = None) -> np.ndarray:
    """PlaneRCNN's per-frame cleaning applied to any label image (e.g. ground truth, to evaluate on the
    planes a segmenter is allowed to return): labels with fewer than ``min_area_px`` pixels, under
    ``min_valid_fraction`` valid depth, or area / bounding-box diagonal under ``min_width_px`` (all
    scaled from 640x480) become 0; the others keep their ids.

    With ``extent`` the rules judge each plane on its extent: its pixels in ``labels`` and the pixels that
    ``labels`` leaves unlabelled (0) and ``extent`` gives to it (ids absent from ``labels`` are ignored). The
    rendering of a plane that a normal gate trims along its boundaries is judged on the whole plane, as PlaneRCNN
    judged its mesh's rendering; only the labels are returned.

    Args:
        labels: (H, W) int label image, 0 = not planar; depth_valid: (H, W) bool.
        config: the thresholds (default :class:`PlaneConfig`).
        extent: optional (H, W) int label image (0 = none), e.g. ``labels`` grown into its boundary bands.
        image_pixels: the pixels of the image ``labels`` is cut from, which the thresholds scale with (default
            H * W: the whole image).
    Returns:
        (H, W) int32 labels.
    """
    check_array("labels", labels, ndim=2, dtype_kind="iu")
    check_array("depth_valid", depth_valid, shape=tuple(labels.shape), dtype_kind="b")
    if extent is not None:
        check_array("extent", extent, shape=tuple(labels.shape), dtype_kind="iu")
    h, w = labels.shape
    if image_pixels is None:
        image_pixels = h * w
    if isinstance(image_pixels, bool) or not isinstance(image_pixels, (int, np.integer)) or image_pixels < h * w:
        raise InputError(f"image_pixels: expected an integer >= the labels' {h * w} pixels, got {image_pixels!r}")
    config = config or PlaneConfig()
    area_scale = image_pixels / REFERENCE_PIXELS
    ids, inverse = unique_labels(np.asarray(labels))
    num = len(ids) - 1 if ids[0] == 0 else len(ids)
    if ids[0] != 0:
        inverse += 1
    judged = inverse if extent is None else _with_extent(inverse, ids, np.asarray(extent))
    area = np.bincount(judged.ravel(), minlength=num + 1)[1:]
    valid_area = np.bincount(judged[depth_valid], minlength=num + 1)[1:]
    keep = planercnn_keep(area, valid_area, label_bounding_boxes(judged, num)[1:], area_scale, config)
    kept_ids = ids[ids != 0] if ids[0] == 0 else ids
    lut = np.concatenate([[0], np.where(keep, kept_ids, 0)]).astype(np.int32)
    return lut[inverse]


def _with_extent(inverse: np.ndarray, ids: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """``inverse`` (H, W) int32 positions of the labels among ``[0] + ids``, its zeros taking the position of
    ``extent``'s id where that id is one of ``ids`` (:func:`clean_labels`)."""
    listed = ids if ids[0] == 0 else np.concatenate([[0], ids])
    position = np.minimum(np.searchsorted(listed, extent), len(listed) - 1)
    known = listed[position] == extent
    return np.where(inverse > 0, inverse, np.where(known, position, 0)).astype(np.int32)


def unique_labels(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(labels, return_inverse=True)`` of an (H, W) int label image: the ids present (ascending) and the
    inverse (H, W) int32; by counting when the ids are non-negative and below 2^22 (label images: ids need no
    sort)."""
    if labels.size and labels.min() >= 0 and labels.max() < 1 << 22:
        ids = np.flatnonzero(np.bincount(labels.ravel())).astype(labels.dtype)
        lut = np.zeros(int(ids[-1]) + 1, dtype=np.int32)
        lut[ids] = np.arange(len(ids), dtype=np.int32)
        return ids, lut[labels]
    ids, inverse = np.unique(labels, return_inverse=True)
    return ids, inverse.reshape(labels.shape).astype(np.int32)
