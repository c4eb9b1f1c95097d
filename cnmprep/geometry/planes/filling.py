"""Filling of the holes one plane encloses in a label image: sensor holes and outliers of a segmentation
(:func:`fill_enclosed`), the specks a normal gate leaves inside a rendered plane (:func:`fill_enclosed_inliers`),
and sensor holes along a rendered plane, by ray casting (:func:`fill_holes_along_rays`).

All in the camera frame, metres; plane rows ``(nx, ny, nz, d)`` with ``n . X = d``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import cv2
import numpy as np

from cnmprep.errors import InputError
from cnmprep.geometry.camera import plane_pixel_coefficients
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.config import PlaneConfig
from cnmprep.geometry.planes.labelling import check_count, check_rendered_labels

SPECK_INLIER_SHARE = 0.9  # fill_enclosed_inliers fills a region when this share of its pixels with depth are inliers


class _Regions(NamedTuple):
    """The 4-connected regions of unlabelled pixels of a label image (:func:`_enclosed_regions`)."""

    components: np.ndarray  # (H, W) int32 region of each pixel, 0 = labelled
    enclosed: np.ndarray  # per region, bool: one plane alone touches it (4-neighbours), off the image border
    enclosing: np.ndarray  # per region, int32: that plane's label (0 where not enclosed)
    area: np.ndarray  # per region, int: pixels
    pixels: np.ndarray  # (N,) flat indices of the pixels of the regions tested for enclosure
    region: np.ndarray  # (N,) their regions


def _enclosed_regions(labels: np.ndarray, max_area: int | None = None) -> _Regions | None:
    """The regions of unlabelled pixels of an (H, W) int label image and which of them one plane encloses (only
    regions of at most ``max_area`` pixels are tested, all without it); None when no pixel is unlabelled."""
    unlabelled = labels == 0
    count, comp, comp_stats, _ = cv2.connectedComponentsWithStats(unlabelled.view(np.uint8), connectivity=4)
    if count <= 1:
        return None
    h, w = labels.shape
    left, top = comp_stats[:, cv2.CC_STAT_LEFT], comp_stats[:, cv2.CC_STAT_TOP]
    right, bottom = left + comp_stats[:, cv2.CC_STAT_WIDTH], top + comp_stats[:, cv2.CC_STAT_HEIGHT]
    area = comp_stats[:, cv2.CC_STAT_AREA]
    candidate = (left > 0) & (top > 0) & (right < w) & (bottom < h)
    if max_area is not None:
        candidate &= area <= max_area
    candidate[0] = False
    enclosing = np.zeros(count, dtype=np.int32)
    if not candidate.any():
        empty = np.zeros(0, dtype=np.intp)
        return _Regions(comp, candidate, enclosing, area, empty, empty)
    # the largest and the smallest label among the candidate pixels' labelled 4-neighbours, reduced per region: one
    # plane alone touches the region when they agree (a candidate region is off the border: all 4 neighbours exist)
    pixels = np.flatnonzero(candidate[comp.ravel()])
    region = comp.ravel()[pixels]
    flat = labels.ravel()
    largest = np.zeros(count, dtype=np.int64)
    smallest = np.full(count, np.iinfo(np.int64).max, dtype=np.int64)
    for step in (-1, 1, -w, w):
        neighbour = flat[pixels + step].astype(np.int64)
        np.maximum.at(largest, region, neighbour)
        np.minimum.at(smallest, region, np.where(neighbour > 0, neighbour, np.iinfo(np.int64).max))
    enclosed = candidate & (largest > 0) & (largest == smallest)
    enclosing[enclosed] = largest[enclosed]
    return _Regions(comp, enclosed, enclosing, area, pixels, region)


def fill_enclosed(labels: np.ndarray, depth_valid: np.ndarray, small: int) -> np.ndarray:
    """Give each 4-connected region of unlabelled pixels that one plane alone encloses (every labelled
    4-neighbour of the region has that plane's label, and the region does not touch the image border)
    that plane's label, when the region is small (at most ``small`` pixels) or mostly invalid depth
    (sensor holes). Labelled pixels never change.

    Args:
        labels: (H, W) int32, 0 = unlabelled; depth_valid: (H, W) bool.
    Returns:
        (H, W) int32 labels.
    """
    regions = _enclosed_regions(labels)
    if regions is None:
        return labels
    area = regions.area
    invalid = np.bincount(regions.components[~depth_valid], minlength=len(area))
    fill = regions.enclosed & ((area <= small) | (2 * invalid >= area))
    if not fill.any():
        return labels
    lut = np.where(fill, regions.enclosing, 0).astype(np.int32)
    return np.where(labels == 0, lut[regions.components], labels)


def fill_enclosed_inliers(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, params: np.ndarray,
                          config: PlaneConfig, small: int) -> np.ndarray:
    """In each region of unlabelled pixels that one plane alone encloses (as :func:`fill_enclosed`) of at most
    ``small`` pixels, the pixels whose point is an inlier of that plane by distance alone (within ``config``'s
    ``inlier_sigmas * sigma(z) + inlier_floor_m``) take its label; the others (and pixels without depth) stay
    unlabelled. The specks a normal gate leaves inside a plane where the noise tilts the local normals (real
    sensors' noise is correlated over several pixels, so their normals scatter far more than the noise model's
    per-pixel sigma implies), while a small object standing on the plane, out of its noise, keeps its pixels.

    Args:
        labels: (H, W) int plane ids, 0 = none, 1..P indexing ``params``.
        depth: (H, W) float metres, 0 (or non-finite) = invalid.
        K: (3, 3) intrinsics in pixels.
        params: (P', 4) float camera-frame rows ``(n, d)`` with ``n . X = d`` (P' >= the largest id).
        config: the noise model and inlier threshold.
        small: the largest region (pixels) filled.
    Returns:
        (H, W) labels of ``labels``' dtype (a new array).
    Raises:
        InputError: shapes or values out of range.
    """
    params, top = check_rendered_labels(labels, depth, K, params)
    w = labels.shape[1]
    check_count("small", small)
    out = np.array(labels, copy=True)
    regions = _enclosed_regions(out, small) if top and small else None
    if regions is None:
        return out
    keep = regions.enclosed[regions.region]
    at, region = regions.pixels[keep], regions.region[keep]
    z = np.take(np.asarray(depth).ravel(), at).astype(np.float64)
    keep = np.greater(z, 0) & np.isfinite(z)
    at, z, region = at[keep], z[keep], region[keep]
    plane = regions.enclosing[region]
    v, u = np.divmod(at, w)
    c = plane_pixel_coefficients(params[:top], K)[plane]
    distance = np.abs((c[:, 0] * u + c[:, 1] * v + c[:, 2]) * z - c[:, 3])
    inlier = distance <= config.inlier_threshold(depth_sigma(z, config.noise_coeff))
    count = len(regions.area)
    share = np.bincount(region[inlier], minlength=count) / np.maximum(np.bincount(region, minlength=count), 1)
    inlier &= share[region] >= SPECK_INLIER_SHARE
    out.ravel()[at[inlier]] = plane[inlier]
    return out


def fill_holes_along_rays(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, params: np.ndarray,
                          supported: Callable[[np.ndarray, np.ndarray], np.ndarray], reach_px: float) -> np.ndarray:
    """Sensor holes rendered by ray casting: an unlabelled pixel without depth, at most ``reach_px`` pixels from
    its nearest pixel with depth, takes that pixel's plane when its ray meets the plane in front of the camera
    at a point the plane covers (``supported``). Pixels with depth never change. A hole is a surface the sensor
    missed, most likely the one it borders; the plane must also be there, so a hole beside a curved object,
    or beyond a plane's edge, stays unlabelled.

    Args:
        labels: (H, W) int plane ids, 0 = none, 1..P indexing ``params``.
        depth: (H, W) float metres, 0 (or non-finite) = invalid.
        K: (3, 3) intrinsics in pixels.
        params: (P', 4) float camera-frame rows ``(n, d)`` with ``n . X = d`` (P' >= the largest id).
        supported: ``(points (M, 3) float64 camera-frame metres, ids (M,) int) -> (M,) bool``: whether plane
            ``ids[i]`` covers ``points[i]``.
        reach_px: the largest distance (pixels) from a hole pixel to its nearest pixel with depth; 0 fills nothing.
    Returns:
        (H, W) labels of ``labels``' dtype (a new array).
    Raises:
        InputError: shapes or values out of range.
    """
    params, top = check_rendered_labels(labels, depth, K, params)
    if not np.isfinite(reach_px) or reach_px < 0:
        raise InputError(f"reach_px: expected a finite number >= 0, got {reach_px}")
    out = np.array(labels, copy=True)
    depth = np.asarray(depth)
    measured = np.isfinite(depth) & (depth > 0)
    hole = ~measured
    if not top or reach_px == 0 or not hole.any() or not measured.any():
        return out
    h, w = labels.shape
    # each hole pixel's nearest pixel with depth: the labels of the zero (measured) pixels, one per pixel
    distance, nearest = cv2.distanceTransformWithLabels(hole.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                        labelType=cv2.DIST_LABEL_PIXEL)
    at = np.flatnonzero(hole.ravel() & (out.ravel() == 0) & (distance.ravel() <= reach_px))
    label = nearest.ravel()[at]
    measured_at = np.flatnonzero(measured)
    source = measured_at[np.clip(label - 1, 0, len(measured_at) - 1)]  # OpenCV numbers them in raster order
    if not np.array_equal(nearest.ravel()[source], label):  # not so in this build: map every label
        lut = np.zeros(int(nearest.max()) + 1, dtype=np.intp)
        lut[nearest.ravel()[measured_at]] = measured_at
        source = lut[label]
    plane = out.ravel()[source].astype(np.int64)
    keep = plane > 0
    at, plane = at[keep], plane[keep]
    if len(at) == 0:
        return out
    v, u = np.divmod(at, w)
    c = plane_pixel_coefficients(params[:top], K)[plane]
    slope = c[:, 0] * u + c[:, 1] * v + c[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = c[:, 3] / slope
    ahead = np.isfinite(z) & (z > 0)
    at, plane, u, v, z = at[ahead], plane[ahead], u[ahead], v[ahead], z[ahead]
    k = np.asarray(K, dtype=np.float64)
    points = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], axis=1)
    covered = np.asarray(supported(points, plane), dtype=bool)
    out.ravel()[at[covered]] = plane[covered]
    return out
