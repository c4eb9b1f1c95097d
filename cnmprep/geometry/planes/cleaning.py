"""From candidate planes to the final segmentation: per-pixel assignment, connected components, merging
of adjacent coplanar pieces under an angle guard, rejection of curved regions, hole filling, PlaneRCNN's
per-frame cleaning, numbering by decreasing area and the final least-squares fit.

All in the camera frame, metres; plane rows ``(nx, ny, nz, d)`` with ``n . X = d`` and ``d < 0``.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnmprep.geometry.planes.core import (
    MAX_MERGE_ANGLE_DEG,
    Frame,
    PlaneConfig,
    assign_pixels,
    label_bounding_boxes,
    label_moments,
    plane_from_moments,
    planes_from_moments,
    split_components,
)

CURVATURE_SAMPLE = 3000  # points per region used by the quadric test (plenty for its significance)


def noise_weights(frame: Frame, flat_index: np.ndarray, config: PlaneConfig) -> np.ndarray:
    """(N,) float64 weights ``1 / sigma_eff**2`` with ``sigma_eff = threshold / inlier_sigmas`` (1/m^2)."""
    sigma_eff = frame.thresh.ravel()[flat_index].astype(np.float64) / config.inlier_sigmas
    return 1.0 / np.maximum(sigma_eff, 1e-6) ** 2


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


def merge_coplanar(labels: np.ndarray, frame: Frame, config: PlaneConfig) -> tuple[np.ndarray, int]:
    """Merge adjacent labels of one plane (greedy, best merged fit first).

    Two groups merge when their normals are within ``merge_angle_deg`` (never 60 deg or more) and the
    fit of their union, in units of the noise model, stays within ``merge_rms_sigmas`` (or 1.25x the
    worse separate fit).

    Args:
        labels: (H, W) int32 pieces 1..M (0 = none).
    Returns:
        (relabelled image with consecutive ids, number of merges).
    """
    num = int(labels.max())
    if num < 2:
        return labels, 0
    pairs = adjacent_pairs(labels, num, reach=max(1, round(3 * frame.length_scale)))
    if len(pairs) == 0:
        return labels, 0
    flat = labels.ravel()
    index = np.flatnonzero(flat)
    count, wsum, first, second = label_moments(flat[index], frame.points.reshape(-1, 3)[index],
                                               noise_weights(frame, index, config), num)
    cos_merge = np.cos(np.deg2rad(min(config.merge_angle_deg, MAX_MERGE_ANGLE_DEG)))
    normals, _, mse = planes_from_moments(wsum, first, second)
    rms = np.sqrt(mse * wsum / np.maximum(count, 1))
    # order the candidate pairs by the normalised RMS of their merged fit
    _, _, merged_mse = planes_from_moments(wsum[pairs[:, 0] - 1] + wsum[pairs[:, 1] - 1],
                                           first[pairs[:, 0] - 1] + first[pairs[:, 1] - 1],
                                           second[pairs[:, 0] - 1] + second[pairs[:, 1] - 1])
    order = np.argsort(merged_mse)
    groups = UnionFind(num)
    g_count, g_wsum, g_first, g_second = count.copy(), wsum.copy(), first.copy(), second.copy()
    g_normal, g_rms = normals.copy(), rms.copy()
    merges = 0
    for a, b in pairs[order] - 1:
        ga, gb = groups.find(a), groups.find(b)
        if ga == gb or g_normal[ga] @ g_normal[gb] < cos_merge:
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
        merges += 1
    if merges == 0:
        return labels, 0
    roots = np.array([groups.find(i) for i in range(num)])
    _, new_ids = np.unique(roots, return_inverse=True)
    lut = np.concatenate([[0], new_ids + 1]).astype(np.int32)
    return lut[labels], merges


def is_curved(points: np.ndarray, weights: np.ndarray, normal: np.ndarray, config: PlaneConfig) -> bool:
    """True when a quadric explains the region's residuals significantly better than its plane.

    Fits ``r = a u^2 + b uv + c v^2 + e u + f v + g`` by weighted least squares to the signed
    point-to-plane distances ``r`` over in-plane coordinates ``(u, v)`` (metres). Curved when the
    largest principal curvature ``max |eig([[2a, b], [b, 2c]])|`` exceeds ``max_curvature`` (1/m) and
    the Wald statistic of ``(a, b, c)`` exceeds ``curvature_wald``.

    Args:
        points: (N, 3) float camera-frame metres; weights: (N,) inverse noise variances; normal: (3,) unit.
    """
    if len(points) < 12:
        return False
    pts = np.asarray(points, dtype=np.float64)
    centred = pts - pts.mean(axis=0)
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    u, v, r = centred @ e1, centred @ e2, centred @ normal
    sqrt_w = np.sqrt(weights)
    design = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=1) * sqrt_w[:, None]
    target = r * sqrt_w
    normal_matrix = design.T @ design
    try:
        inverse = np.linalg.inv(normal_matrix)
    except np.linalg.LinAlgError:
        return False
    beta = inverse @ (design.T @ target)
    resid = target - design @ beta
    s2 = float(resid @ resid) / max(len(pts) - 6, 1)
    quad = beta[:3]
    try:
        wald = float(quad @ np.linalg.solve(s2 * inverse[:3, :3], quad))
    except np.linalg.LinAlgError:
        return False
    hessian = np.array([[2 * quad[0], quad[1]], [quad[1], 2 * quad[2]]])
    curvature = float(np.max(np.abs(np.linalg.eigvalsh(hessian))))
    return curvature > config.max_curvature and wald > config.curvature_wald


def fill_holes(labels: np.ndarray, radius: int) -> np.ndarray:
    """Give unlabelled pixels enclosed by a plane's mask (morphological closing of the given radius in
    pixels, per plane, within its bounding box) that plane's label; labelled pixels never change."""
    if radius <= 0:
        return labels
    num = int(labels.max())
    if num == 0:
        return labels
    out = labels.copy()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    boxes = label_bounding_boxes(labels, num)
    h, w = labels.shape
    for label in range(1, num + 1):
        r0, r1, c0, c1 = boxes[label]
        if r1 <= r0:
            continue
        r0, c0 = max(r0 - radius, 0), max(c0 - radius, 0)
        r1, c1 = min(r1 + radius, h), min(c1 + radius, w)
        crop = out[r0:r1, c0:c1]
        closed = cv2.morphologyEx((labels[r0:r1, c0:c1] == label).view(np.uint8), cv2.MORPH_CLOSE, kernel,
                                  borderType=cv2.BORDER_CONSTANT, borderValue=0)
        np.copyto(crop, np.int32(label), where=(closed > 0) & (crop == 0))
    return out


