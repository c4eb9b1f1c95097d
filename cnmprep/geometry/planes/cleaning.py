"""From candidate planes to the final segmentation: per-pixel assignment, connected components, merging
of adjacent coplanar pieces under an angle guard, rejection of curved regions, hole filling, PlaneRCNN's
per-frame cleaning and the final least-squares fit, on a labelling grid of about ``LABEL_PIXELS`` pixels (every
4th pixel at 640x480); then full-resolution labels decided pixel by pixel at region boundaries, numbered by
decreasing area.

All in the camera frame, metres; plane rows ``(nx, ny, nz, d)`` with ``n . X = d`` and ``d < 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cnmprep.errors import check_array
from cnmprep.geometry.planes.core import (
    MAX_MERGE_ANGLE_DEG,
    REFERENCE_PIXELS,
    Frame,
    PlaneConfig,
    label_bounding_boxes,
    label_moments,
    plane_from_moments,
    planes_from_moments,
    split_components,
)

CURVATURE_SAMPLE = 1000  # points per region used by the quadric test (plenty for its significance)
LABEL_PIXELS = 19200  # labelling runs on a sub-grid of about this many pixels (every 4th pixel at 640x480);
# full-resolution pixels are decided at region boundaries, and the curvature test samples a plane's inliers on
# a grid twice as dense as the labels (see label_step); plane fits, merging and residuals use every pixel of it
MIXED_CHUNK = 65536


class UnionFind:
    """Disjoint sets over 0..n-1 (path halving)."""

    def __init__(self, n: int) -> None:
        self.parent = np.arange(n)

    def find(self, i: int) -> int:
        parent = self.parent
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return int(i)


def adjacent_pairs(labels: np.ndarray, num_labels: int, reach: int) -> np.ndarray:
    """(E, 2) int64 pairs ``a < b`` of labels (> 0) that come within ``reach`` pixels of each other
    horizontally or vertically in an (H, W) label image."""
    codes = []
    base = num_labels + 1
    for offset in range(1, reach + 1):
        for a, b in ((labels[:, :-offset], labels[:, offset:]), (labels[:-offset, :], labels[offset:, :])):
            touch = (a != b) & (a > 0) & (b > 0)
            lo = np.minimum(a[touch], b[touch]).astype(np.int64)
            hi = np.maximum(a[touch], b[touch]).astype(np.int64)
            codes.append(lo * base + hi)
    if not codes:
        return np.zeros((0, 2), dtype=np.int64)
    unique = np.unique(np.concatenate(codes))
    return np.stack([unique // base, unique % base], axis=1)


def is_curved(points: np.ndarray, weights: np.ndarray, normal: np.ndarray, config: PlaneConfig,
              local_normals: np.ndarray | None = None) -> bool:
    """True when the region is a curved surface rather than a plane, by either of two tests.

    Normals: when ``local_normals`` are given, their in-plane components are regressed on the in-plane
    position (:func:`normal_gradient`); curved when the curvature they imply exceeds
    ``normal_max_curvature`` and they turn by an RMS of more than ``curvature_min_turn_deg`` over the region.

    Points: fits ``r = a u^2 + b uv + c v^2 + e u + f v + g`` by weighted least squares to the signed
    point-to-plane distances ``r`` over in-plane coordinates ``(u, v)`` (metres). Curved when the
    largest principal curvature ``max |eig([[2a, b], [b, 2c]])|`` exceeds ``max_curvature`` (1/m), the
    Wald statistic of ``(a, b, c)`` exceeds ``curvature_wald`` and the bending they describe, RMS over
    the region in units of the noise ``sigma_eff`` (less its expected value on pure noise), exceeds
    ``curvature_min_bending``.

    Args:
        points: (N, 3) float camera-frame metres; weights: (N,) inverse noise variances; normal: (3,) unit
            plane normal; local_normals: optional (N, 3) unit local normals of the points.
    """
    if len(points) < 12:
        return False
    if len(points) > CURVATURE_SAMPLE:
        stride = -(-len(points) // CURVATURE_SAMPLE)
        points, weights = points[::stride], weights[::stride]
        local_normals = None if local_normals is None else local_normals[::stride]
    pts = np.asarray(points, dtype=np.float64)
    num = len(pts)
    e1, e2 = plane_basis(normal)
    uvr = (pts - pts.mean(axis=0)) @ np.stack([e1, e2, np.asarray(normal, dtype=np.float64)], axis=1)
    u, v = uvr[:, 0], uvr[:, 1]
    sqrt_w = np.sqrt(weights)
    design = np.empty((num, 6))
    np.multiply(u, u, out=design[:, 0])
    np.multiply(u, v, out=design[:, 1])
    np.multiply(v, v, out=design[:, 2])
    design[:, 3:5] = uvr[:, :2]
    design[:, 5] = 1.0
    design *= sqrt_w[:, None]
    target = uvr[:, 2] * sqrt_w
    normal_matrix = design.T @ design
    try:
        inverse = np.linalg.inv(normal_matrix)
    except np.linalg.LinAlgError:
        return False
    beta = inverse @ (design.T @ target)
    resid = target - design @ beta
    s2 = float(resid @ resid) / max(num - 6, 1)
    quad = beta[:3]
    try:
        wald = float(quad @ np.linalg.solve(s2 * inverse[:3, :3], quad))
    except np.linalg.LinAlgError:
        return False
    curvature = largest_abs_eigenvalue_2x2(2 * quad[0], quad[1], 2 * quad[2])
    # the bending the quadric explains, RMS in units of the noise (design rows carry 1 / sigma_eff),
    # less what fitting 3 terms to pure noise explains on average (3 s^2 / N)
    bending = design[:, :3] @ quad
    explained = float(bending.var()) - 3 * s2 / num
    bending_rms = float(np.sqrt(max(explained, 0.0)))
    normal_turn, normal_curvature = 0.0, 0.0
    if local_normals is not None:
        in_plane = np.asarray(local_normals, dtype=np.float64) @ np.stack([e1, e2], axis=1)
        normal_curvature, normal_turn = normal_gradient(u, v, in_plane[:, 0], in_plane[:, 1])
    if normal_curvature > config.normal_max_curvature and normal_turn > np.deg2rad(config.curvature_min_turn_deg):
        return True
    return (curvature > config.max_curvature and wald > config.curvature_wald
            and bending_rms > config.curvature_min_bending)


def largest_abs_eigenvalue_2x2(a: float, b: float, c: float) -> float:
    """``max |eig([[a, b], [b, c]])|`` of a symmetric 2 x 2 matrix (closed form)."""
    mid = 0.5 * (a + c)
    radius = float(np.hypot(0.5 * (a - c), b))
    return abs(float(mid)) + radius


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) float64 completing the unit ``normal`` (3,) to a right-handed orthonormal
    basis ``(e1, e2, normal)`` (written out: ``np.cross`` costs more than the rest of a small fit)."""
    nx, ny, nz = (float(c) for c in normal)
    ax, ay, az = abs(nx), abs(ny), abs(nz)
    if ax <= ay and ax <= az:  # e1 = normal x (the axis the normal is least aligned with)
        e1 = np.array([0.0, nz, -ny])
    elif ay <= az:
        e1 = np.array([-nz, 0.0, nx])
    else:
        e1 = np.array([ny, -nx, 0.0])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([ny * e1[2] - nz * e1[1], nz * e1[0] - nx * e1[2], nx * e1[1] - ny * e1[0]])
    return e1, e2


