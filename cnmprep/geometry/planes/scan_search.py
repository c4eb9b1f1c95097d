"""Multi-view search for the planes the frames missed (thin planes: table rims, legs, board edges), on the points
the frames left unexplained, in the world frame.

Thin planes' local normals are unreliable (their normal windows straddle a crease), so the frames' normal-gated
plane search does not find them; their points, pooled over the views of a scan, do lie on a plane. The points
are kept in a :class:`~cnmprep.geometry.planes.scan_store.ResidualStore` bounded by the scene (at most
``per_voxel`` points per voxel, chosen by a fixed hash of frame and pixel so that the views share the room evenly
and the result is deterministic).
:func:`search_planes` then finds planes on them without any normal: local RANSAC hypotheses around a seed voxel
(distance thresholds from the depth noise model of each point's own view), grown over adjacent voxels and refitted
on the noise-weighted inliers; a plane is kept when it is seen in at least ``min_frames`` views, has at least
``min_points`` inliers, its inliers' mean squared distance in units of their noise is that of a plane
(``max_chi2``), and the curvature test of the frames finds it flat.

World frame, metres; planes ``n . X = offset``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.planes.config import PlaneConfig
from cnmprep.geometry.planes.curvature import is_curved_region
from cnmprep.geometry.planes.fitting import (
    median_normal_angle_deg,
    plane_basis,
    point_moments,
    smallest_eigenpair,
    snap_normal,
)
from cnmprep.geometry.planes.scan_store import NEIGHBOUR_CODES, pack_voxels

GROW_ROUNDS = 64  # at most this many rings of voxels added to a plane found (a 5 m strip of 8 cm voxels)


class _VoxelIndex:
    """The occupied voxels of a point set, numbered 0..V-1 in ascending code order, with each voxel's points and
    its occupied neighbours, so that the search's neighbourhood queries are array lookups.

    Attributes:
        rank: (N,) int64 voxel number of each point; order: (N,) the points sorted by voxel (stable);
        start, end: (V,) the range of each voxel's points in ``order``; neighbours: (V, 27) the numbers of the
        voxel and its 26 neighbours, -1 where unoccupied.
    """

    def __init__(self, codes: np.ndarray) -> None:
        self.order = np.argsort(codes, kind="stable")
        voxels, self.rank, counts = np.unique(codes, return_inverse=True, return_counts=True)
        self.end = np.cumsum(counts)
        self.start = self.end - counts
        around = voxels[:, None] + NEIGHBOUR_CODES[None, :]
        pos = np.minimum(np.searchsorted(voxels, around), len(voxels) - 1)
        self.neighbours = np.where(voxels[pos] == around, pos, -1)

    def around_points(self, idx: np.ndarray) -> np.ndarray:
        """Ascending numbers of the occupied voxels of points ``idx`` and of their neighbours."""
        own = np.zeros(len(self.start), bool)
        own[self.rank[idx]] = True
        near = self.neighbours[own].ravel()
        mask = np.zeros(len(self.start), bool)
        mask[near[near >= 0]] = True
        return np.flatnonzero(mask)

    def largest_piece(self, idx: np.ndarray) -> np.ndarray:
        """The points ``idx`` whose voxels form the connected piece (voxels adjacent, 26-neighbourhood) holding the
        most of them; ``idx`` itself when they form one piece."""
        voxels, inverse, counts = np.unique(self.rank[idx], return_inverse=True, return_counts=True)
        if len(voxels) < 2:
            return idx
        inside = np.full(len(self.start), -1, np.int64)
        inside[voxels] = np.arange(len(voxels))
        piece = np.full(len(voxels), -1, np.int64)
        for first in range(len(voxels)):
            if piece[first] >= 0:
                continue
            piece[first] = first
            stack = [first]
            while stack:
                v = stack.pop()
                near = self.neighbours[voxels[v]]
                for w in inside[near[near >= 0]]:
                    if w >= 0 and piece[w] < 0:
                        piece[w] = first
                        stack.append(w)
        if np.all(piece == 0):
            return idx
        best = int(np.argmax(np.bincount(piece, weights=counts)))
        return idx[piece[inverse] == best]

    def points(self, voxels: np.ndarray) -> np.ndarray:
        """The points in ``voxels`` (voxel numbers), voxel by voxel in the given order."""
        lo = self.start[voxels]
        lengths = self.end[voxels] - lo
        # the concatenated ranges order[lo:hi] in one gather: output j of range k is lo_k + (j - offset_k)
        offsets = np.cumsum(lengths) - lengths
        return self.order[np.repeat(lo - offsets, lengths) + np.arange(int(lengths.sum()))]


@dataclass(frozen=True)
class FoundPlane:
    """A plane found by :func:`search_planes`: unit ``normal``, ``offset`` (``n . X = offset``), the store rows of
    its inliers ``members`` (int64 indices) and the moments of their noise weights (``wsum``, ``first`` (3,),
    ``second`` (3, 3))."""

    normal: np.ndarray
    offset: float
    members: np.ndarray
    wsum: float
    first: np.ndarray
    second: np.ndarray


def _weighted_fit(points: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray, np.ndarray]:
    wsum, first, second = point_moments(points, weights)
    mean = first / wsum
    n, _ = smallest_eigenpair(second / wsum - np.outer(mean, mean))
    return n, float(n @ mean), wsum, first, second


def _msac_cost(residual: np.ndarray, scale: np.ndarray, cap: float) -> np.ndarray:
    """Sum over points (axis 0) of ``min((residual / scale)^2, cap^2)``: the truncated quadratic cost of a plane
    ((N,) residuals: a 0-d array) or of several ((N, K) residuals: (K,))."""
    return np.minimum((residual / scale) ** 2, cap * cap).sum(axis=0)


def search_planes(points: np.ndarray, sigma: np.ndarray, frames: np.ndarray, normals: np.ndarray | None,
                  voxel_m: float,
                  plane_config: PlaneConfig, *, min_points: int, min_frames: int, max_chi2: float,
                  max_normal_deg: float, band_sigmas: float = 2.0, hypotheses: int = 96,
                  references: np.ndarray | None = None, retry_deg: float = 0.0, band_recheck_deg: float = 0.0,
                  prefer_constrained_deg: float = 0.0, step_faces: int = 0, seed: int = 0) -> list[FoundPlane]:
    """Planes on world points without normals (module docstring).

    A thin plane is only a few noise widths wide, so a plane through the crease of two of them (the diagonal of a
    leg) holds about as many points within the frames' inlier threshold as either face. The hypotheses are
    therefore scored by a truncated quadratic cost at ``band_sigmas`` noise widths (which prefers the face: its
    points fit it to their noise, the other face's pay a bounded price) and refitted on the points within that
    band, not the wider labelling threshold.

    Args:
        points: (N, 3) float world metres; sigma: (N,) float depth noise of each point's view (metres);
        frames: (N,) frame ids; normals: optional (N, 3) local normals (0 = undefined; the acceptance's median
            angle to the plane);
        voxel_m: neighbourhood voxel side (metres).
        plane_config: the curvature test.
        min_points, min_frames, max_chi2: acceptance (module docstring; the mean squared residual of the band's
            inliers over its expected value on a plane under the noise model, 0.77 noise variances at 2 noise
            widths); band_sigmas: the band;
        hypotheses: RANSAC samples per seed.
        references: optional (R, 3) unit normals (the scan's vertical, or its large planes). With ``retry_deg`` > 0,
            a plane whose local normals contradict it (it fails ``max_normal_deg`` alone) is tried once more,
            constrained parallel or perpendicular to the reference within ``retry_deg``
            (:func:`~cnmprep.geometry.planes.fitting.snap_normal`), grown and tested again: a strip a few noise widths
            wide (a table's rim seen from across the room) fixes its tilt about its long axis so weakly that the
            band's truncation can settle on a tilt its local normals then contradict.
        band_recheck_deg: with > 0, a plane the curvature test calls curved on what it would label is tested again
            on the band's members alone and kept when flat there and its local normals' median angle to it is at
            most this (a parallel face a step behind the strip's edge, within the labelling threshold, bends the
            wider region; a cylinder's strip's normals turn across it).
        prefer_constrained_deg: with > 0 (and ``references``, ``retry_deg`` and ``normals``), a plane accepted within
            ``retry_deg`` of a reference whose local normals lean from it by a median of more than this is tried
            constrained too (as the retry, from its members within the band of the constrained plane at the offset
            of least truncated cost), and the constrained plane is taken when accepted with local normals at least
            this much closer (median angle): a fit across a box face, the crease points of its neighbours and a
            parallel face a step behind tilts while the face's normals face out.
        step_faces: with > 0 (and ``references``, ``retry_deg``), a grown plane that fails the chi-square test is
            taken for parallel faces a step apart: up to this many faces are tried in turn on its members no plane
            holds yet, each constrained to the references as the preference's plane (from the band at the offset of
            least truncated cost, only its connected piece holding the most points), grown and tested; a face found
            also takes the points near it within the labelling threshold out of the search. A chair's seat front 4 cm
            tall, with its legs' fronts 2 cm behind, otherwise fits tilted across both and fails.
        seed: of the sampling.
    Returns:
        The planes found, in the order found (deterministic for a given ``seed``).
    """
    check_array("points", points, shape=(None, 3), dtype_kind="f")
    n_pts = len(points)
    check_array("sigma", sigma, shape=(n_pts,), dtype_kind="f")
    check_array("frames", frames, shape=(n_pts,), dtype_kind="iuf")
    if normals is not None:
        check_array("normals", normals, shape=(n_pts, 3), dtype_kind="f")
    if not voxel_m > 0:
        raise InputError(f"search_planes: expected voxel_m > 0, got {voxel_m}")
    if not 0 <= band_recheck_deg < 90:
        raise InputError(f"search_planes: expected band_recheck_deg in [0, 90) degrees, got {band_recheck_deg}")
    if not 0 <= prefer_constrained_deg < 90:
        raise InputError("search_planes: expected prefer_constrained_deg in [0, 90) degrees, got "
                         f"{prefer_constrained_deg}")
    if isinstance(step_faces, bool) or not isinstance(step_faces, int) or step_faces < 0:
        raise InputError(f"search_planes: expected step_faces an integer >= 0, got {step_faces!r}")
    if n_pts < min_points:
        return []
    pts = np.asarray(points, np.float64)
    scale = np.asarray(sigma, np.float64) + 5e-4  # quantisation and model error under the noise
    # E[z^2 | |z| < b] of a standard normal z: what a plane's inliers give within the band
    phi = np.exp(-0.5 * band_sigmas ** 2) / np.sqrt(2 * np.pi)
    truncated = 1.0 - 2.0 * band_sigmas * phi / math.erf(band_sigmas / np.sqrt(2.0))
    band = band_sigmas * scale
    weight = 1.0 / scale ** 2
    label_thresh = plane_config.inlier_sigmas * np.asarray(sigma, np.float64) + plane_config.inlier_floor_m
    codes = pack_voxels(pts, voxel_m)
    index = _VoxelIndex(codes)
    order = index.order
    free = np.ones(n_pts, bool)
    seedable = np.ones(n_pts, bool)
    rng = np.random.default_rng(seed)
    found: list[FoundPlane] = []

    def rows(idx: np.ndarray) -> np.ndarray:  # np.take: several times faster than pts[idx] for (N, 3) rows
        return np.take(pts, idx, axis=0)

    def gather(voxels: np.ndarray) -> np.ndarray:
        """The points in ``voxels`` that no plane found so far holds."""
        idx = index.points(voxels)
        return idx[free[idx]]

    def refit(idx: np.ndarray, n: np.ndarray, d: float, rounds: int) -> tuple[np.ndarray, float]:
        for _ in range(rounds):
            inl = idx[np.abs(rows(idx) @ n - d) <= band[idx]]
            if len(inl) < 3:
                break
            n, d, *_ = _weighted_fit(rows(inl), weight[inl])
        return n, d

    def constrained_fit(idx: np.ndarray, normal: np.ndarray, refs: np.ndarray | None
                        ) -> tuple[np.ndarray, float, float, np.ndarray, np.ndarray]:
        """The weighted fit of points ``idx``; with ``refs``, constrained as ``normal`` is (parallel or perpendicular
        to the reference within ``retry_deg``)."""
        n, d, wsum, first, second = _weighted_fit(rows(idx), weight[idx])
        if refs is None:
            return n, d, wsum, first, second
        n = snap_normal(wsum, first, second, normal if n @ normal >= 0 else -normal, refs, retry_deg, np.inf, np.inf)
        return n, float(n @ first / wsum), wsum, first, second

    def labelled_near(members: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
        """The points in the voxels of ``members`` and their neighbours within the frames' labelling threshold of the
        plane ``n . X = d``: what the plane would label around its members."""
        near = index.points(index.around_points(members))
        return near[np.abs(rows(near) @ n - d) <= label_thresh[near]]

    def grow_and_test(members: np.ndarray, n: np.ndarray, d: float, refs: np.ndarray | None
                      ) -> tuple[FoundPlane | None, str, np.ndarray, np.ndarray]:
        """Grow a plane over adjacent voxels and refit until its inliers settle, then the acceptance. Returns the
        plane (or None), the test it failed (``""``, ``"size"``, ``"chi2"``, ``"normals"`` or ``"curved"``), and the
        grown members and normal that were tested."""
        for _ in range(GROW_ROUNDS):
            if len(members) < 3:
                break
            n, d, *_ = constrained_fit(members, n, refs)
            cand = gather(index.around_points(members))
            grown = cand[np.abs(rows(cand) @ n - d) <= band[cand]]
            if len(grown) == len(members) and np.array_equal(np.sort(grown), np.sort(members)):
                break
            members = grown
        if len(members) < min_points or len(np.unique(frames[members])) < min_frames:
            return None, "size", members, n
        member_pts = rows(members)
        n, d, wsum, first, second = constrained_fit(members, n, refs)
        # mean squared residual over what the noise model expects of a plane's points within the band
        chi2 = float(np.mean((member_pts @ n - d) ** 2 * weight[members])) / (
            truncated * float(np.mean((sigma[members] / scale[members]) ** 2)))
        if chi2 > max_chi2:
            return None, "chi2", members, n
        median_deg = 90.0  # without local normals the band recheck does not apply
        if normals is not None:
            median = median_normal_angle_deg(np.take(normals, members, axis=0), n)
            if median is not None:
                median_deg = median
                if median_deg > max_normal_deg:
                    return None, "normals", members, n
        e1, e2 = plane_basis(n)
        # the curvature test on what the plane would label (the frames' inlier threshold, wider than the band,
        # which truncates a bending surface to within the noise): all points near its inliers within it
        wide = labelled_near(members, n, d)
        if is_curved_region(rows(wide), weight[wide], n, plane_config, None, e1, e2, 2 * voxel_m):
            # a parallel face set back by less than the labelling threshold (a second box face a step behind)
            # bends a flat strip's region; a strip whose local normals face its fit gets the test on its band alone
            if not (0 < band_recheck_deg and median_deg <= band_recheck_deg
                    and not is_curved_region(rows(members), weight[members], n, plane_config, None, e1, e2,
                                             2 * voxel_m)):
                return None, "curved", members, n
        return FoundPlane(normal=n, offset=d, members=members, wsum=wsum, first=first, second=second), "", members, n

    def constrained_from_band(members: np.ndarray, normal: np.ndarray, one_piece: bool = False
                              ) -> FoundPlane | None:
        """A plane through ``members`` constrained to the references (parallel or perpendicular within ``retry_deg``
        of ``normal``; None if none is) from the members within the band at the offset of least truncated cost
        among theirs (the face, not the mean of it and a parallel face a step behind; with ``one_piece`` only their
        connected piece holding the most of them: two legs' fronts are two planes), refitted, grown and tested (None
        unless accepted)."""
        n, *_ = constrained_fit(members, normal, references)
        if np.array_equal(n, normal) or np.array_equal(n, -normal):  # no reference within retry_deg
            return None
        heights = rows(members) @ n
        offsets = np.sort(heights)[::max(1, len(heights) // 256)]
        cost = _msac_cost(heights[:, None] - offsets[None, :], scale[members, None], band_sigmas)
        inliers = members[np.abs(heights - offsets[int(np.argmin(cost))]) <= band[members]]
        if one_piece:
            inliers = index.largest_piece(inliers)
        if len(inliers) < 3:
            return None
        n, d, *_ = constrained_fit(inliers, n, references)
        return grow_and_test(inliers, n, d, references)[0]

    def constrained_alternative(plane: FoundPlane) -> FoundPlane | None:
        """``plane`` constrained to the references (``prefer_constrained_deg``, :func:`constrained_from_band`); None
        unless accepted with local normals at least ``prefer_constrained_deg`` closer."""
        if normals is None or references is None:
            return None
        median_deg = median_normal_angle_deg(np.take(normals, plane.members, axis=0), plane.normal)
        if median_deg is None or median_deg <= prefer_constrained_deg:
            return None
        alt = constrained_from_band(plane.members, plane.normal)
        if alt is None:
            return None
        alt_deg = median_normal_angle_deg(np.take(normals, alt.members, axis=0), alt.normal)
        return alt if alt_deg is not None and alt_deg + prefer_constrained_deg <= median_deg else None

    prefer = prefer_constrained_deg > 0 and retry_deg > 0
    visit = order[rng.permutation(n_pts)]  # seeds in a fixed random order
    for s in visit:
        if not seedable[s] or not free[s]:
            continue
        around = index.neighbours[index.rank[s]]
        local = gather(np.sort(around[around >= 0]))
        seedable[local] = False  # one attempt per neighbourhood
        if len(local) < min_points // 2:
            continue
        lp = rows(local)
        picks = rng.integers(0, len(local), size=(hypotheses, 2))
        a = pts[s]
        hyp = np.cross(lp[picks[:, 0]] - a, lp[picks[:, 1]] - a)
        norm = np.linalg.norm(hyp, axis=1)
        good = norm > 1e-6
        if not good.any():
            continue
        hyp = hyp[good] / norm[good, None]
        cost = _msac_cost((lp - a) @ hyp.T, scale[local, None], band_sigmas)
        best_cost, n, d = np.inf, hyp[0], 0.0
        for h in np.argsort(cost, kind="stable")[:4]:  # locally optimised: the best few refitted on their band
            nh, dh = refit(local, hyp[h], float(hyp[h] @ a), 3)
            c = float(_msac_cost(lp @ nh - dh, scale[local], band_sigmas))
            if c < best_cost:
                best_cost, n, d = c, nh, dh
        members = local[np.abs(lp @ n - d) <= band[local]]
        accepted, failed, grown, grown_normal = grow_and_test(members, n, d, None)
        if failed == "normals" and references is not None and retry_deg > 0:
            plain = _weighted_fit(rows(members), weight[members])[0]
            constrained, offset, *_ = constrained_fit(members, plain, references)
            if not np.array_equal(constrained, plain):
                accepted = grow_and_test(members, constrained, offset, references)[0]
        if failed == "chi2" and references is not None and retry_deg > 0 and step_faces > 0:
            # the grown plane holds parallel faces a step apart (a seat's front and the legs 2 cm behind it): each face
            # in turn, constrained to the references, from the densest offset
            for _ in range(step_faces):
                rest = grown[free[grown]]
                face = constrained_from_band(rest, grown_normal, one_piece=True) if len(rest) >= min_points else None
                if face is None:
                    break
                free[face.members] = False
                found.append(face)
                # the points near the face within the labelling threshold go with it too: from its band's edge, the
                # next try would fit a copy of it a few degrees off (stacked boxes' faces, 2.4 deg apart in yaw)
                free[labelled_near(face.members, face.normal, face.offset)] = False
            continue
        if accepted is not None and prefer:
            accepted = constrained_alternative(accepted) or accepted
        if accepted is not None:
            free[accepted.members] = False
            found.append(accepted)
    return found
