"""Splitting a scan plane that holds two parallel surfaces a step apart (two box tops a few millimetres apart in
height, side by side): the association joins them because each frame sees them within its noise, and the one
plane fitted through both tilts by the step over their short base (3.7 deg for a 7.7 mm step on a tuning room).

A pure function on the plane's sample of world points (:func:`split_parallel_step`); the scan planes apply it
(:meth:`~cnmprep.geometry.planes.scan.ScanPlanes.finish`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.planes.fitting import fit_plane, in_plane_cells, mean_oriented_normal, plane_basis

__all__ = ["StepSplit", "split_parallel_step"]


@dataclass(frozen=True)
class StepSplit:
    """The two parts of a split plane: ``side`` (N,) bool (True: the second part) over the sample, and each part's
    unit normal (3,) and offset (``n . X = offset``, world frame); ``parallel``: a cut across the plane (one normal
    for both parts), not one of the heights."""

    side: np.ndarray
    normal_a: np.ndarray
    offset_a: float
    normal_b: np.ndarray
    offset_b: float
    parallel: bool = False


def _fit(points: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Weighted squared residual sum, unit normal and offset of the weighted least-squares plane."""
    normal, offset, mean_squared = fit_plane(points, weights)
    return mean_squared * float(weights.sum()), normal, offset


def _two_planes(points: np.ndarray, weights: np.ndarray, direction: np.ndarray, min_points: int
                ) -> np.ndarray | None:
    """The best weighted two-cluster cut of the points' heights along ``direction``, refined by assigning each point
    to the nearer of the two planes fitted (4 rounds). None when a part falls under ``min_points``."""
    height = points @ direction
    order = np.argsort(height, kind="stable")
    h, w = height[order], weights[order]
    cw, c1, c2 = np.cumsum(w), np.cumsum(w * h), np.cumsum(w * h * h)
    k = np.arange(min_points, len(h) - min_points + 1)
    wl, sl, ql = cw[k - 1], c1[k - 1], c2[k - 1]
    wr, sr, qr = cw[-1] - wl, c1[-1] - sl, c2[-1] - ql
    cut = int(k[np.argmin(ql - sl ** 2 / wl + qr - sr ** 2 / wr)])
    side = np.zeros(len(points), bool)
    side[order[cut:]] = True
    for _ in range(4):
        _, na, da = _fit(points[~side], weights[~side])
        _, nb, db = _fit(points[side], weights[side])
        new_side = np.abs(points @ nb - db) < np.abs(points @ na - da)
        if new_side.sum() < min_points or (~new_side).sum() < min_points:
            return None
        if np.array_equal(new_side, side):
            break
        side = new_side
    return side