def normal_gradient(u: np.ndarray, v: np.ndarray, nu: np.ndarray, nv: np.ndarray) -> tuple[float, float]:
    """How the local normals turn across a region: least-squares fit of their in-plane components
    ``(nu, nv) = A (u, v) + c`` over in-plane coordinates (metres), all (N,) float64. Returns ``(largest
    |eigenvalue| of the symmetric part of A (1/m, the curvature the normals imply), RMS of the fitted turn
    A (u, v) over the region (radians))``.

    Solved on the centred coordinates (the intercept decouples): with ``X = [u - mean, v - mean]``,
    ``A^T = (X^T X)^-1 X^T [nu, nv]`` and the RMS turn is ``sqrt(trace(A X^T X A^T) / N)``.
    """
    coords = np.stack([u - u.mean(), v - v.mean()], axis=1)
    gram = coords.T @ coords
    cross = coords.T @ np.stack([nu, nv], axis=1)
    try:
        coef = np.linalg.solve(gram, cross)  # (2, 2) = A^T
    except np.linalg.LinAlgError:
        return 0.0, 0.0
    curvature = largest_abs_eigenvalue_2x2(coef[0, 0], 0.5 * (coef[0, 1] + coef[1, 0]), coef[1, 1])
    turn_sq = float(np.trace(coef.T @ gram @ coef)) / len(u)
    return curvature, float(np.sqrt(max(turn_sq, 0.0)))


