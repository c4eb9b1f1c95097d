"""The segmentation pipeline of one frame: frame preparation, candidate planes from a proposer, labelling,
merging, cleaning and the final full-resolution labels numbered by decreasing area.

All in the camera frame, metres; plane rows ``(nx, ny, nz, d)`` with ``n . X = d`` and ``d < 0``.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from cnmprep.errors import InputError
from cnmprep.geometry.planes import grow, ransac
from cnmprep.geometry.planes.cleaning import clean_and_fit
from cnmprep.geometry.planes.config import PlaneConfig, PlaneSegmentation
from cnmprep.geometry.planes.filling import fill_enclosed
from cnmprep.geometry.planes.frame import FitSample, Frame, check_inputs, label_step, prepare_frame
from cnmprep.geometry.planes.labelling import assign_pixels, refine_boundaries, split_components
from cnmprep.geometry.planes.merging import Pieces, merge_coplanar

METHODS = ("ransac", "grow")


def segment_planes(depth: np.ndarray, K: np.ndarray, normals: np.ndarray, valid: np.ndarray,
                   method: str = "ransac", config: PlaneConfig | None = None, seed: int = 0, stride: int = 1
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
        stride: segment every ``stride``-th pixel in both directions (pixel ``(r, c)`` of the subsampled image
            is pixel ``(stride r, stride c)``, so the intrinsics become ``K`` with its first two rows divided by
            ``stride``; sizes in pixels scale with the subsampled image as with any resolution) and return
            full-size labels, each subsampled pixel's label over its ``stride`` x ``stride`` block. At 640x480
            and 2 the proposers' grid, the labelling grid (every 4th pixel) and the curvature sample (every 2nd)
            fall on the pixels they use at full size and only the boundary refinement runs at half size; at 4
            the refinement is skipped and the curvature sample thinned. For planes that only seed a scan's planes
            (``build-cnm`` in scan scope, where the scan planes rendered into the frame are the output).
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
    most = min(depth.shape) // 2
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or not 1 <= stride <= most:
        raise InputError(f"stride: expected an integer in [1, {most}] for a {depth.shape} image, "
                         f"got {stride!r}")
    full_shape = depth.shape
    if stride > 1:
        K = np.asarray(K, dtype=np.float64).copy()
        K[:2] /= stride
        depth, normals, valid = (np.ascontiguousarray(a[::stride, ::stride]) for a in (depth, normals, valid))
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
    if stride > 1:
        labels = np.repeat(np.repeat(labels, stride, axis=0), stride, axis=1)[:full_shape[0], :full_shape[1]]
    stats["ms"] = (time.perf_counter() - start) * 1e3
    return PlaneSegmentation(labels=labels, params=params, residuals=residuals, stats=stats, method=method,
                             config=config)


def finalize(frame: Frame, candidates: np.ndarray, coarse: np.ndarray, step: int, config: PlaneConfig,
             stats: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn candidate planes into the final labels, parameters and residuals.

    On every :func:`label_step`-th pixel: per-pixel assignment (:func:`assign_pixels`), 8-connected
    components, merging of adjacent coplanar pieces, hole filling, PlaneRCNN's cleaning, rejection of
    curved regions, the ``max_planes`` largest and a weighted least-squares fit per plane. Then at full
    resolution: pixels inside a region take its label, pixels at region boundaries are decided by
    :func:`refine_boundaries`; planes are numbered by decreasing full-resolution area.

    Args:
        frame: prepared inputs; candidates: (C, 4) plane rows; coarse, step: see :func:`assign_pixels`.
        stats: updated in place (``num_candidates``, ``num_merged``, ``num_cleaned``, ``num_curved``).
    Returns:
        ``labels (H, W) int32 1..P by decreasing area, params (P, 4) float64, residuals (P,) float64``
        (mean absolute distance over the plane's inliers on the labelling grid, metres).
    """
    step_labels, step_curvature = label_step(frame)
    low = frame.subsampled(step_labels)
    cos_normal = np.float32(np.cos(np.deg2rad(config.assign_angle_deg)))
    labels = assign_pixels(low, candidates, coarse, step, cos_normal, spacing=step_labels)
    stats["num_candidates"] = len(candidates)
    min_area = config.min_area_px * low.area_scale
    labels, _, boxes = split_components(labels, len(candidates), min_pixels=max(4, int(0.05 * min_area)))
    sample = FitSample.of(low, config)
    pieces, stats["num_merged"] = merge_coplanar(Pieces.of(labels, boxes, sample), low, config)
    filled = pieces.labels
    if config.fill_holes_px > 0:
        side = 2 * config.fill_holes_px * low.length_scale + 1
        filled = fill_enclosed(pieces.labels, low.depth_valid, small=int(side * side))
    low_labels, params, residuals = clean_and_fit(filled, pieces, low, frame.subsampled(step_curvature),
                                                  step_labels // step_curvature, config, stats)
    full = refine_boundaries(frame, low_labels, params, cos_normal, step_labels)
    area = cv2.calcHist([full], [0], None, [256], [0, 256]).ravel()[1:len(params) + 1]
    order = np.argsort(-area, kind="stable")
    lut = np.zeros(256, dtype=np.uint8)
    lut[order + 1] = np.arange(1, len(params) + 1)
    return cv2.LUT(full, lut).astype(np.int32), params[order], residuals[order]
