"""``ransac``: sequential RANSAC on a pixel grid with point + normal hypotheses scored in one batch.

Each round samples hypotheses (a remaining grid point and its local normal), scores all of them at once
on a random subsample of the remaining points (inlier: distance below the depth-dependent threshold AND
normal within ``normal_angle_deg``), refines the best one by least squares on its inliers in the sample,
takes its inliers among all remaining points, splits them into connected components on the grid and
keeps each large, non-curved component as a candidate plane. The candidates then go through
:func:`cnmprep.geometry.planes.segment.finalize`.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnmprep.geometry.planes.config import PlaneConfig
from cnmprep.geometry.planes.curvature import is_curved
from cnmprep.geometry.planes.fitting import fit_plane
from cnmprep.geometry.planes.frame import Frame

REFINE_ITERATIONS = 2  # least-squares refits of the best hypothesis on the scoring sample
PREEMPTIVE_BLOCKS = 6  # the scoring sample is split into this many blocks; half the hypotheses survive each


def grid_step(frame: Frame, config: PlaneConfig) -> int:
    """Grid step in pixels at this resolution (``ransac_grid_step`` is given at 640x480)."""
    return max(1, round(config.ransac_grid_step * frame.length_scale))


def preemptive_best(hyp_n: np.ndarray, hyp_d: np.ndarray, points: np.ndarray, normals: np.ndarray,
                    thresh: np.ndarray, cos_normal: np.float32) -> tuple[int, int]:
    """Best plane hypothesis by preemptive scoring (Nister 2003) on a random sample.

    The sample is scored block by block (:data:`PREEMPTIVE_BLOCKS` blocks); after each block but the
    last, the better half of the surviving hypotheses (by inliers so far, ties to the lower index) go on.
    About a third of the point tests of scoring every hypothesis on the whole sample; the survivors are
    the hypotheses with the most support on the part of the sample they saw, the winner saw all of it.

    Args:
        hyp_n: (H, 3) float32 unit normals and hyp_d: (H,) float32 offsets of the hypotheses ``n . X = d``.
        points, normals: (S, 3) float32 sample points (metres) and their local normals; thresh: (S,)
            float32 inlier distances (metres). An inlier is within its distance and its normal within the
            angle of ``cos_normal``.
    Returns:
        ``(index of the best hypothesis, its inlier count on the whole sample)``.
    """
    alive = np.arange(len(hyp_n))
    score = np.zeros(len(hyp_n), dtype=np.int64)
    blocks = np.array_split(np.arange(len(points)), PREEMPTIVE_BLOCKS)
    for number, block in enumerate(blocks):
        lo, hi = block[0], block[-1] + 1
        dist = points[lo:hi] @ hyp_n[alive].T
        dist -= hyp_d[alive]
        np.abs(dist, out=dist)
        inlier = dist <= thresh[lo:hi, None]
        inlier &= normals[lo:hi] @ hyp_n[alive].T >= cos_normal
        score[alive] += np.count_nonzero(inlier, axis=0)
        if number < len(blocks) - 1 and len(alive) > 1:
            keep = np.argsort(-score[alive], kind="stable")[: max(1, len(alive) // 2)]
            alive = np.sort(alive[keep])
    best = int(alive[np.argmax(score[alive])])
    return best, int(score[best])


def find_candidates(frame: Frame, config: PlaneConfig, rng: np.random.Generator, stats: dict
                    ) -> tuple[np.ndarray, np.ndarray, int]:
    """Candidate planes of a frame by sequential RANSAC.

    Returns:
        ``(candidates (C, 4) float64 plane rows (nx, ny, nz, d), camera frame, metres, d < 0, in
        extraction order; coarse (Hg, Wg) int32 grid labels (1..C the candidate whose inlier component a
        grid point is in, 0 none); the grid step in pixels)``.
    """
    step = grid_step(frame, config)
    points, normals, thresh, remaining = frame.grid(step)
    gh, gw = frame.usable[::step, ::step].shape
    weights = (config.inlier_sigmas / np.maximum(thresh.astype(np.float64), 1e-6)) ** 2
    coarse = np.zeros(gh * gw, dtype=np.int32)
    min_support = max(3, int(config.min_area_px * frame.area_scale / (step * step)))
    cos_normal = np.float32(np.cos(np.deg2rad(config.normal_angle_deg)))
    candidates: list[np.ndarray] = []
    failures = rounds = 0
    while len(candidates) < 2 * config.max_planes and failures < config.ransac_max_failures:
        index = np.flatnonzero(remaining)
        if len(index) < min_support:
            break
        rounds += 1
        seeds = index[rng.integers(0, len(index), size=config.ransac_hypotheses)]
        sample = index[rng.integers(0, len(index), size=config.ransac_score_points)]
        hyp_n = normals[seeds]
        hyp_d = np.einsum("hi,hi->h", hyp_n, points[seeds])
        best, support = preemptive_best(hyp_n, hyp_d, points[sample], normals[sample], thresh[sample], cos_normal)
        if support * len(index) < min_support * len(sample):
            failures += 1  # even the best hypothesis cannot reach the minimum size
            continue
        n, d = hyp_n[best], float(hyp_d[best])
        # refine on the scoring sample, then take the members among all remaining points
        s_pts, s_nrm, s_thr = points[sample], normals[sample], thresh[sample]
        for _ in range(REFINE_ITERATIONS):
            fit = (np.abs(s_pts @ n - d) <= s_thr) & (s_nrm @ n >= cos_normal)
            if fit.sum() < 3:
                break
            n, d, _ = fit_plane(s_pts[fit], weights[sample[fit]])
            n = n.astype(np.float32)
        members = remaining & (np.abs(points @ n - np.float32(d)) <= thresh) & (normals @ n >= cos_normal)
        member_index = np.flatnonzero(members)
        remaining[member_index] = False
        if len(member_index) < min_support:
            failures += 1
            continue
        mask = np.zeros(gh * gw, dtype=np.uint8)
        mask[member_index] = 1
        count, comp, comp_stats, _ = cv2.connectedComponentsWithStats(mask.reshape(gh, gw), connectivity=8)
        comp = comp.ravel()
        found = False
        for c in np.flatnonzero(comp_stats[1:, cv2.CC_STAT_AREA] >= min_support) + 1:
            part = member_index[comp[member_index] == c]
            cn, cd, _ = fit_plane(points[part], weights[part])
            if is_curved(points[part], weights[part], cn, config, normals[part].astype(np.float64)):
                continue
            candidates.append(np.array([*cn, cd]))
            coarse[part] = len(candidates)
            found = True
        failures += not found
    stats["ransac_rounds"] = rounds
    planes = np.array(candidates, dtype=np.float64).reshape(-1, 4)
    return planes, coarse.reshape(gh, gw), step
