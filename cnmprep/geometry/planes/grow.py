"""``grow``: cell-based region growing in the spirit of PEAC / CAPE.

The image is cut into square cells (``grow_cell_px`` at 640x480). Moment sums of every cell are taken at
once (vectorised); a cell's plane is its mean local normal through its centroid, and the cell is planar
when it is mostly valid and its points spread along that normal within the depth-dependent noise.
Regions grow from the smoothest planar cells (most coplanar neighbours): the region is the connected set
of free planar cells compatible with the region's plane (normal within ``grow_angle_deg``, centroid
within the inlier distance), refitted from the summed moments and grown again. Each region large enough
and not curved gives a candidate plane; the pixel-level decisions (region boundaries, cells not planar
as a whole), the merging of adjacent coplanar regions and the cleaning are made by
:func:`cnmprep.geometry.planes.segment.finalize`.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.config import PlaneConfig
from cnmprep.geometry.planes.curvature import is_curved
from cnmprep.geometry.planes.fitting import plane_from_moments
from cnmprep.geometry.planes.frame import Frame

GROW_ITERATIONS = 3


def cell_size(frame: Frame, config: PlaneConfig) -> int:
    """Cell side in pixels at this resolution (``grow_cell_px`` is given at 640x480)."""
    return max(3, round(config.grow_cell_px * frame.length_scale))


def cell_means(image: np.ndarray, size: int, hc: int, wc: int) -> np.ndarray:
    """(hc, wc) float32 means of a float32 image over ``size`` x ``size`` cells (the image cropped to
    ``hc * size`` x ``wc * size``; OpenCV's area resampling is the exact block mean at an integer factor)."""
    crop = np.ascontiguousarray(image[: hc * size, : wc * size])
    return cv2.resize(crop, (wc, hc), interpolation=cv2.INTER_AREA)


def cell_moments(frame: Frame, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-cell count (Hc, Wc), mean (Hc, Wc, 3), covariance (Hc, Wc, 3, 3) float64 of the valid-depth
    points of each ``size`` x ``size`` cell (the last partial row / column of cells is left out), and the
    normalised mean (Hc, Wc, 3) of their defined local normals (0 for cells without any).

    Cells of an even size of at least 6 pixels are sampled on every 2nd pixel (a quarter of the work; 9+
    points per cell still estimate its plane and spread), their counts scaled back to pixels. The
    covariance is the mean of products of the points centred on their cell's mean (two passes), so
    float32 keeps its precision (``E[ab] - E[a] E[b]`` would cancel; invalid pixels are the origin in
    ``frame.xyz`` and are masked out of the centred points).
    """
    h, w = frame.shape
    hc, wc = h // size, w // size
    if size % 2 == 0 and size >= 6:
        count, mean, cov, nrm = _cell_moments(frame.subsampled(2), size // 2, hc, wc)
        return count * 4, mean, cov, nrm
    return _cell_moments(frame, size, hc, wc)


def _cell_moments(frame: Frame, size: int, hc: int, wc: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`cell_moments` of ``hc`` x ``wc`` cells of ``size`` pixels of ``frame`` (counts in its pixels)."""
    hh, ww = hc * size, wc * size
    valid = frame.depth_valid[:hh, :ww]
    fill = cell_means(valid.astype(np.float32), size, hc, wc)
    count = np.rint(fill.astype(np.float64) * (size * size))
    safe = np.maximum(fill, np.float32(0.5 / (size * size)))
    mean = np.stack([cell_means(c, size, hc, wc) / safe for c in frame.xyz])
    centred = frame.xyz[:, :hh, :ww].reshape(3, hc, size, wc, size) - mean[:, :, None, :, None]
    centred *= valid.reshape(hc, size, wc, size)
    centred = centred.reshape(3, hh, ww)
    cov = np.empty((hc, wc, 3, 3), dtype=np.float64)
    for i in range(3):
        for j in range(i, 3):
            cov[:, :, i, j] = cov[:, :, j, i] = cell_means(centred[i] * centred[j], size, hc, wc) / safe
    nrm = np.stack([cell_means(c, size, hc, wc) for c in frame.nrm], axis=-1).astype(np.float64)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    return count, np.moveaxis(mean, 0, -1).astype(np.float64), cov, nrm


def find_candidates(frame: Frame, config: PlaneConfig, rng: np.random.Generator, stats: dict
                    ) -> tuple[np.ndarray, np.ndarray, int]:
    """Candidate planes of a frame by cell-based region growing (``rng`` is unused: the method is
    deterministic).

    Returns:
        ``(candidates (C, 4) float64 plane rows (nx, ny, nz, d), camera frame, metres, d < 0, largest
        first; coarse (Hc, Wc) int32 cell labels (1..C the candidate whose region holds the cell, 0 none);
        the cell size in pixels)``.
    """
    size = cell_size(frame, config)
    if frame.shape[0] < size or frame.shape[1] < size:
        return np.zeros((0, 4)), np.zeros((0, 0), dtype=np.int32), size
    count, mean, cov, normal = cell_moments(frame, size)
    hc, wc = count.shape
    num_cells = hc * wc
    count, mean, cov, normal = count.ravel(), mean.reshape(-1, 3), cov.reshape(-1, 3, 3), normal.reshape(-1, 3)
    fitted = (count >= max(3.0, config.grow_min_fill * size * size)) & np.any(normal != 0, axis=1)
    sigma_eff = (depth_sigma(mean[:, 2], config.noise_coeff) + config.inlier_floor_m / config.inlier_sigmas)
    # a cell's plane: its mean local normal through its centroid; planar when the points' spread along
    # that normal is within the noise (cells across edges fail on both counts)
    offset = np.einsum("ci,ci->c", normal, mean)
    variance = np.einsum("ci,cij,cj->c", normal, cov, normal)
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
    min_cells = max(2, int(config.min_area_px * frame.area_scale / (size * size) * 0.5))
    # a region is a connected set of planar cells, so it never outgrows the seed's 4-connected component
    # of planar cells: seeds in components under min_cells cannot give a candidate (skipping them changes
    # nothing else: no region can reach their cells either)
    _, planar_comp, comp_stats, _ = cv2.connectedComponentsWithStats(planar.reshape(hc, wc).view(np.uint8),
                                                                     connectivity=4)
    large = comp_stats[planar_comp.ravel(), cv2.CC_STAT_AREA] >= min_cells
    order = order[planar[order] & (smooth[order] >= 2) & large[order]]
    free = planar.copy()
    moments = np.concatenate([weight[:, None], first, second.reshape(-1, 9)], axis=1)  # (cells, 13)
    candidates: list[tuple[float, np.ndarray, np.ndarray]] = []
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
            total = region.astype(np.float64) @ moments
            n, d, _ = plane_from_moments(total[0], total[1:4], total[4:].reshape(3, 3))
        free[region] = False
        if region.sum() < min_cells:
            continue
        cells = np.flatnonzero(region)
        if is_curved(mean[cells], weight[cells], n, config, normal[cells]):
            curved += 1
            continue
        candidates.append((float(count[cells].sum()), np.array([*n, d]), cells))
        if len(candidates) >= 2 * config.max_planes:
            break
    stats["grow_cells_planar"] = int(planar.sum())
    stats["grow_seeds_tried"] = tried
    stats["grow_regions_curved"] = curved
    candidates.sort(key=lambda item: -item[0])
    coarse = np.zeros(num_cells, dtype=np.int32)
    for rank, (_, _, cells) in enumerate(candidates, start=1):
        coarse[cells] = rank
    planes = np.array([plane for _, plane, _ in candidates], dtype=np.float64).reshape(-1, 4)
    return planes, coarse.reshape(hc, wc), size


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
            index: list[slice | int] = [slice(None), slice(None)]
            index[axis] = 0 if shift == 1 else -1
            edge[tuple(index)] = False
            ok = (planar & nb_planar & edge & (np.einsum("hwi,hwi->hw", normal, nb_normal) >= cos_max)
                  & (np.abs(np.einsum("hwi,hwi->hw", normal, nb_mean) - offset) <= thresh))
            score += ok
    return score