def nearest_plane(points: np.ndarray, normals: np.ndarray, thresh: np.ndarray, planes: np.ndarray,
                  cos_max_angle: float) -> np.ndarray:
    """Label each point with the plane it is an inlier of, the nearest in units of its threshold.

    Args:
        points: (3, N) float32 metres; normals: (3, N) float32; thresh: (N,) float32 metres (0 = never).
        planes: (P, 4) plane rows; cos_max_angle: cosine of the largest normal angle of an inlier.
    Returns:
        (N,) int32, 0 = inlier of no plane, else 1 + index into ``planes``.
    """
    n = planes[:, :3].astype(np.float32)
    d = planes[:, 3].astype(np.float32)
    chosen = np.zeros(points.shape[1], dtype=np.int32)
    for start in range(0, points.shape[1], MIXED_CHUNK):
        stop = start + MIXED_CHUNK
        dist = n @ points[:, start:stop]
        dist -= d[:, None]
        np.abs(dist, out=dist)
        with np.errstate(divide="ignore", invalid="ignore"):
            dist /= thresh[start:stop]
        np.putmask(dist, (n @ normals[:, start:stop]) < cos_max_angle, np.inf)
        best = dist.min(axis=0)
        part = chosen[start:stop]
        for plane in range(len(planes) - 1, -1, -1):
            np.putmask(part, dist[plane] == best, plane + 1)
        part[~(best <= 1.0)] = 0
    return chosen


