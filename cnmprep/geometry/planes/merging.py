"""Merging of adjacent pieces of one plane under PlaneRCNN's angle guard (never across 60 deg)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cnmprep.geometry.planes.config import MAX_MERGE_ANGLE_DEG, PlaneConfig
from cnmprep.geometry.planes.fitting import label_moments, plane_from_moments, planes_from_moments
from cnmprep.geometry.planes.frame import FitSample, Frame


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
