"""The curvature test: is a region a curved surface rather than a plane (a quadric fit of the points and the
turn of the local normals), the sample of a labelled piece it runs on, and the patches of a scan plane that are
curved alike in all views.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.planes.config import PlaneConfig
from cnmprep.geometry.planes.fitting import plane_basis
from cnmprep.geometry.planes.frame import Frame

CURVATURE_SAMPLE = 1000  # points per region used by the quadric test (plenty for its significance)
RING_HOLE_M = 0.03  # a region with no point this close to its centroid (in the plane) is tested as a ring
PATCH_MIN_POINTS = 40  # consistent_curved_patches: the least points of a patch tested
PATCH_MIN_HALF = 20  # ... and of each of its halves (earlier and later views)


def is_curved(points: np.ndarray, weights: np.ndarray, normal: np.ndarray, config: PlaneConfig,
              local_normals: np.ndarray | None = None, normals_from: np.ndarray | None = None) -> bool:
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
        normals_from: optional (N,) bool, the points whose local normals the normal test uses (e.g. away from
            the region's border, where the normals' windows reach into the neighbouring surfaces); all when
            fewer than 12 are set.
    """
    if len(points) < 12:
        return False
    if len(points) > CURVATURE_SAMPLE:
        stride = -(-len(points) // CURVATURE_SAMPLE)
        points, weights = points[::stride], weights[::stride]
        local_normals = None if local_normals is None else local_normals[::stride]
        normals_from = None if normals_from is None else normals_from[::stride]
    uvr, e1, e2 = _plane_coordinates(points, normal)
    u, v = uvr[:, 0], uvr[:, 1]
    fit = _quadric(uvr, weights)
    if fit is None:
        return False
    normal_turn, normal_curvature = 0.0, 0.0
    if local_normals is not None:
        use = slice(None) if normals_from is None or np.count_nonzero(normals_from) < 12 else normals_from
        in_plane = np.asarray(local_normals[use], dtype=np.float64) @ np.stack([e1, e2], axis=1)
        normal_curvature, normal_turn = normal_gradient(u[use], v[use], in_plane[:, 0], in_plane[:, 1], (u, v))
    if normal_curvature > config.normal_max_curvature and normal_turn > np.deg2rad(config.curvature_min_turn_deg):
        return True
    return fit.curved(config)


class QuadricFit(NamedTuple):
    """The quadric fit of :func:`quadric_fit`."""

    quad: np.ndarray  # (3,) float64 (a, b, c) of r = a u^2 + b uv + c v^2 + ... (1/m)
    curvature: float  # largest principal curvature max |eig([[2a, b], [b, 2c]])| (1/m)
    wald: float  # Wald statistic of (a, b, c)
    bending_rms: float  # RMS of the bending (a, b, c) describe, in noise units, less its expected value on noise

    def curved(self, config: PlaneConfig) -> bool:
        """The points test of :func:`is_curved`: curvature, significance and bending all over ``config``'s."""
        return (self.curvature > config.max_curvature and self.wald > config.curvature_wald
                and self.bending_rms > config.curvature_min_bending)


def quadric_fit(points: np.ndarray, weights: np.ndarray, normal: np.ndarray) -> QuadricFit | None:
    """The weighted least-squares quadric of :func:`is_curved` (its points test) on ``points`` (N, 3) float metres
    with ``weights`` (N,) inverse noise variances, about the plane of unit ``normal`` (3,) through their mean, in
    the in-plane axes of :func:`~cnmprep.geometry.planes.fitting.plane_basis` (so that two fits about the same
    normal have comparable ``quad``). None when the system is singular (fewer than 6 points in general position)."""
    return _quadric(_plane_coordinates(points, normal)[0], weights)


def _plane_coordinates(points: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(uvr (N, 3) float64: the points' in-plane coordinates and signed distances about their mean (metres),
    e1, e2)``: the axes of :func:`~cnmprep.geometry.planes.fitting.plane_basis` of unit ``normal`` (3,)."""
    pts = np.asarray(points, dtype=np.float64)
    e1, e2 = plane_basis(normal)
    return (pts - pts.mean(axis=0)) @ np.stack([e1, e2, np.asarray(normal, dtype=np.float64)], axis=1), e1, e2


def _quadric(uvr: np.ndarray, weights: np.ndarray) -> QuadricFit | None:
    """:func:`quadric_fit` on the (N, 3) in-plane coordinates and signed distances ``uvr`` (metres)."""
    num = len(uvr)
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
        return None
    beta = inverse @ (design.T @ target)
    resid = target - design @ beta
    s2 = float(resid @ resid) / max(num - 6, 1)
    quad = beta[:3]
    try:
        wald = float(quad @ np.linalg.solve(s2 * inverse[:3, :3], quad))
    except np.linalg.LinAlgError:
        return None
    curvature = largest_abs_eigenvalue_2x2(2 * quad[0], quad[1], 2 * quad[2])
    # the bending the quadric explains, RMS in units of the noise (design rows carry 1 / sigma_eff),
    # less what fitting 3 terms to pure noise explains on average (3 s^2 / N)
    bending = design[:, :3] @ quad
    explained = float(bending.var()) - 3 * s2 / num
    return QuadricFit(quad, curvature, wald, float(np.sqrt(max(explained, 0.0))))


def consistent_curved_patches(points: np.ndarray, weights: np.ndarray, frames: np.ndarray, normal: np.ndarray,
                              e1: np.ndarray, e2: np.ndarray, patch_m: float, config: PlaneConfig,
                              agreement: float) -> np.ndarray:
    """Which points of a scan plane's multi-view sample lie in patches that are curved the same way in every view:
    a curved surface lying within the plane's noise along a tangent band (a torus touching a box face's plane).
    The points are grouped in squares of ``patch_m`` in the plane (axes ``e1``, ``e2``); a patch of at least
    :data:`PATCH_MIN_POINTS` points seen in at least two frames is curved when the quadric of all its points passes
    the points test of :func:`is_curved` and the quadrics of its earlier and its later views (split at the median
    frame id, each of at least :data:`PATCH_MIN_HALF` points) bend the same way: the cosine of their (a, b, c) over
    ``agreement``. A sensor's noise, correlated over pixels but not across views (the camera moves), bends each
    view's points its own way; a surface bends all of them alike.

    Args:
        points: (N, 3) float world metres; weights: (N,) inverse noise variances; frames: (N,) frame ids;
        normal: (3,) the plane's unit normal; e1, e2: (3,) unit in-plane axes; patch_m: patch side (metres, > 0);
        config: the points test's thresholds; agreement: in [-1, 1].
    Returns:
        (N,) bool.
    """
    check_array("points", points, shape=(None, 3), dtype_kind="f")
    n = len(points)
    check_array("weights", weights, shape=(n,), dtype_kind="f")
    check_array("frames", frames, shape=(n,), dtype_kind="fiu")
    if not patch_m > 0 or not -1 <= agreement <= 1:
        raise InputError(f"expected patch_m > 0 and agreement in [-1, 1], got {patch_m}, {agreement}")
    out = np.zeros(n, dtype=bool)
    if n < PATCH_MIN_POINTS:
        return out
    cells = np.floor(np.stack([points @ e1, points @ e2], axis=1) / patch_m).astype(np.int64)
    _, group, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    group = group.ravel()
    for g in np.flatnonzero(counts >= PATCH_MIN_POINTS):
        sel = np.flatnonzero(group == g)
        views = np.unique(frames[sel])
        if len(views) < 2:
            continue
        later = frames[sel] >= views[len(views) // 2]
        halves = [sel[~later], sel[later]]
        if min(len(h) for h in halves) < PATCH_MIN_HALF:
            continue
        whole = quadric_fit(points[sel], weights[sel], normal)
        if whole is None or not whole.curved(config):
            continue
        fits = [quadric_fit(points[h], weights[h], normal) for h in halves]
        if fits[0] is None or fits[1] is None:
            continue
        q1, q2 = fits[0].quad, fits[1].quad
        cosine = float(q1 @ q2) / max(float(np.linalg.norm(q1) * np.linalg.norm(q2)), 1e-300)
        if cosine > agreement:
            out[sel] = True
    return out


def label_interior(labels: np.ndarray, margin: int) -> np.ndarray:
    """(H, W) bool: the pixels of an (H, W) int label image at least ``margin`` pixels (chessboard distance) inside
    their label's region, i.e. every pixel within that distance carries the same label (beyond the image edge
    counts as the same). The local normals of the others may come from windows reaching into a neighbouring
    surface, which the normal test (:func:`is_curved` ``normals_from``) must not read as a turn. ``margin`` 0: all."""
    labels = np.asarray(labels)
    if margin <= 0 or labels.size == 0:
        return np.ones(labels.shape, dtype=bool)
    as_float = labels.astype(np.float32)  # exact for the ids of a label image (< 2^24)
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    low = cv2.erode(as_float, kernel, borderType=cv2.BORDER_REPLICATE)
    return low == cv2.dilate(as_float, kernel, borderType=cv2.BORDER_REPLICATE)


def largest_abs_eigenvalue_2x2(a: float, b: float, c: float) -> float:
    """``max |eig([[a, b], [b, c]])|`` of a symmetric 2 x 2 matrix (closed form)."""
    mid = 0.5 * (a + c)
    radius = float(np.hypot(0.5 * (a - c), b))
    return abs(float(mid)) + radius


def normal_gradient(u: np.ndarray, v: np.ndarray, nu: np.ndarray, nv: np.ndarray,
                    over: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[float, float]:
    """How the local normals turn across a region: least-squares fit of their in-plane components
    ``(nu, nv) = A (u, v) + c`` over in-plane coordinates (metres), all (N,) float64. Returns ``(largest
    |eigenvalue| of the symmetric part of A (1/m, the curvature the normals imply), RMS of the fitted turn
    A (u, v) over the region (radians))``; ``over``: the (M,) coordinates ``(u, v)`` of the whole region when the
    normals are those of a part of it (its inner points), for the RMS turn over the region's extent.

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
    if over is not None:
        coords = np.stack([over[0] - over[0].mean(), over[1] - over[1].mean()], axis=1)
        gram = coords.T @ coords
    turn_sq = float(np.trace(coef.T @ gram @ coef)) / len(coords)
    return curvature, float(np.sqrt(max(turn_sq, 0.0)))