def assign_pixels(frame: Frame, planes: np.ndarray, coarse: np.ndarray, step: int, cos_max_angle: float,
                  spacing: int = 1) -> np.ndarray:
    """Per-pixel labels from candidate planes, guided by a coarse labelling.

    A pixel is an inlier of a plane when its point-to-plane distance is within its threshold and its
    normal within the angle; it takes the inlier plane nearest in units of its threshold. Pixels whose
    3 x 3 coarse neighbourhood holds a single plane are tested against that plane only, pixels whose
    neighbourhood holds no plane stay 0, the others (region boundaries, unknown) against all planes.

    Args:
        frame: prepared inputs; planes: (C, 4) plane rows.
        coarse: (Hc, Wc) int32 coarse labels, cell (i, j) covering pixels [i*step, (i+1)*step) x
            [j*step, (j+1)*step): 1..C = that candidate, 0 = no plane, -1 = unknown.
        step: coarse cell size in full-resolution pixels; cos_max_angle: cosine of the normal angle.
        spacing: pixel (r, c) of ``frame`` is full-resolution pixel (r * spacing, c * spacing).
    Returns:
        (H, W) int32 labels, 0 = no plane, else 1 + index into ``planes``.
    """
    h, w = frame.shape
    if len(planes) == 0:
        return np.zeros((h, w), dtype=np.int32)
    gh, gw = -(-h * spacing // step), -(-w * spacing // step)
    padded = np.full((gh, gw), -1, dtype=np.int32)
    padded[: coarse.shape[0], : coarse.shape[1]] = coarse[:gh, :gw]
    kernel = np.ones((3, 3), np.uint8)
    as_float = padded.astype(np.float32)
    lo = cv2.erode(as_float, kernel, borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(as_float, kernel, borderType=cv2.BORDER_REPLICATE)
    uniform = np.where(lo == hi, padded, -1)
    rows = np.minimum(np.arange(h) * spacing // step, gh - 1)
    cols = np.minimum(np.arange(w) * spacing // step, gw - 1)
    fine = uniform[rows[:, None], cols[None, :]].ravel()
    usable = frame.usable.ravel()
    xyz = frame.xyz.reshape(3, -1)
    nrm = frame.nrm.reshape(3, -1)
    thresh = frame.thresh.ravel()
    # pixels with a single candidate: elementwise over the image with that plane's parameters
    table = np.concatenate([np.zeros((1, 4), np.float32), planes.astype(np.float32)]).T.copy()
    which = np.maximum(fine, 0)
    nx, ny, nz, offset = (column[which] for column in table)
    dist = xyz[0] * nx
    dist += xyz[1] * ny
    dist += xyz[2] * nz
    dist -= offset
    agree = nrm[0] * nx
    agree += nrm[1] * ny
    agree += nrm[2] * nz
    inlier = (np.abs(dist) <= thresh) & (agree >= cos_max_angle) & (fine > 0) & usable
    labels = np.where(inlier, which, 0).astype(np.int32)
    mixed = np.flatnonzero((fine < 0) & usable)
    if len(mixed):
        labels[mixed] = nearest_plane(xyz[:, mixed], nrm[:, mixed], thresh[mixed], planes, cos_max_angle)
    return labels.reshape(h, w)


def label_step(frame: Frame) -> tuple[int, int]:
    """``(labelling step, curvature-sample step)`` in full-resolution pixels for this frame: the largest
    step keeping at least :data:`LABEL_PIXELS` labelling pixels (4 at 640x480, 2 at 320x240, 1 at
    160x120), and half of it (at least 1)."""
    step = max(1, int(np.sqrt(frame.usable.size / LABEL_PIXELS)))
    return step, max(1, step // 2)


@dataclass
class FitSample:
    """Every pixel of the labelling grid (internal): points (3, N) float64 and weights (N,) float64
    (1 / sigma_eff^2, sigma_eff = threshold / inlier_sigmas)."""

    points: np.ndarray
    weights: np.ndarray

    @classmethod
    def of(cls, frame: Frame, config: PlaneConfig) -> FitSample:
        sigma_eff = np.maximum(frame.thresh.astype(np.float64).ravel() / config.inlier_sigmas, 1e-6)
        return cls(points=frame.xyz.reshape(3, -1).astype(np.float64), weights=1.0 / sigma_eff ** 2)


@dataclass
class Pieces:
    """Labelled pieces with their fit statistics (internal): ``labels`` (H, W) int32 1..M, and per piece
    ``count``, ``wsum`` (M,), ``first`` (M, 3), ``second`` (M, 3, 3) weighted moment sums over the fit
    sample, ``boxes`` (M, 4) (row0, row1, col0, col1)."""

    labels: np.ndarray
    count: np.ndarray
    wsum: np.ndarray
    first: np.ndarray
    second: np.ndarray
    boxes: np.ndarray

    @property
    def num(self) -> int:
        return len(self.count)

    @classmethod
    def of(cls, labels: np.ndarray, boxes: np.ndarray, sample: FitSample) -> Pieces:
        sub = labels.ravel()
        index = np.flatnonzero(sub)
        count, wsum, first, second = label_moments(sub[index], sample.points[:, index], sample.weights[index],
                                                   len(boxes))
        return cls(labels=labels, count=count, wsum=wsum, first=first, second=second, boxes=boxes)


def merge_coplanar(pieces: Pieces, frame: Frame, config: PlaneConfig) -> tuple[Pieces, int]:
    """Merge adjacent pieces of one plane (greedy, best merged fit first).

    Two groups merge when their normals are within ``merge_angle_deg`` (never 60 deg or more) and the
    RMS distance of their union to its fitted plane, in units of the noise model, stays within
    ``merge_rms_sigmas`` (or 1.25x the worse separate fit). Returns the merged pieces and the number of
    merges.
    """
    num = pieces.num
    if num < 2:
        return pieces, 0
    # adjacency on the labelling grid: pieces closer than ~3 px at 640x480 touch
    pairs = adjacent_pairs(pieces.labels, num, reach=max(1, round(3 * frame.length_scale)))
    if len(pairs) == 0:
        return pieces, 0
    count, wsum, first, second = pieces.count, pieces.wsum, pieces.first, pieces.second
    normals, _, mse = planes_from_moments(wsum, first, second)
    rms = np.where(count > 0, np.sqrt(np.where(count > 0, mse, 0) * wsum / np.maximum(count, 1)), np.inf)
    a, b = pairs[:, 0] - 1, pairs[:, 1] - 1
    _, _, merged_mse = planes_from_moments(wsum[a] + wsum[b], first[a] + first[b], second[a] + second[b])
    order = np.argsort(merged_mse * (wsum[a] + wsum[b]) / np.maximum(count[a] + count[b], 1), kind="stable")
    cos_merge = np.cos(np.deg2rad(min(config.merge_angle_deg, MAX_MERGE_ANGLE_DEG)))
    groups = UnionFind(num)
    g_count, g_wsum, g_first, g_second = count.copy(), wsum.copy(), first.copy(), second.copy()
    g_normal, g_rms, g_boxes = normals.copy(), rms.copy(), pieces.boxes.copy()
    merges = 0
    for ia, ib in pairs[order] - 1:
        ga, gb = groups.find(ia), groups.find(ib)
        if ga == gb or g_count[ga] < 3 or g_count[gb] < 3 or g_normal[ga] @ g_normal[gb] < cos_merge:
            continue
        w = g_wsum[ga] + g_wsum[gb]
        f = g_first[ga] + g_first[gb]
        s = g_second[ga] + g_second[gb]
        c = g_count[ga] + g_count[gb]
        n, _, m = plane_from_moments(w, f, s)
        merged_rms = np.sqrt(m * w / c)
        if merged_rms > max(config.merge_rms_sigmas, 1.25 * max(g_rms[ga], g_rms[gb])):
            continue
        groups.parent[gb] = ga
        g_count[ga], g_wsum[ga], g_first[ga], g_second[ga] = c, w, f, s
        g_normal[ga], g_rms[ga] = n, merged_rms
        g_boxes[ga] = [min(g_boxes[ga, 0], g_boxes[gb, 0]), max(g_boxes[ga, 1], g_boxes[gb, 1]),
                       min(g_boxes[ga, 2], g_boxes[gb, 2]), max(g_boxes[ga, 3], g_boxes[gb, 3])]
        merges += 1
    if merges == 0:
        return pieces, 0
    roots = np.array([groups.find(i) for i in range(num)])
    kept, new_ids = np.unique(roots, return_inverse=True)
    lut = np.concatenate([[0], new_ids + 1]).astype(np.int32)
    merged = Pieces(labels=lut[pieces.labels], count=g_count[kept], wsum=g_wsum[kept], first=g_first[kept],
                    second=g_second[kept], boxes=g_boxes[kept])
    return merged, merges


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
    unlabelled = labels == 0
    count, comp, comp_stats, _ = cv2.connectedComponentsWithStats(unlabelled.view(np.uint8), connectivity=4)
    if count <= 1:
        return labels
    h, w = labels.shape
    base = int(labels.max()) + 1
    codes = []
    for a_comp, b_lab in ((comp[:, :-1], labels[:, 1:]), (comp[:, 1:], labels[:, :-1]),
                          (comp[:-1, :], labels[1:, :]), (comp[1:, :], labels[:-1, :])):
        touch = (a_comp > 0) & (b_lab > 0)
        codes.append(a_comp[touch].astype(np.int64) * base + b_lab[touch])
    touching = np.bincount(np.concatenate(codes), minlength=count * base).reshape(count, base) > 0
    neighbours = touching.sum(axis=1)
    enclosing = np.argmax(touching, axis=1).astype(np.int32)
    left, top = comp_stats[:, cv2.CC_STAT_LEFT], comp_stats[:, cv2.CC_STAT_TOP]
    right, bottom = left + comp_stats[:, cv2.CC_STAT_WIDTH], top + comp_stats[:, cv2.CC_STAT_HEIGHT]
    inside = (left > 0) & (top > 0) & (right < w) & (bottom < h)
    area = comp_stats[:, cv2.CC_STAT_AREA]
    invalid = np.bincount(comp[~depth_valid], minlength=count)
    fill = (neighbours == 1) & inside & ((area <= small) | (2 * invalid >= area))
    fill[0] = False
    if not fill.any():
        return labels
    lut = np.where(fill, enclosing, 0).astype(np.int32)
    return np.where(unlabelled, lut[comp], labels)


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


def refine_boundaries(frame: Frame, low_labels: np.ndarray, params: np.ndarray, cos_max_angle: float,
                      step: int) -> np.ndarray:
    """Full-resolution labels from labels on every ``step``-th pixel.

    A pixel whose 3 x 3 neighbourhood on the coarse grid holds one label takes it. Any other pixel with
    valid depth and normal takes the nearer (in units of its threshold) of the two plane labels of that
    neighbourhood (smallest and largest) it is an inlier of (distance and ``cos_max_angle``), else 0;
    unusable boundary pixels keep the coarse label.

    Args:
        frame: full-resolution inputs; low_labels: (ceil(H/step), ceil(W/step)) int labels 0..P;
        params: (P, 4) plane rows, P <= ``MAX_PLANES_LIMIT``.
    Returns:
        (H, W) uint8 labels.
    """
    h, w = frame.shape
    hl, wl = low_labels.shape
    low = low_labels.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(low, kernel, borderType=cv2.BORDER_REPLICATE)
    lo_nonzero = cv2.erode(np.where(low > 0, low, np.uint8(255)), kernel, borderType=cv2.BORDER_REPLICATE)
    mixed = (cv2.erode(low, kernel, borderType=cv2.BORDER_REPLICATE) != hi).view(np.uint8)

    def up(image: np.ndarray) -> np.ndarray:  # nearest-neighbour x step (OpenCV: floor(x / step))
        return cv2.resize(image, (wl * step, hl * step), interpolation=cv2.INTER_NEAREST)[:h, :w]

    labels = np.ascontiguousarray(up(low))
    boundary = np.flatnonzero(up(mixed).view(bool).ravel() & frame.usable.ravel())
    if len(boundary) == 0 or len(params) == 0:
        return labels
    low_index = (boundary // w) // step * wl + (boundary % w) // step
    xyz = frame.xyz.reshape(3, -1)[:, boundary]
    nrm = frame.nrm.reshape(3, -1)[:, boundary]
    thresh = frame.thresh.ravel()[boundary]
    table = np.concatenate([np.zeros((1, 4), np.float32), params.astype(np.float32)]).T.copy()
    best_cost = np.full(len(boundary), np.inf, dtype=np.float32)
    best = np.zeros(len(boundary), dtype=np.uint8)
    for option in (hi.ravel()[low_index], lo_nonzero.ravel()[low_index]):
        option = np.where(option <= len(params), option, 0).astype(np.intp)
        nx, ny, nz, offset = (column[option] for column in table)
        cost = np.abs(xyz[0] * nx + xyz[1] * ny + xyz[2] * nz - offset) / thresh
        agree = nrm[0] * nx + nrm[1] * ny + nrm[2] * nz
        ok = (option > 0) & (agree >= cos_max_angle) & (cost <= 1.0) & (cost < best_cost)
        best_cost = np.where(ok, cost, best_cost)
        best = np.where(ok, option, best).astype(np.uint8)
    labels.ravel()[boundary] = best
    return labels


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
    diagonal = np.hypot(boxes[:, 1] - boxes[:, 0], boxes[:, 3] - boxes[:, 2])
    keep = ((area >= config.min_area_px * frame.area_scale)
            & (valid_area >= config.min_valid_fraction * np.maximum(area, 1))
            & (area >= config.min_width_px * frame.length_scale * np.maximum(diagonal, 1e-9))
            & (pieces.count >= 3))
    normals, offsets, _ = planes_from_moments(pieces.wsum, pieces.first, pieces.second)
    stats["num_cleaned"] = int(num - keep.sum())
    curved = 0
    for label in np.flatnonzero(keep) + 1:
        points, weights, local_normals = curvature_sample(dense, factor, pieces.labels, label, boxes[label - 1],
                                                          normals[label - 1], offsets[label - 1], config)
        if is_curved(points, weights, normals[label - 1], config, local_normals):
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


def curvature_sample(dense: Frame, factor: int, labels: np.ndarray, label: int, box: np.ndarray,
                     normal: np.ndarray, offset: float, config: PlaneConfig
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points for :func:`is_curved` of one piece: the pixels of the ``dense`` grid (``factor`` times
    denser than the labelling grid) under the piece's labelling-grid pixels, evenly strided to at most
    ``CURVATURE_SAMPLE``, that are inliers of its plane. Denser than the labelling grid, so that
    the small pieces of a curved surface keep the points the test's significance needs.

    Args:
        dense: the dense grid; labels: (Hl, Wl) int labels on the labelling grid; box: the piece's
            (row0, row1, col0, col1) on that grid; normal (3,), offset: its plane.
    Returns:
        ``points (N, 3) float64 metres, weights (N,) float64 inverse noise variances, local normals
        (N, 3) float64``.
    """
    r0, r1, c0, c1 = (int(b) for b in box)
    crop = (labels[r0:r1, c0:c1] == label).view(np.uint8)
    mask = cv2.resize(crop, ((c1 - c0) * factor, (r1 - r0) * factor), interpolation=cv2.INTER_NEAREST)
    hd, wd = dense.shape
    rows, cols = np.nonzero(mask[: max(0, hd - r0 * factor), : max(0, wd - c0 * factor)])
    index = (rows + r0 * factor) * wd + (cols + c0 * factor)
    index = index[:: max(1, -(-len(index) // CURVATURE_SAMPLE))]  # evenly strided, then the inliers
    xyz, thresh = dense.xyz.reshape(3, -1)[:, index], dense.thresh.ravel()[index]
    inlier = np.abs(normal.astype(np.float32) @ xyz - np.float32(offset)) <= thresh
    sigma_eff = np.maximum(thresh[inlier].astype(np.float64) / config.inlier_sigmas, 1e-6)
    return (xyz[:, inlier].T.astype(np.float64), 1.0 / sigma_eff ** 2,
            dense.nrm.reshape(3, -1)[:, index[inlier]].T.astype(np.float64))


def clean_labels(labels: np.ndarray, depth_valid: np.ndarray, config: PlaneConfig | None = None) -> np.ndarray:
    """PlaneRCNN's per-frame cleaning applied to any label image (e.g. ground truth, to evaluate on the
    planes a segmenter is allowed to return): labels with fewer than ``min_area_px`` pixels, under
    ``min_valid_fraction`` valid depth, or area / bounding-box diagonal under ``min_width_px`` (all
    scaled from 640x480) become 0; the others keep their ids.

    Args:
        labels: (H, W) int label image, 0 = not planar; depth_valid: (H, W) bool.
    Returns:
        (H, W) int32 labels.
    """
    check_array("labels", labels, ndim=2, dtype_kind="iu")
    check_array("depth_valid", depth_valid, shape=tuple(labels.shape), dtype_kind="b")
    config = config or PlaneConfig()
    h, w = labels.shape
    area_scale = h * w / REFERENCE_PIXELS
    ids, inverse = np.unique(np.asarray(labels), return_inverse=True)
    inverse = inverse.reshape(h, w).astype(np.int32)
    num = len(ids) - 1 if ids[0] == 0 else len(ids)
    if ids[0] != 0:
        inverse += 1
    area = np.bincount(inverse.ravel(), minlength=num + 1)[1:]
    valid_area = np.bincount(inverse[depth_valid], minlength=num + 1)[1:]
    boxes = label_bounding_boxes(inverse, num)[1:]
    diagonal = np.hypot(boxes[:, 1] - boxes[:, 0], boxes[:, 3] - boxes[:, 2])
    keep = ((area >= config.min_area_px * area_scale)
            & (valid_area >= config.min_valid_fraction * np.maximum(area, 1))
            & (area >= config.min_width_px * np.sqrt(area_scale) * np.maximum(diagonal, 1e-9)))
    kept_ids = ids[ids != 0] if ids[0] == 0 else ids
    lut = np.concatenate([[0], np.where(keep, kept_ids, 0)]).astype(np.int32)
    return lut[inverse]
