"""``grow``: cell-based region growing in the spirit of PEAC / CAPE.

The image is cut into square cells (``grow_cell_px`` at 640x480). Every cell gets a plane fit from its
moment sums (all cells at once); a cell is planar when it is mostly valid and its fit RMS is below the
depth-dependent noise threshold. Regions grow from the smoothest planar cells: the region is the
connected set of free planar cells compatible with the region's plane (normal within
``grow_angle_deg``, centroid within the inlier distance), refitted from the summed moments and grown
again. Each region large enough and not curved gives a candidate plane; the pixel-level decisions
(region boundaries, cells not planar as a whole) are made by
:func:`cnmprep.geometry.planes.cleaning.finalize`.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnmprep.geometry.planes.cleaning import is_curved
from cnmprep.geometry.planes.core import Frame, PlaneConfig, plane_from_moments, planes_from_moments

GROW_ITERATIONS = 3


def cell_size(frame: Frame, config: PlaneConfig) -> int:
    """Cell side in pixels at this resolution (``grow_cell_px`` is given at 640x480)."""
    return max(3, round(config.grow_cell_px * frame.length_scale))


def cell_moments(frame: Frame, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-cell count (Hc, Wc), mean (Hc, Wc, 3) and covariance (Hc, Wc, 3, 3) float64 of the usable
    points of each ``size`` x ``size`` cell (the last partial row / column of cells is left out).

    The covariance is accumulated on points centred on their cell mean, so float32 sums stay accurate.
    """
    h, w = frame.shape
    hc, wc = h // size, w // size
    usable = frame.usable[: hc * size, : wc * size].reshape(hc, size, wc, size)
    points = frame.points[: hc * size, : wc * size].reshape(hc, size, wc, size, 3)
    count = usable.sum(axis=(1, 3), dtype=np.float32)
    masked = np.where(usable[..., None], points, np.float32(0))
    mean = masked.sum(axis=(1, 3)) / np.maximum(count, 1)[..., None]
    centred = masked - mean[:, None, :, None, :]
    centred *= usable[..., None]
    cov = np.empty((hc, wc, 3, 3), dtype=np.float64)
    for i in range(3):
        for j in range(i, 3):
            cov[:, :, i, j] = cov[:, :, j, i] = (centred[..., i] * centred[..., j]).sum(axis=(1, 3))
    cov /= np.maximum(count, 1)[..., None, None]
    return count.astype(np.float64), mean.astype(np.float64), cov


def find_candidates(frame: Frame, config: PlaneConfig, rng: np.random.Generator, stats: dict) -> np.ndarray:
    """Candidate planes of a frame by cell-based region growing (``rng`` is unused: the method is
    deterministic).

    Returns:
        (C, 4) float64 plane rows ``(nx, ny, nz, d)``, camera frame, metres, ``d < 0``, largest first.
    """
    size = cell_size(frame, config)
    count, mean, cov = cell_moments(frame, size)
    hc, wc = count.shape
    num_cells = hc * wc
    count, mean, cov = count.ravel(), mean.reshape(-1, 3), cov.reshape(-1, 3, 3)
    fitted = count >= max(3.0, config.grow_min_fill * size * size)
    sigma_eff = (config.noise_coeff * mean[:, 2] ** 2 + config.inlier_floor_m / config.inlier_sigmas)
    # per-cell plane: moments of a single cell give its own normal and the variance along it
    normal, offset, variance = planes_from_moments(np.where(fitted, 1.0, 0.0), mean, cov + mean[:, :, None] *
                                                   mean[:, None, :])
    planar = fitted & (variance <= (config.grow_cell_sigmas * sigma_eff) ** 2)
    cell_thresh = config.inlier_sigmas * sigma_eff
    cos_grow = np.cos(np.deg2rad(config.grow_angle_deg))
    # region moments are sums of cell moments weighted by count / sigma_eff^2
    weight = np.where(planar, count / np.maximum(sigma_eff, 1e-6) ** 2, 0.0)
    first = weight[:, None] * mean
    second = weight[:, None, None] * (cov + mean[:, :, None] * mean[:, None, :])
    smooth = smoothness(normal.reshape(hc, wc, 3), mean.reshape(hc, wc, 3), planar.reshape(hc, wc),
                        cell_thresh.reshape(hc, wc), cos_grow).ravel()
    order = np.lexsort((variance / np.maximum(sigma_eff, 1e-6) ** 2, -smooth))
    order = order[planar[order] & (smooth[order] >= 2)]
    free = planar.copy()
    min_cells = max(2, int(config.min_area_px * frame.area_scale / (size * size) * 0.5))
    candidates: list[tuple[float, np.ndarray]] = []
    curved = tried = 0
    for seed in order:
        if not free[seed]:
            continue
        tried += 1
        n, d = normal[seed], offset[seed]
        region = np.zeros(num_cells, dtype=bool)
        region[seed] = True
        for _ in range(GROW_ITERATIONS):
            compatible = free & (normal @ n >= cos_grow) & (np.abs(mean @ n - d) <= cell_thresh)
            compatible[seed] = True
            _, comp = cv2.connectedComponents(compatible.reshape(hc, wc).view(np.uint8), connectivity=4)
            comp = comp.ravel()
            grown = comp == comp[seed]
            if np.array_equal(grown, region):
                break
            region = grown
            n, d, _ = plane_from_moments(weight[region].sum(), first[region].sum(axis=0),
                                         second[region].sum(axis=0))
        free[region] = False
        if region.sum() < min_cells:
            continue
        cells = np.flatnonzero(region)
        if is_curved(mean[cells], weight[cells], n, config):
            curved += 1
            continue
        candidates.append((float(count[cells].sum()), np.array([*n, d])))
        if len(candidates) >= 2 * config.max_planes:
            break
    stats["grow_cells_planar"] = int(planar.sum())
    stats["grow_seeds_tried"] = tried
    stats["grow_regions_curved"] = curved
    candidates.sort(key=lambda item: -item[0])
    return np.array([plane for _, plane in candidates], dtype=np.float64).reshape(-1, 4)


def smoothness(normal: np.ndarray, mean: np.ndarray, planar: np.ndarray, thresh: np.ndarray,
               cos_max: float) -> np.ndarray:
    """(Hc, Wc) int: how many of a planar cell's 4 neighbours are planar and coplanar with it (normal
    within the angle, centroid within the cell's inlier distance of its plane)."""
    score = np.zeros(planar.shape, dtype=np.int32)
    offset = np.einsum("hwi,hwi->hw", normal, mean)
    for axis in (0, 1):
        for shift in (1, -1):
            nb_normal = np.roll(normal, shift, axis=axis)
            nb_mean = np.roll(mean, shift, axis=axis)
            nb_planar = np.roll(planar, shift, axis=axis)
            edge = np.ones(planar.shape, dtype=bool)
            index = [slice(None), slice(None)]
            index[axis] = 0 if shift == 1 else -1
            edge[tuple(index)] = False
            ok = (planar & nb_planar & edge & (np.einsum("hwi,hwi->hw", normal, nb_normal) >= cos_max)
                  & (np.abs(np.einsum("hwi,hwi->hw", normal, nb_mean) - offset) <= thresh))
            score += ok
    return score
