"""``grow``: cell-based region growing in the spirit of PEAC / CAPE.

The image is cut into square cells (``grow_cell_px`` at 640x480). Moment sums of every cell are taken at
once (vectorised); a cell's plane is its mean local normal through its centroid, and the cell is planar
when it is mostly valid and its points spread along that normal within the depth-dependent noise.
Regions grow from the smoothest planar cells (most coplanar neighbours): the region is the connected set
of free planar cells compatible with the region's plane (normal within ``grow_angle_deg``, centroid
within the inlier distance), refitted from the summed moments and grown again. Each region large enough
and not curved gives a candidate plane; the pixel-level decisions (region boundaries, cells not planar
as a whole), the merging of adjacent coplanar regions and the cleaning are made by
:func:`cnmprep.geometry.planes.cleaning.finalize`.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnmprep.geometry.planes.cleaning import is_curved
from cnmprep.geometry.planes.core import Frame, PlaneConfig, plane_from_moments

GROW_ITERATIONS = 3


def cell_size(frame: Frame, config: PlaneConfig) -> int:
    """Cell side in pixels at this resolution (``grow_cell_px`` is given at 640x480)."""
    return max(3, round(config.grow_cell_px * frame.length_scale))


def cell_sums(image: np.ndarray, size: int, hc: int, wc: int) -> np.ndarray:
    """(hc, wc) sums of ``image`` over ``size`` x ``size`` cells (rows first: contiguous reductions)."""
    rows = image[: hc * size, : wc * size].reshape(hc, size, wc * size).sum(axis=1)
    return rows.reshape(hc, wc, size).sum(axis=2)


def cell_moments(frame: Frame, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-cell count (Hc, Wc), mean (Hc, Wc, 3), covariance (Hc, Wc, 3, 3) float64 of the valid-depth
    points of each ``size`` x ``size`` cell (the last partial row / column of cells is left out), and the
    normalised mean (Hc, Wc, 3) of their defined local normals (0 for cells without any).

    Sums are taken in float64, so the second moments about the cell mean, ``E[ab] - E[a] E[b]``, keep
    their precision (invalid pixels are the origin in ``frame.xyz`` and add nothing).
    """
    h, w = frame.shape
    hc, wc = h // size, w // size
    count = cell_sums(frame.depth_valid.astype(np.float32), size, hc, wc).astype(np.float64)
    safe = np.maximum(count, 1)
    xyz = frame.xyz[:, : hc * size, : wc * size].astype(np.float64)
    mean = np.stack([cell_sums(c, size, hc, wc) for c in xyz]) / safe
    cov = np.empty((hc, wc, 3, 3), dtype=np.float64)
    for i in range(3):
        for j in range(i, 3):
            cov[:, :, i, j] = cov[:, :, j, i] = cell_sums(xyz[i] * xyz[j], size, hc, wc) / safe - mean[i] * mean[j]
    nrm = np.stack([cell_sums(c, size, hc, wc) for c in frame.nrm], axis=-1).astype(np.float64)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
    return count, np.moveaxis(mean, 0, -1), cov, nrm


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
    sigma_eff = (config.noise_coeff * mean[:, 2] ** 2 + config.inlier_floor_m / config.inlier_sigmas)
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
    order = order[planar[order] & (smooth[order] >= 2)]
    free = planar.copy()
    min_cells = max(2, int(config.min_area_px * frame.area_scale / (size * size) * 0.5))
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
            n, d, _ = plane_from_moments(weight[region].sum(), first[region].sum(axis=0),
                                         second[region].sum(axis=0))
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
            index = [slice(None), slice(None)]
            index[axis] = 0 if shift == 1 else -1
            edge[tuple(index)] = False
            ok = (planar & nb_planar & edge & (np.einsum("hwi,hwi->hw", normal, nb_normal) >= cos_max)
                  & (np.abs(np.einsum("hwi,hwi->hw", normal, nb_mean) - offset) <= thresh))
            score += ok
    return score