def finalize(frame: Frame, candidates: np.ndarray, config: PlaneConfig, rng: np.random.Generator,
             stats: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn candidate planes into the final labels, parameters and residuals.

    Args:
        frame: prepared inputs; candidates: (C, 4) plane rows; rng: for the subsamples of the quadric test.
        stats: updated in place with counters (``num_candidates``, ``num_merged``, ``num_curved``,
            ``num_cleaned``).
    Returns:
        ``labels (H, W) int32 1..P by decreasing area, params (P, 4) float64, residuals (P,) float64``.
    """
    h, w = frame.shape
    cos_normal = np.float32(np.cos(np.deg2rad(config.normal_angle_deg)))
    flat_usable = np.flatnonzero(frame.usable.ravel())
    points = frame.points.reshape(-1, 3)
    labels = np.zeros(h * w, dtype=np.int32)
    labels[flat_usable] = assign_pixels(points[flat_usable], frame.normals.reshape(-1, 3)[flat_usable],
                                        frame.thresh.ravel()[flat_usable], candidates, cos_normal)
    stats["num_candidates"] = len(candidates)
    labels = labels.reshape(h, w)
    min_area = config.min_area_px * frame.area_scale
    labels, _ = split_components(labels, len(candidates), min_pixels=max(8, int(0.05 * min_area)))
    labels, stats["num_merged"] = merge_coplanar(labels, frame, config)
    inliers = labels > 0
    labels = fill_holes(labels, round(config.fill_holes_px * frame.length_scale))
    return clean_and_fit(labels, inliers, frame, config, rng, stats)


def clean_and_fit(labels: np.ndarray, inliers: np.ndarray, frame: Frame, config: PlaneConfig,
                  rng: np.random.Generator, stats: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop curved regions and those failing PlaneRCNN's cleaning, keep the ``max_planes`` largest,
    renumber by decreasing area and fit each plane on its inlier pixels (``inliers`` (H, W) bool: pixels
    assigned by the distance and normal tests, as opposed to filled holes)."""
    num = int(labels.max())
    flat = labels.ravel()
    area = np.bincount(flat, minlength=num + 1)[1:]
    valid_area = np.bincount(flat[frame.depth_valid.ravel()], minlength=num + 1)[1:]
    valid_index = np.flatnonzero((flat > 0) & inliers.ravel())
    boxes = label_bounding_boxes(labels, num)[1:]
    diagonal = np.hypot(boxes[:, 1] - boxes[:, 0], boxes[:, 3] - boxes[:, 2])
    keep = ((area >= config.min_area_px * frame.area_scale)
            & (valid_area >= config.min_valid_fraction * np.maximum(area, 1))
            & (area >= config.min_width_px * frame.length_scale * np.maximum(diagonal, 1e-9)))
    points = frame.points.reshape(-1, 3)
    weights = noise_weights(frame, valid_index, config)
    count, wsum, first, second = label_moments(flat[valid_index], points[valid_index], weights, num)
    normals, offsets, _ = planes_from_moments(wsum, first, second)
    keep &= count >= 3
    stats["num_cleaned"] = int(num - keep.sum())
    curved = 0
    order_in_valid = np.argsort(flat[valid_index], kind="stable")
    starts = np.searchsorted(flat[valid_index][order_in_valid], np.arange(1, num + 2))
    for label in np.flatnonzero(keep) + 1:
        members = order_in_valid[starts[label - 1]:starts[label]]
        if len(members) > CURVATURE_SAMPLE:
            members = rng.choice(members, size=CURVATURE_SAMPLE, replace=False)
        if is_curved(points[valid_index[members]], weights[members], normals[label - 1], config):
            keep[label - 1] = False
            curved += 1
    stats["num_curved"] = curved
    kept = np.flatnonzero(keep)
    kept = kept[np.argsort(-area[kept], kind="stable")][: config.max_planes]
    lut = np.zeros(num + 1, dtype=np.int32)
    lut[kept + 1] = np.arange(1, len(kept) + 1, dtype=np.int32)
    final = lut[labels]
    params = np.concatenate([normals[kept], offsets[kept, None]], axis=1).astype(np.float64)
    residuals = np.zeros(len(kept))
    if len(kept):
        final_flat = final.ravel()[valid_index]
        on_plane = final_flat > 0
        rows = params[final_flat[on_plane] - 1]
        dist = np.abs(np.einsum("ni,ni->n", points[valid_index[on_plane]].astype(np.float64), rows[:, :3])
                      - rows[:, 3])
        residuals = (np.bincount(final_flat[on_plane], weights=dist, minlength=len(kept) + 1)[1:]
                     / np.maximum(np.bincount(final_flat[on_plane], minlength=len(kept) + 1)[1:], 1))
    return final, params.reshape(-1, 4), residuals