def _patch_normals(points: np.ndarray, weights: np.ndarray, n0: np.ndarray, e1: np.ndarray, e2: np.ndarray,
                   patch_m: float, noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(k, 3) unit normals (oriented along ``n0``) fitted to the in-plane patches of ``patch_m`` (axes ``e1``,
    ``e2``) that hold at least 12 points, and with ``noise`` (else an empty array) (k,) the standard deviation
    (radians) of each one's tilt that the noise alone gives (``sqrt(1 / s1 + 1 / s2)``, ``s`` the eigenvalues of the
    patch's weighted in-plane scatter ``S``: ``sqrt(trace S / det S)``)."""
    _, patch, counts = np.unique(in_plane_cells(points, e1, e2, patch_m), return_inverse=True, return_counts=True)
    normals, spread = [], []
    for c in np.flatnonzero(counts >= 12):
        members = np.flatnonzero(patch == c)
        _, n, _ = _fit(points[members], weights[members])
        normals.append(n if n @ n0 >= 0 else -n)
        if not noise:
            continue
        w = weights[members]
        uv = points[members] @ np.stack([e1, e2], axis=1)
        uv -= (w @ uv) / w.sum()
        (suu, suv), (_, svv) = (uv * w[:, None]).T @ uv
        spread.append(float(np.sqrt((suu + svv) / max(suu * svv - suv * suv, 1e-24))))
    return np.asarray(normals).reshape(-1, 3), np.asarray(spread)


def _parallel_cut(points: np.ndarray, weights: np.ndarray, axis: np.ndarray, min_points: int
                  ) -> tuple[float, np.ndarray, np.ndarray]:
    """The best cut of the points along the in-plane ``axis`` into two parts on two parallel planes (one normal, two
    offsets): (weighted squared residual sum, side (N,) bool, unit normal)."""
    order = np.argsort(points @ axis, kind="stable")
    w = weights[order]
    p = points[order] - (w @ points[order]) / w.sum()
    cw = np.cumsum(w)
    c1 = np.cumsum(w[:, None] * p, axis=0)
    c2 = np.cumsum(w[:, None, None] * (p[:, :, None] * p[:, None, :]), axis=0)
    k = np.arange(min_points, len(p) - min_points + 1)
    wl, sl, ql = cw[k - 1], c1[k - 1], c2[k - 1]
    wr, sr, qr = cw[-1] - wl, c1[-1] - sl, c2[-1] - ql
    scatter = (ql - sl[:, :, None] * sl[:, None, :] / wl[:, None, None]
               + qr - sr[:, :, None] * sr[:, None, :] / wr[:, None, None])
    values, vectors = np.linalg.eigh(scatter)
    j = int(np.argmin(values[:, 0]))
    side = np.zeros(len(points), bool)
    side[order[k[j]:]] = True
    return float(values[j, 0]), side, vectors[j, :, 0]


def split_parallel_step(points: np.ndarray, weights: np.ndarray, local_normals: np.ndarray | None, *,
                        min_points: int = 24, gain: float = 0.25, max_angle_deg: float = 5.0, cell_m: float = 0.02,
                        max_shared: float = 0.5, max_gap_m: float = 0.08, noise_sigmas: float = 3.0,
                        step_f: float = 0.0, min_step_m: float = 0.01) -> StepSplit | None:
    """Two parallel planes side by side that explain a plane's points much better than one, or None.

    A split of the heights is taken when all hold: (1) two planes (the best cut of the heights along the fitted
    normal, the median normal of ``4 cell_m`` patches or the mean local normal, refined by nearest-plane assignment)
    leave at most ``gain`` of the single plane's weighted squared residual (noise about one plane leaves 0.36 for the
    best cut of a Gaussian, so a step, not noise; at 1.4 mm noise that takes a step of about 7 noise widths); (2)
    their normals are within ``max_angle_deg``; (3) they lie side by side, not one over the other: of the in-plane
    ``cell_m`` cells the smaller part occupies, at most ``max_shared`` are also the other's (noise split into two
    layers shares nearly all); (4) the second part's centroid is within ``max_gap_m`` of the first plane (a step, not
    two surfaces the association should not have joined); (5) each part is flat: the median over its ``4 cell_m``
    patches of the angle between its normal and theirs, less ``noise_sigmas`` standard deviations of the tilt each
    patch's noise alone gives, is at most ``max_angle_deg / 2`` (a crease is not cut into two tilted parallel bands;
    a far plane's small patches tilt by their noise). Where none is (and ``step_f`` > 0), a cut across the plane is
    tried: the best cut of the points along four in-plane directions (the plane's axes and their diagonals) into two
    parts on two parallel planes, one normal and two offsets. It is taken when its F statistic against one plane (the
    residual given up per parameter, one offset, over the two planes' residual per degree of freedom) is at least
    ``step_f``, the offsets lie ``min_step_m`` to ``max_gap_m`` apart and the parts side by side as in (3). Two strips
    a step apart, an L (a shelf board's front edge and a side panel's front 2 cm behind it), fit one plane turned by
    the step that the heights along it do not separate (validation seed 27: 4.6 deg); both parts of such a cut share
    the normal.

    Args:
        points: (N, 3) float world points (metres) of one plane; weights: (N,) float > 0 (``1 / sigma^2``);
            local_normals: (N, 3) float world unit normals of the points, or None (zeros count as None).
        min_points: the least points of each part (N must be at least twice this).
        step_f: the least F statistic of a cut across the plane (0: none tried); min_step_m: its least step (metres).
    Returns:
        :class:`StepSplit`, or None when no split passes.
    """
    check_array("points", points, ndim=2, dtype_kind="f")
    if points.shape[1] != 3:
        raise InputError(f"points: expected (N, 3), got {points.shape}")
    check_array("weights", weights, shape=(len(points),), dtype_kind="f")
    if local_normals is not None:
        check_array("local_normals", local_normals, shape=(len(points), 3), dtype_kind="f")
    if isinstance(min_points, bool) or not isinstance(min_points, int) or min_points < 3:
        raise InputError(f"min_points: expected an integer >= 3, got {min_points!r}")
    if not (0 < gain < 1 and 0 < max_angle_deg < 90 and cell_m > 0 and 0 <= max_shared <= 1 and max_gap_m > 0
            and noise_sigmas >= 0 and step_f >= 0 and 0 <= min_step_m <= max_gap_m):
        raise InputError(f"split_parallel_step: expected 0 < gain < 1, 0 < max_angle_deg < 90, cell_m > 0, "
                         f"0 <= max_shared <= 1, max_gap_m > 0, noise_sigmas >= 0, step_f >= 0, "
                         f"0 <= min_step_m <= max_gap_m; got {gain}, {max_angle_deg}, {cell_m}, {max_shared}, "
                         f"{max_gap_m}, {noise_sigmas}, {step_f}, {min_step_m}")
    if len(points) < 2 * min_points or not np.all(weights > 0):
        return None
    total, n0, _ = _fit(points, weights)
    if total <= 0:
        return None
    e1, e2 = plane_basis(n0)
    split = _height_split(points, weights, local_normals, total, n0, e1, e2, min_points=min_points, gain=gain,
                          max_angle_deg=max_angle_deg, cell_m=cell_m, max_shared=max_shared, max_gap_m=max_gap_m,
                          noise_sigmas=noise_sigmas)
    if split is not None or step_f <= 0:
        return split
    return _cross_split(points, weights, total, n0, e1, e2, min_points, cell_m, max_shared, max_gap_m, step_f,
                        min_step_m)


def _side_by_side(points: np.ndarray, side: np.ndarray, e1: np.ndarray, e2: np.ndarray, cell_m: float,
                  max_shared: float) -> bool:
    """Whether the two parts (``side``) lie side by side: of the in-plane ``cell_m`` cells (axes ``e1``, ``e2``) the
    smaller part occupies, at most ``max_shared`` are also the other's."""
    codes = in_plane_cells(points, e1, e2, cell_m)
    cells_a, cells_b = np.unique(codes[~side]), np.unique(codes[side])
    return len(np.intersect1d(cells_a, cells_b, assume_unique=True)) <= max_shared * min(len(cells_a), len(cells_b))


def _cross_split(points: np.ndarray, weights: np.ndarray, total: float, n0: np.ndarray, e1: np.ndarray,
                 e2: np.ndarray, min_points: int, cell_m: float, max_shared: float, max_gap_m: float, step_f: float,
                 min_step_m: float) -> StepSplit | None:
    """The cut across the plane of :func:`split_parallel_step` (``total``: the one plane's weighted squared residual,
    ``n0`` its normal, ``e1``, ``e2`` its in-plane axes), or None."""
    axes = (e1, e2, (e1 + e2) / np.sqrt(2), (e1 - e2) / np.sqrt(2))
    cost, side, normal = min((_parallel_cut(points, weights, a, min_points) for a in axes), key=lambda c: c[0])
    if cost <= 0 or (total - cost) / (cost / (len(points) - 4)) < step_f:
        return None
    normal = normal if normal @ n0 >= 0 else -normal
    da = float(weights[~side] @ points[~side] @ normal / weights[~side].sum())
    db = float(weights[side] @ points[side] @ normal / weights[side].sum())
    if not min_step_m <= abs(db - da) <= max_gap_m or not _side_by_side(points, side, e1, e2, cell_m, max_shared):
        return None
    return StepSplit(side=side, normal_a=normal, offset_a=da, normal_b=normal, offset_b=db, parallel=True)


def _height_split(points: np.ndarray, weights: np.ndarray, local_normals: np.ndarray | None, total: float,
                  n0: np.ndarray, e1: np.ndarray, e2: np.ndarray, *, min_points: int, gain: float,
                  max_angle_deg: float, cell_m: float, max_shared: float, max_gap_m: float, noise_sigmas: float
                  ) -> StepSplit | None:
    """The split of the heights along a direction (:func:`split_parallel_step`, (1)-(5); ``total``, ``n0``, ``e1``,
    ``e2`` as in :func:`_cross_split`)."""
    patch_m = 4 * cell_m
    directions = [n0]
    patches, _ = _patch_normals(points, weights, n0, e1, e2, patch_m)
    if len(patches) >= 3:  # most patches lie on one surface: their median is not tilted by a step, unlike n0
        median = np.median(patches, axis=0)
        directions.append(median / np.linalg.norm(median))
    if local_normals is not None:
        mean_local = mean_oriented_normal(local_normals, weights, n0)
        if mean_local is not None:
            directions.append(mean_local)
    best, best_cost = None, np.inf
    for direction in directions:
        side = _two_planes(points, weights, direction, min_points)
        if side is None:
            continue
        fit_a, fit_b = _fit(points[~side], weights[~side]), _fit(points[side], weights[side])
        if fit_a[0] + fit_b[0] < best_cost:
            best, best_cost = (side, fit_a, fit_b), fit_a[0] + fit_b[0]
    if best is None or best_cost > gain * total:
        return None
    side, (_, na, da), (_, nb, db) = best
    if abs(float(na @ nb)) < np.cos(np.deg2rad(max_angle_deg)):
        return None
    if not _side_by_side(points, side, e1, e2, cell_m, max_shared):
        return None
    if abs(float(points[side].mean(axis=0) @ na) - da) > max_gap_m:
        return None
    for part, normal in ((~side, na), (side, nb)):
        normals, spread = _patch_normals(points[part], weights[part], normal, e1, e2, patch_m, noise=True)
        if len(normals) == 0:
            return None
        angle = np.arccos(np.clip(np.abs(normals @ normal), 0.0, 1.0))
        if np.median(angle - noise_sigmas * spread) > np.deg2rad(max_angle_deg / 2):
            return None
    if nb @ na < 0:
        nb, db = -nb, -db
    return StepSplit(side=side, normal_a=na, offset_a=da, normal_b=nb, offset_b=db)