def curvature_sample(dense: Frame, factor: int, labels: np.ndarray, label: int, box: np.ndarray,
                     normal: np.ndarray, offset: float, config: PlaneConfig
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points for :func:`is_curved` of one piece: the pixels of the ``dense`` grid (``factor`` times
    denser than the labelling grid) under the piece's labelling-grid pixels, evenly strided to at most
    ``CURVATURE_SAMPLE``, that are inliers of its plane. Denser than the labelling grid, so that
    the small pieces of a curved surface keep the points the test's significance needs.

    Args:
        dense: the dense grid; labels: (Hl, Wl) int labels on the labelling grid; box: the piece's
            (row0, row1, col0, col1) on that grid; normal (3,), offset: its plane.
    Returns:
        ``points (N, 3) float64 metres, weights (N,) float64 inverse noise variances, local normals
        (N, 3) float64, interior (N,) bool``: the points at least ``config.curvature_normal_margin`` labelling
        cells inside the piece's border (the normal test's, :func:`is_curved` ``normals_from``).
    """
    r0, r1, c0, c1 = (int(b) for b in box)
    crop = (labels[r0:r1, c0:c1] == label).view(np.uint8)
    size = ((c1 - c0) * factor, (r1 - r0) * factor)
    mask = cv2.resize(crop, size, interpolation=cv2.INTER_NEAREST)
    hd, wd = dense.shape
    rows, cols = np.nonzero(mask[: max(0, hd - r0 * factor), : max(0, wd - c0 * factor)])
    pick = slice(None, None, max(1, -(-len(rows) // CURVATURE_SAMPLE)))  # evenly strided, then the inliers
    rows, cols = rows[pick], cols[pick]
    index = (rows + r0 * factor) * wd + (cols + c0 * factor)
    xyz, thresh = np.take(dense.xyz.reshape(3, -1), index, axis=1), np.take(dense.thresh.ravel(), index)
    inlier = np.abs(normal.astype(np.float32) @ xyz - np.float32(offset)) <= thresh
    sigma_eff = np.maximum(thresh[inlier].astype(np.float64) / config.inlier_sigmas, 1e-6)
    margin = config.curvature_normal_margin
    if margin > 0:  # the box and a margin around it, so that the neighbours beyond the box count
        hl, wl = labels.shape
        a0, a1, b0, b1 = max(r0 - margin, 0), min(r1 + margin, hl), max(c0 - margin, 0), min(c1 + margin, wl)
        inner = label_interior(labels[a0:a1, b0:b1], margin)[r0 - a0:r1 - a0, c0 - b0:c1 - b0].view(np.uint8)
        interior = cv2.resize(inner, size, interpolation=cv2.INTER_NEAREST)[rows, cols].astype(bool)
    else:
        interior = np.ones(len(rows), dtype=bool)
    return (xyz[:, inlier].T.astype(np.float64), 1.0 / sigma_eff ** 2,
            np.take(dense.nrm.reshape(3, -1), index[inlier], axis=1).T.astype(np.float64), interior[inlier])


def is_curved_region(points: np.ndarray, weights: np.ndarray, normal: np.ndarray, config: PlaneConfig,
                     local_normals: np.ndarray | None, e1: np.ndarray, e2: np.ndarray, patch_m: float,
                     normals_from: np.ndarray | None = None) -> bool:
    """:func:`is_curved` on a region of a scan as a whole; and, for a ring (no point within
    :data:`RING_HOLE_M` of the centroid, in the plane), patch by patch (squares of ``patch_m`` in the plane):
    curved when the patches found curved hold most of the points (a ring's top is curved across the tube,
    which a fit of the normals over the whole annulus averages out).

    Args:
        points: (N, 3) float metres; weights: (N,) inverse noise variances; normal: (3,) unit plane normal;
        local_normals: optional (N, 3); e1, e2: (3,) unit in-plane axes; patch_m: patch side (metres);
        normals_from: optional (N,) bool, as :func:`is_curved`'s.
    """
    if len(points) < 12:
        return False
    if is_curved(points, weights, normal, config, local_normals, normals_from):
        return True
    uv = np.stack([points @ e1, points @ e2], axis=1)
    if np.min(np.linalg.norm(uv - uv.mean(axis=0), axis=1)) < RING_HOLE_M:
        return False  # no hole at the centre: not a ring
    cells = np.floor(uv / patch_m).astype(np.int64)
    _, group = np.unique(cells, axis=0, return_inverse=True)
    group = group.ravel()
    curved = 0
    for g in range(int(group.max()) + 1):
        sel = group == g
        if sel.sum() >= 30 and is_curved(points[sel], weights[sel], normal, config,
                                         None if local_normals is None else local_normals[sel],
                                         None if normals_from is None else normals_from[sel]):
            curved += int(sel.sum())
    return curved > 0.5 * len(points)
