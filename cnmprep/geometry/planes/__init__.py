"""Plane segmentation of depth frames, standing in for PlaneRCNN's planes in the CNM ground truth.

Two methods behind one function, :func:`segment_planes`:

* ``"ransac"`` (default): sequential RANSAC with point + normal hypotheses scored in one vectorised
  batch on a subsample (:mod:`.ransac`).
* ``"grow"``: cell-based region growing in the spirit of PEAC / CAPE (:mod:`.grow`).

Both share the depth-dependent noise model (Kinect ``sigma(z) = 1.425e-3 z^2`` m), the per-pixel normal
consistency test, connected components, merging of adjacent coplanar pieces (never across 60 deg),
rejection of curved regions and PlaneRCNN's per-frame cleaning (:mod:`.cleaning`). Evaluation metrics
(best-match IoU, curved-as-planar, Rand index, variation of information, segmentation covering) are in
:mod:`.metrics`.
"""

from __future__ import annotations

import time

import numpy as np

from cnmprep.errors import InputError
from cnmprep.geometry.planes import grow, ransac
from cnmprep.geometry.planes.cleaning import clean_labels, finalize
from cnmprep.geometry.planes.core import PlaneConfig, PlaneSegmentation, check_inputs, prepare_frame
from cnmprep.geometry.planes.metrics import (
    PlaneIouScores,
    curved_as_planar,
    plane_iou_scores,
    rand_index,
    segmentation_covering,
    segmentation_scores,
    variation_of_information,
)

METHODS = ("ransac", "grow")


def segment_planes(depth: np.ndarray, K: np.ndarray, normals: np.ndarray, valid: np.ndarray,
                   method: str = "ransac", config: PlaneConfig | None = None, seed: int = 0
                   ) -> PlaneSegmentation:
    """Segment the planes of one depth frame.

    Args:
        depth: (H, W) float depth in metres (z, camera frame), 0 (or non-finite) = invalid.
        K: (3, 3) float intrinsics in pixels (pixel centres at integer coordinates).
        normals: (H, W, 3) float32 unit camera-frame normals facing the camera, 0 where undefined
            (e.g. from :func:`cnmprep.geometry.normals.estimate_normals`).
        valid: (H, W) bool, pixels whose normal is defined.
        method: ``"ransac"`` or ``"grow"``.
        config: settings (defaults: :class:`PlaneConfig()`).
        seed: seeds the random sampling; the same inputs and seed give identical outputs.
    Returns:
        :class:`PlaneSegmentation`: ``labels`` (H, W) int32 (0 = not planar, planes 1..P by decreasing
        area), ``params`` (P, 4) float64 ``(nx, ny, nz, d)`` with ``n . X = d`` (camera frame, metres, n
        unit facing the camera, d < 0), ``residuals`` (P,) float64 mean absolute point-to-plane distance
        (metres) over each plane's inlier pixels on the labelling grid (every 4th pixel in both directions at
        640x480, every 2nd at 320x240), ``stats`` (``num_planes``, ``planar_coverage`` = planar fraction
        of the valid-depth pixels, ``ms``, and counters of the stages).
    Raises:
        InputError: wrong shapes or dtypes, non-finite intrinsics, unknown method, bad config type.
    """
    start = time.perf_counter()
    if method not in METHODS:
        raise InputError(f"method: expected one of {METHODS}, got {method!r}")
    if config is None:
        config = PlaneConfig()
    elif not isinstance(config, PlaneConfig):
        raise InputError(f"config: expected a PlaneConfig, got {type(config).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise InputError(f"seed: expected an integer, got {seed!r}")
    check_inputs(depth, K, normals, valid)
    rng = np.random.default_rng(int(seed))
    frame = prepare_frame(depth, K, normals, valid, config)
    stats: dict = {}
    finder = ransac.find_candidates if method == "ransac" else grow.find_candidates
    candidates, coarse, step = finder(frame, config, rng, stats)
    stats["ms_candidates"] = (time.perf_counter() - start) * 1e3
    labels, params, residuals = finalize(frame, candidates, coarse, step, config, stats)
    num_valid = int(frame.depth_valid.sum())
    stats["num_planes"] = int(len(params))
    stats["planar_coverage"] = float((labels[frame.depth_valid] > 0).sum() / num_valid) if num_valid else 0.0
    stats["ms"] = (time.perf_counter() - start) * 1e3
    return PlaneSegmentation(labels=labels, params=params, residuals=residuals, stats=stats, method=method,
                             config=config)


__all__ = [
    "METHODS",
    "PlaneConfig",
    "PlaneIouScores",
    "PlaneSegmentation",
    "clean_labels",
    "curved_as_planar",
    "plane_iou_scores",
    "rand_index",
    "segment_planes",
    "segmentation_covering",
    "segmentation_scores",
    "variation_of_information",
]
