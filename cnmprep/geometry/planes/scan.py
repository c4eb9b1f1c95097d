"""Scan-level planes: the per-frame planes of a scan associated across frames in the world frame, so that one
physical plane carries one id in every frame, and refitted once on the inliers of all the views.

Each frame's planes (from :func:`~cnmprep.geometry.planes.segment_planes`) are moved to the world with the
frame's ``cam_to_world``. A frame plane joins a scan plane when (1) their normals agree within
``angle_deg``, (2) the frame plane's inlier centroid lies within ``offset_floor_m`` (or
``offset_sigmas`` standard errors of the centroid under the depth noise model) of the scan plane, and (3)
its inlier points come within one voxel (``voxel_m``) of the points the scan plane already holds, so
coplanar but separate surfaces (two box tops of one height) stay apart. A frame plane that matches several
scan planes joins the nearest, and joins the others into it only where they pass the touching merge's test with it
(normals within ``angle_deg``, centroid within ``offset_floor_m``): a frame plane whose fit lies between two faces
side by side a few degrees apart (turned boxes in a row: a noisy fit of one face, or a frame plane across both)
no longer makes them one. One matching none starts a new scan plane. A large scan plane with no point of the scan
seen behind it (a floor, a wall: ``bounding_min_m2``) absorbs the planes coplanar with it even where they never touch
(the floor's pieces between furniture); a table top, with the floor seen behind it, does not. Scan planes are refitted
from the accumulated weighted moments of their inliers (weights ``1 / sigma(z)^2``), numbered by
decreasing number of observed pixels.

The points no frame plane explains are pooled in a bounded store and searched, without normals, for the planes
the frames missed (:mod:`~cnmprep.geometry.planes.scan_search`: thin planes, whose local normals straddle a
crease); their pixels are labelled with a looser normal gate (``search_assign_angle_deg``). The planes the search
finds, and within ``snap_deg`` (3 deg by default) every scan plane under ``snap_reference_m2``, take the orientation
parallel or perpendicular to a larger one when their fit allows it
(:func:`~cnmprep.geometry.planes.fitting.snap_normal`: a thin strip's tilt about its long axis is barely
constrained by its points; ``search_snap_deg``, ``search_snap_chi2``).

Memory is bounded by the scene, not by the number of frames: per scan plane its moments, the set of
voxels it occupies and the list of frame ids it is seen in; the store at most ``search_per_voxel`` points per
voxel; a camera centre per frame. The rendering into the frames (:meth:`ScanPlanes.label_frame`) looks the pixels'
voxels up in a dense table of the occupied voxels' box (at most ``LOOKUP_MAX_CELLS`` cells; else the frame's box,
else a binary search) and keeps its per-pixel buffers between frames (74 bytes a pixel).

World planes are rows ``(nx, ny, nz, d)`` with ``n . X + d = 0`` (n unit, facing the cameras that saw the
plane); camera-frame rows follow the segmenters' ``n . X = d`` with ``d < 0``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.camera import upright_axis
from cnmprep.geometry.noise import KINECT_SIGMA0, depth_sigma
from cnmprep.geometry.planes.config import PlaneConfig, scaled_length_px
from cnmprep.geometry.planes.curvature import consistent_curved_patches, is_curved_region, label_interior
from cnmprep.geometry.planes.fitting import (
    axial_noise_moment,
    coplanarity_f,
    in_plane_cells,
    mean_oriented_normal,
    median_normal_angle_deg,
    plane_from_moments,
    point_moments,
    smallest_eigenpair,
    snap_normal,
)
from cnmprep.geometry.planes.scan_search import search_planes
from cnmprep.geometry.planes.scan_split import split_parallel_step
from cnmprep.geometry.planes.scan_store import NEIGHBOUR_CODES, VOXEL_BIAS, ResidualStore, pack_voxels, unpack_voxels
from cnmprep.geometry.planes.table import ScanPlaneTable

LOOKUP_MAX_CELLS = 1 << 22
"""Largest voxel box (cells) that :meth:`ScanPlanes.label_frame` looks the pixels' voxels up in through a dense table
(4-5 bytes a cell: 21 MB at most); the scan's box when it fits, else the frame's, else a binary search."""


@dataclass(frozen=True)
class ScanPlaneConfig:
    """Settings of the association of frame planes into scan planes (saved with the CNM settings)."""

    angle_deg: float = 5.0
    """A frame plane joins a scan plane only if their normals are within this angle."""
    offset_floor_m: float = 0.02
    """...and its inlier centroid lies within this distance of the scan plane (or ``offset_sigmas`` standard
    errors of the centroid, whichever is larger: pose error and noise)."""
    offset_sigmas: float = 3.0
    """See ``offset_floor_m``."""
    voxel_m: float = 0.08
    """Voxel size of the occupancy that decides whether two coplanar pieces touch (metres)."""
    sample_step: int = 4
    """Every k-th pixel (at 640x480, scaled with the image) of a plane's mask is used (moments, voxels)."""
    noise_coeff: float = KINECT_SIGMA0
    """Depth noise model ``sigma(z) = noise_coeff z^2`` (metres) of the moment weights and centroid errors."""
    curvature_max_area_m2: float = 1.5
    """Scan planes smaller than this (square metres) get the curvature test of the frames
    (:func:`~cnmprep.geometry.planes.curvature.is_curved`) on a sample of the inliers of all their views, and are
    dropped when curved (the top of a ring seen flat in a few frames); larger ones are rooms' planes, whose
    views' pose errors the test must not read as curvature."""
    curvature_store: bool = True
    """The curvature test of a small scan plane seen in few frames whose local normals spread (below) also takes the
    points of the other views that the plane's rendering would label (from the store of unexplained points, so only
    with ``search``): a strip along a large cylinder, flat within the noise in the one frame whose segmenter took it
    for a plane, is tested on the arc all the views show. For every small plane (``curvature_store_max_frames`` and
    ``curvature_store_spread_deg`` 0) it also drops real small planes whose band takes in a neighbour's points: on
    validation seeds 4-30 mean IoU 0.8859 -> 0.8843, recall 0.9386 -> 0.9353, normal error 0.295 -> 0.305 deg
    (docs/scan_planes.md)."""
    curvature_store_max_frames: int = 2
    """See ``curvature_store``: only planes associated in at most this many frames (0 = any number). A strip the
    segmenters take for a plane in one view is missed in the others, whose own planes follow the arc; at 2 alone
    (every spread): IoU 0.8857, thin planes 0.6967 -> 0.6864, normal error 0.301 deg."""
    curvature_store_spread_deg: float = 1.5
    """See ``curvature_store``: only planes whose sample's local normals lie a median of at least this many degrees
    from the plane's normal (0 = any spread; a strip of a pillar 7.5 deg, rooms' and boxes' planes 0.3-1.6 deg).
    With 2 frames and 4 deg, on seeds 4-30: IoU 0.8859 either way, thin planes 0.6967 -> 0.6878, normal error 0.2953
    -> 0.2918 deg, the pillar strip of seed 19 no longer labelled (its worst frame 11.9 % -> 0.6 % of the curved
    pixels planar). 4 until a strip along a cylinder 13 cm in radius, 1.3 m away, seen in one frame with a spread
    of 1.9 deg, was rendered into 12 frames (validation seed 36: 12.6 % of a frame's curved pixels planar); at 1.5,
    seeds 4-30: IoU 0.9126 either way, normal error 0.3003 -> 0.2969 deg, curved pixels unchanged; seeds 31-44: IoU
    0.9277 -> 0.9296, seed 36's worst frame 0.5 % (docs/scan_planes.md)."""
    max_normal_bias_deg: float = 8.0
    """A scan plane smaller than ``curvature_max_area_m2`` whose sample's local normals lean on average more than this
    from its normal is dropped (0 = off): a staircase the frames' segmenters fitted one plane through (box tops a
    few centimetres apart in height at a grazing angle: one plane tilted 9 deg), a strip along a large cylinder, or a
    plane across a crease. Its points in the other frames are then left to the multi-view search. Rooms' planes are
    never dropped (a sensor's distortion must not remove a wall). Seeds 1-10: mean IoU 0.842 -> 0.852
    (docs/scan_planes.md)."""
    sample_points: int = 1024
    """Points per scan plane kept (evenly decimated) for the curvature test."""
    search: bool = True
    """Search the points the frames' planes leave unexplained, pooled over the views in the world frame, for the
    planes the frames missed (thin planes: rims, legs, board edges; :mod:`~cnmprep.geometry.planes.scan_search`).
    Their pixels are labelled with the looser ``search_assign_angle_deg`` normal gate (their local normals
    straddle creases)."""
    search_per_voxel: int = 48
    """Unexplained points kept per voxel for the search (bounds its memory by the scene)."""
    search_min_points: int = 24
    """A plane found by the search has at least this many inlier points (sampled every ``sample_step`` pixels: 24 are
    about 380 pixels at 640x480 over all its views; 40 until the round of the tilted pieces: on seeds 4-30 mean IoU
    0.8822 -> 0.8831, thin planes' IoU 0.678 -> 0.687, recall 0.9341 -> 0.9354, normal error 0.2905 -> 0.2913 deg;
    docs/scan_planes.md)..."""
    search_min_frames: int = 2
    """...seen in at least this many frames..."""
    search_max_chi2: float = 1.25
    """...and a mean squared inlier distance of at most this many times what the noise model expects of a plane
    (a plane, not a curved patch)..."""
    snap_deg: float = 3.0
    """Scan planes smaller than ``snap_reference_m2`` within this angle of parallel or perpendicular to a scan plane
    at least that large take the constrained normal when their noise-weighted fit allows it
    (:func:`~cnmprep.geometry.planes.fitting.snap_normal`; 0 = never). With the upright snap (``snap_upright_deg``)
    the reference is the scan's vertical alone: horizontal and vertical faces at their own yaw. Every large plane as
    the reference (no vertical found) gives a snapped plane its reference's error (on a 12-frame cluttered room two
    small planes went from 0.2 to 0.7-1.0 deg, snapped parallel to a wall whose own normal was 1.0 deg off), so it
    was off by default before the upright snap; with it, on seeds 1-10 the mean scan plane normal error went from
    0.47 to 0.42 deg and the median from 0.11 to 0.06, IoU unchanged (docs/scan_planes.md)."""
    search_snap_deg: float = 12.0
    """The planes found by the search (smaller than ``snap_reference_m2``) take the snap of ``snap_deg`` within this
    angle instead, with the limit ``search_snap_chi2`` (0 = as ``snap_deg``). Most are strips a few centimetres
    wide whose tilt about their long axis the points barely fix and whose band takes in a few points of the
    neighbouring face across the crease: on the tuning rooms (seeds 1-3) one strip stood 10 deg off vertical and
    went to 0.04 deg, the mean scan plane normal error 0.51 -> 0.32 deg."""
    snap_neighbour_deg: float = 12.0
    """After the snaps, a small vertical scan plane (under ``snap_reference_m2``, within 1 deg of perpendicular to the
    upright snap's reference) whose normal is within this angle (degrees) of perpendicular to a vertical scan plane it
    touches takes that yaw when its fit allows it (``snap_neighbour_chi2``); 0 = off. The upright snap fixes a thin
    vertical face's tilt but not its yaw, which a strip a few noise widths wide fixes poorly; the face beside it on
    the same box or shelf is most often at a right angle. Seeds 1-30 (docs/scan_planes.md): scan plane normal error
    mean 0.340 -> 0.326 deg, mean IoU 0.8835 -> 0.8833; held-out seeds 200-209: 0.379 -> 0.352 deg, IoU 0.886
    unchanged. Taking the yaw only from a larger neighbour gave 0.329 deg on seeds 1-30."""
    snap_neighbour_chi2: float = 3.84
    """See ``snap_neighbour_deg``: the largest rise of the plane's weighted squared residual (chi-square, 1 degree
    of freedom: 3.84 is its 95th percentile); 9.21 gave 0.336 deg on seeds 1-30."""
    merge_consistent_deg: float = 20.0
    """Kept scan planes that touch, their normals within this angle (degrees) though beyond ``angle_deg``, are joined
    when their samples lie on one plane within their noise (``merge_consistent_f``); 0 = off. The search and the
    association can leave one face as two scan planes a few degrees apart, the smaller one's normal poorly fixed by
    its few points; each may then render under the cleaning's 500 px, and both are lost (seed 12: a box face as two
    planes 0.4 and 7.9 deg off its normal, IoU 0.002 over its 10 frames). On seeds 1-30 (docs/scan_planes.md): mean IoU
    0.8807 -> 0.8835, recall 0.9301 -> 0.9329, no seed worse; scan plane normal error 0.337 -> 0.340 deg. A test on the
    samples' mean squared residual under the joint fit (at most 1.5 noise variances) instead joined faces 6-15 deg
    apart whose small samples fit anything: IoU 0.8772, normal error 0.42 deg."""
    merge_consistent_f: float = 4.0
    """See ``merge_consistent_deg``: the largest :func:`~cnmprep.geometry.planes.fitting.coplanarity_f` of the two
    planes' samples (F(3, N)'s 99th percentile is 3.8; the duplicates joined on seeds 1-30 gave 1-3, distinct touching
    faces 45 and more)."""
    search_retry_deg: float = 20.0
    """A plane the search found whose local normals contradict it (their median angle to it over
    ``search_max_normal_deg``) is tried once more constrained parallel or perpendicular to the snaps' references (the
    scan's vertical) when within this angle of one (0 = never; ``search_planes`` ``retry_deg``). A table's rim 2.5 cm
    tall seen from 2-3 m fits 13.6 deg off vertical on its pooled points while its normals face out; constrained, its
    points fit within the noise and its normals agree (6.7 deg). Seeds 1-10: mean IoU 0.8888 -> 0.8896 (seed 6 0.846
    -> 0.855, the others unchanged), scan plane normal error 0.299 -> 0.298 deg. Retrying every rejected plane
    instead (also those the curvature test or the chi-square dropped) admitted a face 5 deg off (seed 1: normal error
    0.32 -> 0.71 deg)."""
    search_band_recheck_deg: float = 6.0
    """A plane the search found that the curvature test calls curved on what it would label (its points within the
    frames' inlier threshold) is tested again on its band's members alone, and kept when flat there and its points'
    local normals lie within this angle of its normal (median; 0 = never; ``search_planes`` ``band_recheck_deg``). A
    box face 4 cm wide with a parallel face set back 1.5 cm beyond its edge (stacked boxes) takes that face's points
    into its labelling threshold, which the quadric fits as a bend across the strip; its own normals face its fit, a
    cylinder's strip's turn across it. Seeds 4-30: mean IoU 0.8845 -> 0.8858, recall 0.9369 -> 0.9384, thin planes
    0.693 -> 0.697, normal error mean 0.291 -> 0.295 deg (a face it finds on seed 27 whose scan plane is 5.3 deg
    off), curved pixels unchanged; 4 deg keeps one of the three rooms' gains, 8 deg raises the normal error to 0.307
    (docs/scan_planes.md)."""
    search_prefer_constrained_deg: float = 2.0
    """A plane the search accepts within ``search_retry_deg`` of a snap reference whose points' local normals lean
    from it by a median of more than this (degrees) is tried constrained to the reference too, at the offset that
    holds most of its points within the band, and the constrained plane is taken when the search accepts it and its
    local normals lie at least this much closer (0 = never; ``search_planes`` ``prefer_constrained_deg``). A fit
    across a box face, the crease points of the faces beside it and a parallel face 5 cm behind tilted 8.2 deg off
    vertical (seed 25; local normals 10.9 deg from it, 5.0 from the constrained face, which fits at 0.05 deg); the
    snap cannot take it, as the other faces' points raise the constrained fit's residual. Seeds 4-30: normal error
    mean 0.2899 -> 0.2749 deg (23 rooms measured; seed 25 alone -0.34, seed 6's CNM -0.002 deg), mean IoU 0.9147 ->
    0.9149 (docs/scan_planes.md)."""
    search_step_faces: int = 3
    """A plane the search grows that fails its chi-square test is taken for parallel faces a step apart: up to this
    many faces are tried in turn on its points, each constrained to the snap references (within
    ``search_retry_deg``) from the band at the offset that holds most of them (their connected piece holding the
    most points: two legs' fronts are two planes), grown and tested; a face found takes the points near it within
    the labelling threshold out of the search (0 = never; ``search_planes`` ``step_faces``). A chair's seat front
    4 cm tall, 1.3-2 m away, with its legs' fronts 2 cm behind it fitted 5 deg tilted across both and failed, and no
    frame labelled it (seed 14: 12 frames). Seeds 4-30: mean IoU 0.9129 -> 0.9156, recall 0.9544 -> 0.9577, thin
    planes 0.743 -> 0.765, CNM 0.3196 -> 0.3189 deg, normal error mean 0.2989 -> 0.3015 deg; seeds 31-44: IoU 0.9296
    -> 0.9304, normal error 0.2499 -> 0.2531 deg. Without the points near a face taken out, normal error 0.3111 deg
    on seeds 4-30 (seed 11's stacked boxes, faces 2.4 deg apart in yaw: a copy of a face found 8 deg off took its
    labels). One face: IoU 0.9135 (seed 27 -0.047, the legs' face taken and the seat front lost); two faces without
    the piece rule: 0.9152 (seed 27 -0.012, its two legs' fronts as one plane). A gate on the faces' local normals
    (median within 6 or 9 deg) undid the gains with the losses (docs/scan_planes.md)."""
    search_snap_chi2: float = 15.0
    """See ``search_snap_deg``: the largest increase of the weighted squared residual for 1 constrained degree of
    freedom (scaled as ``snap_chi2`` for 2). Above the 99 % value 6.6: the crease's points are not noise (the
    10 deg strip needed 14.4); 100 snapped a plane the wrong way on a tuning room."""
    noise_debias: bool = True
    """Fit the scan planes on their points' moments less what the axial depth noise adds to them
    (:func:`~cnmprep.geometry.planes.fitting.axial_noise_moment`, under ``noise_coeff``): the plain fit of a plane
    not much wider than its noise leans away from the viewing directions (a turned box's thin side seen head on
    from the middle of the room comes out turned further)."""
    snap_upright_deg: float = 15.0
    """The snaps take one reference, the scan's vertical, when a large plane's normal lies within this angle of the
    direction perpendicular to the cameras' x axes (:func:`~cnmprep.geometry.camera.upright_axis`: cameras held
    without roll; the plane is then the floor or the ceiling): horizontal faces and vertical faces at any yaw, as
    furniture stands at any angle to the walls. A snap parallel to a wall gives a turned box's thin side the wall's
    yaw (on seed 8, two sides 7 deg off). 0, cameras that never turned, or no such plane: every large plane is a
    reference."""
    snap_reference_m2: float = 0.5
    """See ``snap_deg``: the reference planes' least area (square metres)."""
    snap_chi2: float = 6.6
    """See ``snap_deg``: the largest increase of the weighted squared residual (chi-square, 1 degree of freedom, 99 %
    for perpendicular; the 2-degree value 9.2 scales with it for parallel)."""
    search_assign_angle_deg: float = 50.0
    """The pixels of a plane found by the search join it when their local normal is within this angle of its normal
    (the frames' planes: ``PlaneConfig.normal_angle_deg``): a thin plane's normals lean toward its neighbour. 30 deg
    until the round of the tilted pieces; 50 on seeds 4-30: mean IoU 0.8831 -> 0.8845, thin planes' IoU 0.687 ->
    0.693, recall 0.9354 -> 0.9369, CNM 0.366 -> 0.368 deg, normal error and curved pixels unchanged (40: +0.0008 IoU;
    60: +0.0019 IoU, CNM +0.005 deg, normal error +0.002 deg; docs/scan_planes.md)."""
    bounding_min_m2: float = 0.25
    """A scan plane at least this large (square metres) with no more than ``bounding_max_behind`` of the scan's points
    behind it beyond the noise (a floor, a wall, a ceiling) absorbs the planes coplanar with it (the touching merge's
    test), touching or not (0 = off): furniture standing on the floor cuts its views into pieces that may never
    meet. Coplanar boards with the floor seen between them stay apart. Seeds 1-10: mean IoU 0.885 -> 0.890, no seed
    worse (seed 3 0.912 -> 0.931, seed 10 0.901 -> 0.917; 0.5 m^2 gave 0.889, seed 10 0.905; docs/scan_planes.md)."""
    bounding_max_behind: float = 0.002
    """See ``bounding_min_m2``: the largest share of the scan's points (the planes' samples and the search's store)
    behind a bounding plane by more than their inlier threshold (1 % gave the same figures on seeds 1-10)."""
    search_max_normal_deg: float = 12.0
    """...and a median angle between its points' local normals and its normal of at most this (a strip along a
    cylinder fits a plane within the noise at a distance, but its normals turn across it; a thin plane's blend
    toward the neighbouring face by less). 18 deg let through a plane across two parallel box faces 2 cm apart,
    tilted 11.5 deg (validation seed 6); 12 deg on seeds 1-10: normal error mean 0.33 -> 0.30 deg, mean IoU 0.890 ->
    0.889 (docs/scan_planes.md)."""
    split_steps: bool = True
    """Split a scan plane under ``split_max_area_m2`` seen in >= 2 frames that holds two parallel surfaces side by
    side a step apart (two box tops a few millimetres apart in height: each frame sees them within its noise, and the
    one plane through both tilts; :func:`~cnmprep.geometry.planes.scan_split.split_parallel_step` on its sample)."""
    split_max_area_m2: float = 1.5
    """See ``split_steps``: the largest plane (square metres) tested."""
    split_gain: float = 0.25
    """See ``split_steps``: two planes must leave at most this share of one plane's weighted squared residual (the
    best cut of Gaussian noise about one plane leaves 0.36)."""
    split_min_points: int = 24
    """See ``split_steps``: the least sample points of each part."""
    split_max_shared: float = 0.5
    """See ``split_steps``: the largest share of the smaller part's in-plane cells (``voxel_m / 4``) that the other
    part also occupies (side by side, not noise split into two layers)."""
    split_max_gap_m: float = 0.08
    """See ``split_steps``: the largest step (metres) between the parts. A frame's segmenter can fit one plane across a
    flat box 5.5 cm high and the floor beside it, seen at a grazing angle (validation seed 10: tilted 6.9 deg, the
    largest term of that seed's normal error); 2 cm (before) left it whole."""
    split_noise_sigmas: float = 3.0
    """See ``split_steps``: each part's flatness test (the median angle between its normal and those of its patches at
    most ``angle_deg / 2``) allows each patch this many standard deviations of the tilt its points' noise alone gives
    (0: none). The patches of 8 cm of a plane 2.5 m away (noise 8 mm) tilt 4-6 deg from noise alone: the floor part of
    seed 10's step failed at 6.2 deg. With the 8 cm gap and the parts joining the planes they touch
    (:meth:`ScanPlanes._merge_split_parts`), seeds 1-10: seed 10's IoU 0.917 -> 0.937, ids 0.958 -> 0.968, normal
    error mean 0.52 -> 0.03 deg, the other nine unchanged (all seeds: IoU 0.8896 -> 0.8915, normal error 0.298 ->
    0.249 deg)."""
    split_step_f: float = 50.0
    """See ``split_steps``: where no split of the heights passes, a cut across the plane into two parallel planes one
    step apart is taken when its F statistic against one plane (one offset more) is at least this (0: none tried;
    :func:`~cnmprep.geometry.planes.scan_split.split_parallel_step` ``step_f``). Two strips side by side a step apart
    (a shelf board's front edge and a side panel's front 2 cm behind it: an L) fit one plane turned by the step that
    the heights along it do not separate. Seeds 1-30 (docs/scan_planes.md): scan plane normal error mean 0.326 -> 0.287
    deg (seed 27: 0.418 -> 0.230), mean IoU 0.8833 -> 0.8843, recall 0.9327 -> 0.9344; F 15 and 25 cost seed 17
    0.018 of IoU."""
    split_min_step_m: float = 0.01
    """See ``split_step_f``: the least step (metres) between the two planes of a cut across the plane."""
    grow_px: int = 2
    """How far (pixels at 640x480, scaled with the image) from each rendered plane's region unlabelled pixels take the
    plane by distance (:func:`~cnmprep.geometry.planes.labelling.grow_into_boundaries`): the normal gate leaves a
    band along the boundaries unlabelled where the local normals' windows straddle the edge. 0: none."""
    grow_angle_deg: float = 30.0
    """See ``grow_px``: the largest angle between a grown pixel's local normal and the plane's (degrees)."""
    grow_front_sigmas: float = 1.0
    """See ``grow_px``: a grown pixel's point lies at most this many noise widths in front of the plane (toward the
    camera), so that the growth stops at objects lying on it; < 0: no bound."""
    curved_patch_agreement: float = 0.8
    """A kept scan plane loses the voxels whose sample points all lie in patches (two voxels square, in the plane)
    that are curved alike in its earlier and its later views, the cosine of the two halves' quadrics over this
    (:func:`~cnmprep.geometry.planes.curvature.consistent_curved_patches`); 1: off. A curved surface touching the
    plane's extension (a torus beside a box, its outer wall flush with the box's face) lies within the plane's noise
    along a band, with normals within the gate: the frames join the band to the face and the rendering labels it in
    every view. Seeds 1-10: the curved worst frame of seed 3 11.5 -> 0.9 %, the largest over the ten 11.5 -> 4.0 %,
    IoU 0.8948 -> 0.8941; with the real sensor's noise (seeds 4, 5, 8, 9) IoU -0.001 to -0.004 and seed 4's recall
    0.751 -> 0.718; the real 7-Scenes frames: coverage 0.722 -> 0.718 (bent pages and leaflets), the same planes and
    ids. The agreement is what a sensor's noise lacks: correlated over pixels, it bends each view its own way (the
    whole patch's quadric alone also took flat patches on 26 of the real scan's planes, coverage 0.722 -> 0.711)."""
    fill_specks_px: int = 400
    """Regions of unlabelled pixels one rendered plane encloses, of at most this many pixels (at 640x480, scaled with
    the image), take the plane where their points are its inliers by distance, when 90 % of them are
    (:func:`~cnmprep.geometry.planes.filling.fill_enclosed_inliers`); 0: none. The specks the normal gate leaves
    inside a plane where noise tilts the local normals: real sensors' noise is correlated over pixels, and tilts
    them far more than the per-pixel noise model implies. Seeds 1-10: IoU 0.8915 -> 0.8948, recall 0.9405 -> 0.9419,
    every seed the same or better (CNM 0.336 -> 0.340 deg, seed 3's curved worst frame 11.2 -> 11.5 %); with the
    real sensor's noise (:data:`~cnmprep.synth.sequence.CORRELATED_KINECT_NOISE`), seeds 4, 5, 8, 9: IoU +0.011 to
    +0.020; the real 7-Scenes frames: coverage 0.713 -> 0.722, the same planes and ids. About 3.3 ms a 640x480 frame."""
    hole_reach_px: int = 16
    """Sensor holes along the rendered planes, by ray casting: an unlabelled pixel without depth at most this far
    (pixels at 640x480, scaled with the image) from its nearest pixel with depth takes that pixel's plane where its
    ray meets the plane in a voxel the plane occupies
    (:func:`~cnmprep.geometry.planes.filling.fill_holes_along_rays`); 0: none. Validation seeds 4-30: mean IoU
    0.8859 -> 0.9059, recall 0.9384 -> 0.9475 (docs/scan_planes.md)."""
    speck_min_px: int = 30
    """A rendered plane's 4-connected pieces in a frame under this many pixels (at 640x480, scaled with the image's
    area) are dropped before PlaneRCNN's cleaning (:func:`~cnmprep.geometry.planes.labelling.drop_specks`): specks of
    a plane on its neighbours or on clutter, which carry its normal into the CNM where it does not belong and stretch
    its bounding box, so that the width rule drops a thin plane; 0: none. Validation seeds 4-30: IoU 0.9059 ->
    0.9085, CNM 0.370 -> 0.317 deg; with a real sensor's correlated noise recall -0.006 (docs/scan_planes.md)."""
    clean_extent_px: int = 4
    """A rendered plane that PlaneRCNN's cleaning drops on its labels is judged again on its extent
    (:func:`~cnmprep.geometry.planes.cleaning.clean_labels` ``extent``), and kept with its labels if that passes: its
    labels and the unlabelled pixels with depth within this reach (pixels at 640x480, scaled with the image) that
    are its inliers by distance, with local normals within ``clean_extent_angle_deg`` and at most
    ``grow_front_sigmas`` in front of it (0: its labels alone). The normal gate trims a band along every plane's
    boundaries; PlaneRCNN judged the mesh's rendering, which has none, and a thin plane (a board's front, a box's
    side) that the band takes under the width rule's 10 px is otherwise dropped where the GT keeps it. Tuning seeds
    1-3, mean IoU: none 0.9276; reach 2 / 4 / 6 / 8 at 45 deg 0.9328 / 0.9337 / 0.9337 / 0.9335; 6 at 30 deg 0.9285.
    Validation seeds 4-30: IoU 0.9085 -> 0.9121, recall 0.9483 -> 0.9536, thin planes 0.726 -> 0.740, CNM 0.317 ->
    0.320 deg, normal error 0.303 -> 0.313 deg (a box face of seed 25 newly matched, 8.2 deg off; the other rooms
    the same or better); about 6 ms a 640x480 frame, the growth and the second cleaning run in the box of the
    dropped planes (docs/scan_planes.md)."""
    clean_extent_angle_deg: float = 45.0
    """See ``clean_extent_px``: the largest angle (degrees) between an extent pixel's local normal and the plane's."""

    def __post_init__(self) -> None:
        if not 0 < self.angle_deg < 60:
            raise InputError(f"ScanPlaneConfig.angle_deg: expected in (0, 60) degrees, got {self.angle_deg}")
        if not (0 <= self.snap_neighbour_deg < 45 and self.snap_neighbour_chi2 > 0):
            raise InputError("ScanPlaneConfig: expected snap_neighbour_deg in [0, 45) degrees and snap_neighbour_chi2 "
                             f"> 0, got {self.snap_neighbour_deg} and {self.snap_neighbour_chi2}")
        if not (0 <= self.merge_consistent_deg < 90 and self.merge_consistent_f > 0):
            raise InputError("ScanPlaneConfig: expected merge_consistent_deg in [0, 90) degrees and merge_consistent_f "
                             f"> 0, got {self.merge_consistent_deg} and {self.merge_consistent_f}")
        for name in ("snap_deg", "search_snap_deg", "max_normal_bias_deg", "snap_upright_deg", "search_retry_deg",
                     "search_band_recheck_deg", "curvature_store_spread_deg", "search_prefer_constrained_deg"):
            if not 0 <= getattr(self, name) < 45:
                raise InputError(f"ScanPlaneConfig.{name}: expected in [0, 45) degrees, got {getattr(self, name)}")
        for name in ("offset_floor_m", "offset_sigmas", "voxel_m", "noise_coeff", "curvature_max_area_m2",
                     "snap_reference_m2", "snap_chi2", "search_snap_chi2", "split_max_area_m2", "split_max_gap_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"ScanPlaneConfig.{name}: expected > 0, got {getattr(self, name)}")
        m = self.curvature_store_max_frames
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            raise InputError(f"ScanPlaneConfig.curvature_store_max_frames: expected an integer >= 0, got {m!r}")
        if not self.search_max_chi2 > 0:
            raise InputError(f"ScanPlaneConfig.search_max_chi2: expected > 0, got {self.search_max_chi2}")
        if not (self.split_step_f >= 0 and 0 <= self.split_min_step_m <= self.split_max_gap_m):
            raise InputError(f"ScanPlaneConfig.split_step_f, split_min_step_m: expected >= 0 and in [0, "
                             f"split_max_gap_m], got {self.split_step_f} and {self.split_min_step_m}")
        if not 0 < self.search_assign_angle_deg < 90:
            raise InputError("ScanPlaneConfig.search_assign_angle_deg: expected in (0, 90) degrees, got "
                             f"{self.search_assign_angle_deg}")
        if not 0 < self.search_max_normal_deg <= 90:
            raise InputError("ScanPlaneConfig.search_max_normal_deg: expected in (0, 90], got "
                             f"{self.search_max_normal_deg}")
        if not self.split_noise_sigmas >= 0:
            raise InputError(f"ScanPlaneConfig.split_noise_sigmas: expected >= 0, got {self.split_noise_sigmas}")
        if not (0 < self.split_gain < 1 and 0 <= self.split_max_shared <= 1):
            raise InputError("ScanPlaneConfig.split_gain, split_max_shared: expected in (0, 1) and [0, 1], got "
                             f"{self.split_gain}, {self.split_max_shared}")
        if isinstance(self.split_min_points, bool) or not isinstance(self.split_min_points, int) \
                or self.split_min_points < 3:
            raise InputError("ScanPlaneConfig.split_min_points: expected an integer >= 3, got "
                             f"{self.split_min_points!r}")
        if not np.isfinite(self.grow_front_sigmas):
            raise InputError("ScanPlaneConfig.grow_front_sigmas: expected a finite number, got "
                             f"{self.grow_front_sigmas}")
        if not (self.bounding_min_m2 >= 0 and 0 <= self.bounding_max_behind <= 1):
            raise InputError(f"ScanPlaneConfig: expected bounding_min_m2 >= 0 and bounding_max_behind in [0, 1], got "
                             f"{self.bounding_min_m2} and {self.bounding_max_behind}")
        if not 0 < self.grow_angle_deg <= 90:
            raise InputError(f"ScanPlaneConfig.grow_angle_deg: expected in (0, 90] degrees, got {self.grow_angle_deg}")
        if not -1 <= self.curved_patch_agreement <= 1:
            raise InputError(f"ScanPlaneConfig.curved_patch_agreement: expected in [-1, 1], got "
                             f"{self.curved_patch_agreement!r}")
        if not 0 < self.clean_extent_angle_deg <= 90:
            raise InputError("ScanPlaneConfig.clean_extent_angle_deg: expected in (0, 90] degrees, got "
                             f"{self.clean_extent_angle_deg!r}")
        for name in ("grow_px", "fill_specks_px", "hole_reach_px", "speck_min_px", "clean_extent_px",
                     "search_step_faces"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(f"ScanPlaneConfig.{name}: expected an integer >= 0, got {value!r}")
        for name in ("sample_step", "sample_points", "search_per_voxel", "search_min_points", "search_min_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"ScanPlaneConfig.{name}: expected an integer >= 1, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _box_lookup(ijk: np.ndarray, starts: np.ndarray, counts: np.ndarray, lo: np.ndarray, hi: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dense tables of the voxels ``ijk`` (V, 3) int64 that lie in the box ``lo..hi`` (inclusive voxel indices),
    with an empty border cell on every side (where points outside the box are clipped to). Returns ``(origin (3,)
    int64, dims (3,) int64, start (cells,) int, count (cells,) uint)``, cell ``((i - origin_0) dims_1 + j -
    origin_1) dims_2 + k - origin_2``."""
    origin = lo - 1
    dims = hi - lo + 3
    inside = np.all((ijk >= lo) & (ijk <= hi), axis=1)
    rel = ijk[inside] - origin
    lin = (rel[:, 0] * dims[1] + rel[:, 1]) * dims[2] + rel[:, 2]
    cells = int(np.prod(dims))
    start = np.zeros(cells, np.int32 if len(starts) == 0 or starts.max() < 2 ** 31 else np.int64)
    count = np.zeros(cells, np.min_scalar_type(int(counts.max()) if len(counts) else 0))
    start[lin] = starts[inside]
    count[lin] = counts[inside]
    return origin, dims, start, count


WEIGHT_FLOOR_M = 1e-3  # added to the noise sigma of the moments' weights: keeps the nearest points from dominating


_SIN_1_DEG = float(np.sin(np.deg2rad(1.0)))
_CONSISTENT_MIN_SAMPLE = 12  # sample points each plane needs for the consistent merge's test


def _with_neighbours(voxels: np.ndarray) -> np.ndarray:
    """(K,) int64 sorted codes of ``voxels`` (V,) int64 packed codes and of their 26 neighbours: what touches them."""
    return np.unique((voxels[:, None] + NEIGHBOUR_CODES[None, :]).ravel())


def _moment_weights(sigma: np.ndarray) -> np.ndarray:
    """(N,) float64 weights ``1 / (sigma + 1 mm)^2`` of the scan planes' moments and samples, from the points'
    axial noise standard deviation ``sigma`` (N,) in metres."""
    return 1.0 / (sigma + WEIGHT_FLOOR_M) ** 2


def _moment_sigma(weights: np.ndarray) -> np.ndarray:
    """(N,) float64 noise standard deviations (metres) of the points whose :func:`_moment_weights` are ``weights``."""
    return 1.0 / np.sqrt(weights) - WEIGHT_FLOOR_M


def _sample_normals(sample: np.ndarray) -> np.ndarray | None:
    """The (N, 3) world local normals of a scan plane's sample rows (:class:`_Plane` ``sample``), or None when it has
    none (all zero: no normals given, or a plane the search found)."""
    local = sample[:, 4:7]
    return local if np.any(local != 0) else None


class _Plane:
    """One scan plane being accumulated (internal)."""

    __slots__ = ("decimate", "first", "found", "frames", "noise", "normal", "offset", "pixels", "sample", "second",
                 "sign", "voxels", "wsum")

    def __init__(self, sign: np.ndarray) -> None:
        self.sample = np.zeros((0, 9))  # rows (X world, weight, local normal world, inner: 1 inside its frame plane,
        # frame id)
        self.decimate = 1
        self.wsum, self.first, self.second = 0.0, np.zeros(3), np.zeros((3, 3))
        self.noise = np.zeros((3, 3))  # the axial noise's share of ``second`` (fitting.axial_noise_moment)
        self.voxels = np.zeros(0, dtype=np.int64)
        self.frames: list[int] = []
        self.pixels = 0
        self.sign = sign  # orientation of the first observation (normals are oriented along it)
        self.normal, self.offset = sign.copy(), 0.0
        self.found = False  # found by the multi-view search: labelled with the looser normal gate

    def keep(self, rows: np.ndarray, cap: int) -> None:
        """Add sample rows, decimated evenly: every ``decimate``-th row, halving the sample when it is full."""
        self.sample = np.concatenate([self.sample, rows[::self.decimate]])
        while len(self.sample) > cap:
            self.sample = self.sample[::2]
            self.decimate *= 2

    def add(self, wsum: float, first: np.ndarray, second: np.ndarray, noise: np.ndarray, voxels: np.ndarray,
            frame_id: int, pixels: int) -> None:
        self.wsum += wsum
        self.first += first
        self.second += second
        self.noise += noise
        self.voxels = np.union1d(self.voxels, voxels)
        if not self.frames or self.frames[-1] != frame_id:
            self.frames.append(frame_id)
        self.pixels += pixels
        self.refit()

    def absorb(self, other: _Plane) -> None:
        self.wsum += other.wsum
        self.first += other.first
        self.second += other.second
        self.noise += other.noise
        self.voxels = np.union1d(self.voxels, other.voxels)
        self.frames = sorted(set(self.frames) | set(other.frames))
        self.pixels += other.pixels
        self.sample = np.concatenate([self.sample, other.sample])
        self.decimate = max(self.decimate, other.decimate)
        self.found = self.found and other.found  # a plane the frames found keeps their normal gate
        self.refit()

    def structure(self) -> np.ndarray:
        """The second moment less the noise's (3, 3): the moments' covariance of the surface itself."""
        return self.second - self.noise

    def plain(self) -> _Plane:
        """A copy fitted without the noise correction (the drop tests' verdicts: the corrected fit of a strip
        along a cylinder, seen head on, leans toward its local normals)."""
        out = copy.copy(self)
        out.noise = np.zeros((3, 3))
        out.refit()
        return out

    def refit(self) -> None:
        mean = self.first / self.wsum
        n, _ = smallest_eigenpair(self.structure() / self.wsum - np.outer(mean, mean))
        if n @ self.sign < 0:
            n = -n
        self.normal, self.offset = n, float(n @ mean)


class ScanPlanes:
    """Associates the planes of a scan's frames (fed in order with :meth:`observe`) into scan planes.

    Deterministic: the same frames in the same order give the same table and ids.

    Args:
        config: :class:`ScanPlaneConfig`.
        plane_config: the frames' :class:`~cnmprep.geometry.planes.PlaneConfig` (noise threshold, normal angle and
            curvature test of :meth:`label_frame` and :meth:`finish`).
    """

    def __init__(self, config: ScanPlaneConfig | None = None, plane_config: PlaneConfig | None = None) -> None:
        if config is None:
            config = ScanPlaneConfig()
        if not isinstance(config, ScanPlaneConfig):
            raise InputError(f"config: expected a ScanPlaneConfig, got {type(config).__name__}")
        if plane_config is None:
            plane_config = PlaneConfig()
        if not isinstance(plane_config, PlaneConfig):
            raise InputError(f"plane_config: expected a PlaneConfig, got {type(plane_config).__name__}")
        self.config = config
        self.plane_config = plane_config
        self.table: ScanPlaneTable | None = None
        self._index: tuple[np.ndarray, np.ndarray, int] | None = None
        # the index's occupied voxels: codes (ascending), first entry, number of entries, (V, 3) indices, and the
        # dense table of the scan's voxel box (None when larger than LOOKUP_MAX_CELLS)
        self._voxels: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple | None] | None = None
        self._buffers: dict[str, np.ndarray] = {}  # label_frame's workspace
        self._ungated = np.zeros(0, dtype=bool)  # per final plane: found by the search, the looser normal gate
        self._planes: list[_Plane] = []
        self._parent: list[int] = []
        self._store = ResidualStore(config.voxel_m, config.search_per_voxel) if config.search else None
        self._centres: dict[int, np.ndarray] = {}  # camera centre per frame id (orients the planes found)
        self._right_moment = np.zeros((3, 3))  # sum of the observed cameras' x x^T (world), for the vertical
        self._step = 1

    def _root(self, i: int) -> int:
        while self._parent[i] != i:
            self._parent[i] = self._parent[self._parent[i]]
            i = self._parent[i]
        return i

    def observe(self, frame_id: int, labels: np.ndarray, params: np.ndarray, depth: np.ndarray, K: np.ndarray,
                cam_to_world: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Associate one frame's planes.

        Args:
            frame_id: the frame's id (recorded in the planes' frame lists).
            labels: (H, W) int plane ids of the frame, 0 = not planar, 1..p.
            params: (p', 4) float camera-frame rows ``n . X = d`` (p' >= p; only the label count is used).
            depth: (H, W) float metres, 0 = invalid. K: (3, 3) intrinsics in pixels.
            cam_to_world: (4, 4) finite pose.
            normals: optional (H, W, 3) float camera-frame local normals (0 = undefined), for the curvature test.
        Returns:
            (p + 1,) int64: entry l is the provisional scan plane of frame plane l (-1: no usable pixels;
            entry 0 is -1); turn into final ids with the ``remap`` of :meth:`finish`.
        """
        check_array("labels", labels, ndim=2, dtype_kind="iu")
        check_array("depth", depth, shape=tuple(labels.shape), dtype_kind="f")
        check_array("K", K, shape=(3, 3), dtype_kind="fiu")
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="f")
        if not np.all(np.isfinite(cam_to_world)):
            raise InputError("cam_to_world: expected a finite pose, got non-finite values")
        cfg = self.config
        h, w = labels.shape
        num = int(labels.max()) if labels.size else 0
        out = np.full(num + 1, -1, dtype=np.int64)
        step = scaled_length_px(cfg.sample_step, h * w)
        self._step = step
        lab = np.asarray(labels[::step, ::step]).ravel()
        z = np.asarray(depth[::step, ::step], dtype=np.float64).ravel()
        k = np.asarray(K, dtype=np.float64)
        rot, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        sw = -(-w // step)

        def world(index: np.ndarray, zi: np.ndarray) -> np.ndarray:
            rows, cols = np.divmod(index, sw)
            cam = np.empty((3, len(zi)))
            np.multiply((cols * step - k[0, 2]) / k[0, 0], zi, out=cam[0])
            np.multiply((rows * step - k[1, 2]) / k[1, 1], zi, out=cam[1])
            cam[2] = zi
            out = rot @ cam  # (3, 3) @ (3, N), as label_frame
            out += t[:, None]
            return out.T

        valid_z = (z > 0) & np.isfinite(z)
        self._centres.setdefault(int(frame_id), np.asarray(t, np.float64).copy())
        self._right_moment += np.outer(rot[:, 0], rot[:, 0])
        if normals is not None:
            check_array("normals", normals, shape=(h, w, 3), dtype_kind="f")
        if self._store is not None:  # the points no frame plane explains, for the multi-view search
            rest = np.flatnonzero(valid_z & (lab == 0))
            rest_n = (np.zeros((len(rest), 3)) if normals is None else
                      np.asarray(normals[::step, ::step], dtype=np.float64).reshape(-1, 3)[rest] @ rot.T)
            self._store.add(world(rest, z[rest]), depth_sigma(z[rest], cfg.noise_coeff), rest_n, rest, int(frame_id))
        if num == 0:
            return out
        use = (lab > 0) & valid_z
        pts = world(np.flatnonzero(use), z[use])
        z, lab = z[use], lab[use].astype(np.int64)
        if normals is not None:
            nrm = np.asarray(normals[::step, ::step], dtype=np.float64).reshape(-1, 3)[use] @ rot.T
        else:
            nrm = np.zeros_like(pts)
        # which points lie inside their frame plane (PlaneConfig.curvature_normal_margin): the curvature test's
        # normal test must not read a thin strip's borders, bent by windows reaching across them, as a turn
        inner = label_interior(labels[::step, ::step], self.plane_config.curvature_normal_margin).ravel()[use]
        noise_sd = depth_sigma(z, cfg.noise_coeff)
        weight = _moment_weights(noise_sd)
        order = np.argsort(lab, kind="stable")
        bounds = np.searchsorted(lab[order], np.arange(1, num + 2))
        cos_max = np.cos(np.deg2rad(cfg.angle_deg))
        for label in range(1, num + 1):
            idx = order[bounds[label - 1]:bounds[label]]
            if len(idx) < 3:
                continue
            p, wt = pts[idx], weight[idx]
            wsum, first, second = point_moments(p, wt)
            noise = (axial_noise_moment((p - t) / z[idx, None], wt, noise_sd[idx]) if cfg.noise_debias
                     else np.zeros((3, 3)))
            mean = first / wsum
            n, _ = smallest_eigenpair(second / wsum - np.outer(mean, mean))
            if n @ (t - mean) < 0:
                n = -n
            # standard error of the centroid along the normal under the noise model (axial noise ~ normal)
            centroid_err = float(np.sqrt(1.0 / wsum))
            tol = max(cfg.offset_floor_m, cfg.offset_sigmas * centroid_err)
            voxels = np.unique(pack_voxels(p, cfg.voxel_m))
            near = None  # the voxels and their neighbours, once a plane passes the cheaper tests
            matches: list[tuple[float, int]] = []
            for j in range(len(self._planes)):
                if self._parent[j] != j:
                    continue
                plane = self._planes[j]
                if plane.normal @ n < cos_max:
                    continue
                distance = abs(float(plane.normal @ mean) - plane.offset)
                if distance > tol:
                    continue
                if near is None:
                    near = _with_neighbours(voxels)
                if not np.isin(near, plane.voxels, assume_unique=True).any():
                    continue
                matches.append((distance, j))
            if not matches:
                self._planes.append(_Plane(n))
                self._parent.append(len(self._parent))
                target = len(self._planes) - 1
            else:
                matches.sort()
                target = matches[0][1]
                for _, j in matches[1:]:  # the frame plane bridges them: joined only if they are coplanar themselves
                    if self._coplanar(self._planes[target], self._planes[j], cos_max):
                        self._planes[target].absorb(self._planes[j])
                        self._parent[j] = target
            self._planes[target].add(wsum, first, second, noise, voxels, int(frame_id), len(idx) * step * step)
            self._planes[target].keep(np.concatenate([p, wt[:, None], nrm[idx], inner[idx, None],
                                                      np.full((len(idx), 1), float(frame_id))], axis=1),
                                      cfg.sample_points)
            out[label] = target
        return out

    def _coplanar(self, a: _Plane, b: _Plane, cos_max: float) -> bool:
        """Whether scan planes ``a`` and ``b`` may be joined: normals within ``angle_deg`` (``cos_max``, its cosine)
        and ``b``'s centroid within ``offset_floor_m`` of ``a``."""
        if a.normal @ b.normal < cos_max:
            return False
        return abs(float(a.normal @ (b.first / b.wsum)) - a.offset) <= self.config.offset_floor_m

    def _join_touching(self, candidates: list[int] | None, joinable: Callable[[_Plane, _Plane], bool],
                       confirm: Callable[[_Plane, _Plane], bool] | None = None) -> None:
        """Join the scan planes among ``candidates`` (None: all) that pass ``joinable`` and touch (voxels adjacent),
        then ``confirm`` (a costlier test, after the touching one), each root with the later ones, in a fixed order
        until none is left (frames see a plane piecewise: the pieces meet only later)."""
        changed = True
        while changed:
            changed = False
            pool = range(len(self._planes)) if candidates is None else sorted(set(candidates))
            roots = [i for i in pool if self._parent[i] == i]
            for a in roots:
                if self._parent[a] != a:
                    continue
                pa = self._planes[a]
                near = None
                for b in roots:
                    if b <= a or self._parent[b] != b:
                        continue
                    pb = self._planes[b]
                    if not joinable(pa, pb):
                        continue
                    if near is None:
                        near = _with_neighbours(pa.voxels)
                    if np.isin(pb.voxels, near).any() and (confirm is None or confirm(pa, pb)):
                        pa.absorb(pb)
                        self._parent[b] = a
                        near = None
                        changed = True

    def _merge_touching(self, among: list[int] | None = None) -> None:
        """Join scan planes that grew until they touch, coplanar within the tolerances (:meth:`_coplanar`); ``among``:
        only these roots."""
        cos_max = np.cos(np.deg2rad(self.config.angle_deg))
        self._join_touching(among, lambda a, b: self._coplanar(a, b, cos_max))

    def _merge_consistent(self, kept: list[int]) -> list[int]:
        """Join kept scan planes that touch, their normals within ``merge_consistent_deg``, whose samples lie on one
        plane (:func:`~cnmprep.geometry.planes.fitting.coplanarity_f` at most ``merge_consistent_f``). Returns the
        kept roots after the joins, sorted."""
        cfg = self.config
        cos_max = np.cos(np.deg2rad(cfg.merge_consistent_deg))

        def joinable(a: _Plane, b: _Plane) -> bool:
            return (len(a.sample) >= _CONSISTENT_MIN_SAMPLE and len(b.sample) >= _CONSISTENT_MIN_SAMPLE
                    and a.normal @ b.normal >= cos_max)

        def consistent(a: _Plane, b: _Plane) -> bool:
            return coplanarity_f(a.sample[:, :3], a.sample[:, 3], b.sample[:, :3], b.sample[:, 3]) \
                <= cfg.merge_consistent_f

        self._join_touching(kept, joinable, consistent)
        return sorted({self._root(r) for r in kept})

    def _merge_bounding(self) -> None:
        """Join the scan planes coplanar with a large plane that bounds the scan's points (the touching merge's test,
        touching or not): no point observed behind it beyond the noise (a floor, a wall, a ceiling). An object standing
        on the floor or in front of a wall cuts its views into pieces that may never meet, yet with nothing seen
        through it they are one surface; coplanar box tops of two tables are not (the floor lies behind them)."""
        cfg, pc = self.config, self.plane_config
        if cfg.bounding_min_m2 <= 0:
            return
        roots = [i for i in range(len(self._planes)) if self._parent[i] == i]
        parts = [self._planes[r].sample for r in roots if len(self._planes[r].sample)]
        if not parts:
            return
        sample = np.concatenate(parts)
        pts, sigma = sample[:, :3], _moment_sigma(sample[:, 3])
        if self._store is not None and len(self._store):
            pts = np.concatenate([pts, self._store.rows[:, :3]])
            sigma = np.concatenate([sigma, self._store.rows[:, 3]])
        tol = pc.inlier_threshold(sigma)
        cos_max = np.cos(np.deg2rad(cfg.angle_deg))
        large = [(area, r) for r in roots if (area := self._area(self._planes[r])[0]) >= cfg.bounding_min_m2]
        for _, a in sorted(large, key=lambda x: (-x[0], x[1])):
            if self._parent[a] != a:
                continue
            plane = self._planes[a]
            if np.count_nonzero(pts @ plane.normal - plane.offset < -tol) > cfg.bounding_max_behind * len(pts):
                continue
            for b in roots:
                if b != a and self._parent[b] == b and self._coplanar(plane, self._planes[b], cos_max):
                    plane.absorb(self._planes[b])
                    self._parent[b] = a

    def _curved(self, plane: _Plane, e1: np.ndarray, e2: np.ndarray, store: tuple | None = None) -> bool:
        """:func:`~cnmprep.geometry.planes.curvature.is_curved_region` on the plane's sample (patches of two
        voxels) together with the stored unexplained points (``store``: codes, rows) that its rendering would label
        (in its voxels, within the noise threshold, local normal within ``normal_angle_deg``; chosen again around
        the plane refitted on the sample and them): a strip along a large cylinder that one frame's segmenter took
        for a plane is flat within the noise in that frame, but the other views' points it would take in span the
        arc."""
        sample = plane.sample
        if store is not None:
            codes, rows = store  # codes ascending: each voxel's points are one run
            lo, hi = np.searchsorted(codes, plane.voxels, "left"), np.searchsorted(codes, plane.voxels, "right")
            runs = hi - lo
            inside = np.repeat(lo - np.cumsum(runs) + runs, runs) + np.arange(int(runs.sum()))
            pts, sigma, local = rows[inside, :3], rows[inside, 3], rows[inside, 5:8]
            pc = self.plane_config

            def labelled(normal: np.ndarray, offset: float) -> np.ndarray:
                return ((np.abs(pts @ normal - offset) <= pc.inlier_threshold(sigma))
                        & (np.abs(local @ normal) >= np.cos(np.deg2rad(pc.normal_angle_deg))))

            near = labelled(plane.normal, plane.offset)
            if near.any():  # chosen again around the plane refitted on them too: a fit from one view a degree off
                # cuts a flat face's other views at a slant, and the cut reads as a bend
                refit, offset, _ = plane_from_moments(*point_moments(
                    np.concatenate([sample[:, :3], pts[near]]),
                    np.concatenate([sample[:, 3], _moment_weights(sigma[near])])))
                near = labelled(refit, offset)
            if near.any():
                sample = np.concatenate([sample, np.concatenate(
                    [pts[near], _moment_weights(sigma[near])[:, None], local[near], np.ones((near.sum(), 1)),
                     rows[inside, 4][near, None]], axis=1)])
        local = _sample_normals(sample)
        return is_curved_region(sample[:, :3], sample[:, 3], plane.normal, self.plane_config, local, e1, e2,
                                2 * self.config.voxel_m, sample[:, 7] > 0)

    def _prune_curved_patches(self, plane: _Plane) -> bool:
        """Drop from the plane's voxels those whose sample points all lie in patches curved alike in all views
        (:func:`~cnmprep.geometry.planes.curvature.consistent_curved_patches`, ``curved_patch_agreement``). Returns
        whether any was dropped."""
        sample = plane.sample
        e1, e2 = self._in_plane_axes(plane.normal)
        curved = consistent_curved_patches(sample[:, :3], sample[:, 3], sample[:, 8], plane.normal, e1, e2,
                                           2 * self.config.voxel_m, self.plane_config,
                                           self.config.curved_patch_agreement)
        if not curved.any():
            return False
        codes = pack_voxels(sample[:, :3], self.config.voxel_m)
        before = len(plane.voxels)
        plane.voxels = np.setdiff1d(plane.voxels, np.setdiff1d(codes[curved], codes[~curved]))
        return len(plane.voxels) < before

    @staticmethod
    def _normal_bias_deg(plane: _Plane) -> float:
        """Angle (degrees) between the plane's normal and the weighted mean of its sample's local normals (0 without
        local normals)."""
        mean = mean_oriented_normal(plane.sample[:, 4:7], plane.sample[:, 3], plane.normal)
        return 0.0 if mean is None else float(np.degrees(np.arccos(min(1.0, abs(float(mean @ plane.normal))))))

    def _store_tests(self, plane: _Plane) -> bool:
        """Whether the curvature test of ``plane`` takes the store's points (``curvature_store_max_frames``,
        ``curvature_store_spread_deg``): seen in few frames, and its sample's local normals spread from its normal."""
        cfg = self.config
        if 0 < cfg.curvature_store_max_frames < len(plane.frames):
            return False
        if cfg.curvature_store_spread_deg <= 0:
            return True
        spread = median_normal_angle_deg(plane.sample[:, 4:7], plane.normal)
        return spread is not None and spread >= cfg.curvature_store_spread_deg

    @staticmethod
    def _in_plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Two unit in-plane axes (3,) of a plane of unit ``normal`` (3,): the cells of :meth:`_area` and the
        patches of :meth:`_prune_curved_patches`."""
        e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        return e1, np.cross(normal, e1)

    def _area(self, plane: _Plane) -> tuple[float, np.ndarray, np.ndarray]:
        """The plane's area (its occupied ``voxel_m`` cells in the plane, square metres) and in-plane axes."""
        cell = self.config.voxel_m
        centres = (unpack_voxels(plane.voxels) + 0.5) * cell
        e1, e2 = self._in_plane_axes(plane.normal)
        return len(np.unique(in_plane_cells(centres, e1, e2, cell))) * cell * cell, e1, e2

    def _search(self, store: ResidualStore, kept: list[int], areas: dict[int, float]) -> list[int]:
        """The multi-view search (:func:`~cnmprep.geometry.planes.scan_search.search_planes`) on the stored points
        that no kept scan plane occupying their voxel explains (by distance); the planes found are appended as scan
        planes labelled with the looser normal gate. Returns their indices."""
        cfg, pc = self.config, self.plane_config
        pts, sigma, frames = store.rows[:, :3], store.rows[:, 3], store.rows[:, 4].astype(np.int64)
        thresh = pc.inlier_threshold(sigma)
        explained = np.zeros(len(pts), bool)
        for r in kept:
            plane = self._planes[r]
            inside = np.isin(store.codes, plane.voxels)
            explained[inside] |= np.abs(pts[inside] @ plane.normal - plane.offset) <= thresh[inside]
        rest = np.flatnonzero(~explained)
        found = search_planes(pts[rest], sigma[rest], frames[rest], store.rows[rest, 5:], cfg.voxel_m, pc,
                              min_points=cfg.search_min_points,
                              min_frames=cfg.search_min_frames, max_chi2=cfg.search_max_chi2,
                              max_normal_deg=cfg.search_max_normal_deg,
                              references=self._snap_references(kept, areas), retry_deg=cfg.search_retry_deg,
                              band_recheck_deg=cfg.search_band_recheck_deg,
                              prefer_constrained_deg=cfg.search_prefer_constrained_deg,
                              step_faces=cfg.search_step_faces)
        new = []
        for f in found:
            members = rest[f.members]
            seen, view = np.unique(frames[members], return_inverse=True)
            centres = np.array([self._centres[int(i)] for i in seen])  # per frame seen
            centre = centres[0]
            mean = f.first / f.wsum
            sign = f.normal if f.normal @ (centre - mean) >= 0 else -f.normal
            plane = _Plane(sign)
            plane.wsum, plane.first, plane.second = f.wsum, f.first.copy(), f.second.copy()
            weights = _moment_weights(sigma[members])
            if cfg.noise_debias:  # the rays from the views' centres; z from sigma = noise_coeff z^2
                z = np.sqrt(sigma[members] / cfg.noise_coeff)
                plane.noise = axial_noise_moment((pts[members] - centres[view]) / z[:, None], weights,
                                                 sigma[members])
            plane.voxels = np.unique(store.codes[members])
            plane.frames = [int(x) for x in seen]
            plane.pixels = len(members) * self._step * self._step
            plane.found = True
            plane.refit()
            plane.keep(np.concatenate([pts[members], weights[:, None], np.zeros((len(members), 3)),
                                       np.ones((len(members), 1)), frames[members, None].astype(np.float64)],
                                      axis=1), cfg.sample_points)
            self._planes.append(plane)
            self._parent.append(len(self._parent))
            new.append(len(self._planes) - 1)
        return new

    def _split_step(self, r: int) -> int | None:
        """Split scan plane ``r`` in two (``split_steps``): each part takes the moments of its sample points (scaled to
        the plane's total weight), the voxels its points occupy plus those without a sample point (both parts),
        and its share of the pixels. Returns the new part's index, or None."""
        cfg = self.config
        plane = self._planes[r]
        if len(plane.frames) < 2:
            return None
        sample = plane.sample
        x, w = sample[:, :3], sample[:, 3]
        local = _sample_normals(sample)
        split = split_parallel_step(x, w, local, min_points=cfg.split_min_points, gain=cfg.split_gain,
                                    max_angle_deg=cfg.angle_deg, cell_m=cfg.voxel_m / 4,
                                    max_shared=cfg.split_max_shared, max_gap_m=cfg.split_max_gap_m,
                                    noise_sigmas=cfg.split_noise_sigmas, step_f=cfg.split_step_f,
                                    min_step_m=cfg.split_min_step_m)
        if split is None:
            return None
        side = split.side
        voxels_a = np.unique(pack_voxels(x[~side], cfg.voxel_m))
        voxels_b = np.unique(pack_voxels(x[side], cfg.voxel_m))
        rest = np.setdiff1d(plane.voxels, np.union1d(voxels_a, voxels_b), assume_unique=True)
        other = _Plane(plane.sign)
        other.frames, other.found, other.decimate = list(plane.frames), plane.found, plane.decimate
        scale = plane.wsum / w.sum()
        noise_per_weight = plane.noise / plane.wsum
        for target, part, voxels in ((other, side, voxels_b), (plane, ~side, voxels_a)):
            weights, points = w[part] * scale, x[part]
            target.wsum, target.first, target.second = point_moments(points, weights)
            target.noise = noise_per_weight * target.wsum
            target.voxels = np.union1d(voxels, rest)
        other.pixels = int(round(plane.pixels * side.mean()))
        plane.pixels -= other.pixels
        other.sample, plane.sample = sample[side], sample[~side]
        plane.refit()
        other.refit()
        self._planes.append(other)
        self._parent.append(len(self._parent))
        return len(self._planes) - 1

    def _merge_split_parts(self, kept: list[int], split: list[tuple[int, int]]) -> list[int]:
        """After the step splits (``split``: (plane, new part) pairs), each part joins the kept planes it touches and is
        coplanar with (the touching merge), never its sibling nor another split's part: the floor beside a flat box
        that a frame's plane took in with the box's top is the floor plane. Returns the kept roots, ascending."""
        members = {i for pair in split for i in pair}
        others = [r for r in kept if r not in members]
        for part in sorted(members):
            self._merge_touching([part] + [r for r in others if self._parent[r] == r])
            root = self._root(part)  # a plane that took a part is closed to the others (its sibling among them)
            others = [r for r in others if r != root]
        return sorted({self._root(i) for i in kept + [part for _, part in split]})

    def _snap_references(self, kept: list[int], areas: dict[int, float]) -> np.ndarray | None:
        """(R, 3) the normals the snaps constrain to: the large planes' (``snap_reference_m2``), or only the one of
        them along the scan's vertical (``snap_upright_deg``); None without a large plane."""
        cfg = self.config
        refs = [r for r in kept if areas[r] >= cfg.snap_reference_m2]
        if not refs:
            return None
        references = np.array([self._planes[r].normal for r in refs])
        up = upright_axis(self._right_moment) if cfg.snap_upright_deg > 0 else None
        if up is not None:  # the vertical's plane alone: horizontal faces and vertical ones at any yaw
            cos = np.abs(references @ up)
            if cos.max() >= np.cos(np.deg2rad(cfg.snap_upright_deg)):
                references = references[[int(np.argmax(cos))]]
        return references

    def _snap(self, kept: list[int], areas: dict[int, float]) -> None:
        """Small scan planes take the normal parallel or perpendicular to a large one where their fit allows it
        (:func:`~cnmprep.geometry.planes.fitting.snap_normal`): the search's within ``search_snap_deg``, the
        others within ``snap_deg``."""
        cfg = self.config
        references = self._snap_references(kept, areas)
        if references is None:
            return
        for r in kept:
            if areas[r] >= cfg.snap_reference_m2:
                continue
            plane = self._planes[r]
            deg, chi2 = ((cfg.search_snap_deg, cfg.search_snap_chi2) if plane.found and cfg.search_snap_deg > 0
                         else (cfg.snap_deg, cfg.snap_chi2))
            if deg <= 0:
                continue
            n = snap_normal(plane.wsum, plane.first, plane.structure(), plane.normal, references, deg,
                            chi2 * 9.21 / 6.63, chi2)
            plane.normal, plane.offset = n, float(n @ plane.first / plane.wsum)
        if cfg.snap_neighbour_deg > 0 and len(references) == 1:  # the upright reference (or the one large plane)
            self._snap_neighbours(kept, areas, references[0])

    def _snap_neighbours(self, kept: list[int], areas: dict[int, float], up: np.ndarray) -> None:
        """Small vertical scan planes (within 1 deg of perpendicular to the upright snap's reference) take the yaw
        perpendicular to a vertical scan plane they touch, more than 45 deg from them, when their normal is within
        ``snap_neighbour_deg`` of it and their fit allows it (``snap_neighbour_chi2``;
        :func:`~cnmprep.geometry.planes.fitting.snap_normal`, the parallel case on ``up x m``); ``up`` (3,) unit, the
        upright snap's reference."""
        cfg = self.config
        vertical = [r for r in kept if abs(self._planes[r].normal @ up) < _SIN_1_DEG]
        cos_apart = np.cos(np.deg2rad(45.0))
        for r in vertical:
            if areas[r] >= cfg.snap_reference_m2:
                continue
            plane = self._planes[r]
            near = _with_neighbours(plane.voxels)
            sides = []
            for q in vertical:
                m = self._planes[q].normal
                if q != r and abs(m @ plane.normal) <= cos_apart and np.isin(self._planes[q].voxels, near).any():
                    side = np.cross(up, m)
                    sides.append(side / np.linalg.norm(side))
            if sides:  # the perpendicular case (limit -1) never: it would undo the upright snap
                n = snap_normal(plane.wsum, plane.first, plane.structure(), plane.normal, np.array(sides),
                                cfg.snap_neighbour_deg, cfg.snap_neighbour_chi2, -1.0)
                plane.normal, plane.offset = n, float(n @ plane.first / plane.wsum)

    def finish(self) -> tuple[ScanPlaneTable, np.ndarray]:
        """The scan's plane table and ``remap`` (M,) int64: provisional scan plane -> final id 1..P, or 0 for a
        plane dropped as curved (index with the output of :meth:`observe`: ``remap[x] if x >= 0 else 0``)."""
        self._merge_touching()
        self._merge_bounding()
        cfg = self.config
        roots = sorted({self._root(i) for i in range(len(self._planes))})
        store = (self._store.codes, self._store.rows) if cfg.curvature_store and self._store is not None else None
        areas, kept = {}, []
        for r in roots:
            plane = self._planes[r]
            tested = plane.plain() if plane.noise.any() else plane
            area, e1, e2 = self._area(tested)
            small = area < cfg.curvature_max_area_m2
            use_store = store if store is not None and small and self._store_tests(plane) else None
            if small and (
                    self._curved(tested, e1, e2, use_store)
                    or 0 < cfg.max_normal_bias_deg < self._normal_bias_deg(tested)):  # a staircase, not a plane
                continue
            areas[r] = area if tested is plane else self._area(plane)[0]
            kept.append(r)
        if self._store is not None and len(self._store):
            new = self._search(self._store, kept, areas)
            if new:
                self._merge_touching(kept + new)
                kept = sorted({self._root(i) for i in kept + new})
                areas = {r: self._area(self._planes[r])[0] for r in kept}
        if cfg.merge_consistent_deg > 0:
            kept = self._merge_consistent(kept)
            areas = {r: self._area(self._planes[r])[0] for r in kept}
        if cfg.split_steps:
            split = [(r, part) for r in list(kept) if areas[r] < cfg.split_max_area_m2
                     for part in [self._split_step(r)] if part is not None]
            if split:
                kept = self._merge_split_parts(kept, split)
                areas = {r: self._area(self._planes[r])[0] for r in kept}
        if cfg.snap_deg > 0 or cfg.search_snap_deg > 0:
            self._snap(kept, areas)
        if cfg.curved_patch_agreement < 1:
            for r in kept:
                if self._prune_curved_patches(self._planes[r]):
                    areas[r] = self._area(self._planes[r])[0]
        pixels = np.array([self._planes[r].pixels for r in kept], dtype=np.int64)
        order = np.argsort(-pixels, kind="stable")
        final = {kept[o]: rank + 1 for rank, o in enumerate(order)}
        remap = np.array([final.get(self._root(i), 0) for i in range(len(self._planes))], dtype=np.int64)
        planes, frames, codes, ids = [], [], [], []
        self._ungated = np.array([self._planes[kept[o]].found for o in order], dtype=bool)
        for rank, o in enumerate(order):
            plane = self._planes[kept[o]]
            planes.append([*plane.normal, -plane.offset])
            frames.append(np.asarray(plane.frames, dtype=np.int64))
            codes.append(plane.voxels)
            ids.append(np.full(len(plane.voxels), rank + 1, dtype=np.int64))
        table = ScanPlaneTable(planes=np.asarray(planes, dtype=np.float64).reshape(-1, 4),
                               area_m2=np.asarray([areas[kept[o]] for o in order], dtype=np.float64),
                               pixels=pixels[order], frames=frames)
        codes_all = np.concatenate(codes) if codes else np.zeros(0, np.int64)
        ids_all = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        by_code = np.lexsort((ids_all, codes_all))
        codes_all, ids_all = codes_all[by_code], ids_all[by_code]
        run = int(np.max(np.unique(codes_all, return_counts=True)[1])) if len(codes_all) else 0
        self._index = (codes_all, ids_all, run)
        self._voxels = self._voxel_lookup(codes_all)
        self.table = table
        return table, remap

    @staticmethod
    def _voxel_lookup(codes_all: np.ndarray) -> tuple:
        """The occupied voxels of the sorted index ``codes_all`` and, when their box is small enough, its dense
        table (``_voxels``)."""
        voxels, starts, counts = np.unique(codes_all, return_index=True, return_counts=True)
        ijk = unpack_voxels(voxels)
        lookup = None
        if len(voxels):
            lo, hi = ijk.min(axis=0), ijk.max(axis=0)
            if np.prod((hi - lo + 3).astype(np.float64)) <= LOOKUP_MAX_CELLS:
                lookup = _box_lookup(ijk, starts, counts, lo, hi)
        return voxels, starts, counts, ijk, lookup

    def label_frame(self, depth: np.ndarray, normals: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray
                    ) -> np.ndarray:
        """The scan planes rendered into one frame and reconciled with its depth (after :meth:`finish`).

        A pixel with valid depth and local normal takes the scan plane, among those occupying its voxel, that
        its point is an inlier of (distance within ``inlier_sigmas * sigma(z) + inlier_floor_m`` and local normal
        within ``normal_angle_deg`` of the plane's, as the frames' plane search; the looser ``assign_angle_deg``
        labels the tops of rings and spheres planar), the nearest in units of the
        threshold; the measured point lies on the first surface its ray hits, so the plane is the one seen.

        Args:
            depth: (H, W) float metres (0 = invalid); normals: (H, W, 3) float camera-frame unit normals facing
                the camera (0 = undefined); K: (3, 3); cam_to_world: (4, 4) finite pose.
        Returns:
            (H, W) int32 scan plane ids, 0 = none.
        """
        if self._index is None or self.table is None:
            raise InputError("label_frame: call finish() first")
        check_array("depth", depth, ndim=2, dtype_kind="f")
        h, w = depth.shape
        check_array("normals", normals, shape=(h, w, 3), dtype_kind="f")
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="f")
        codes_all, ids_all, run = self._index
        out = np.zeros((h, w), dtype=np.int32)
        n = h * w
        ws = self._workspace(n)
        flat_depth = np.asarray(depth).ravel()
        flat_normals = np.asarray(normals).reshape(-1, 3)
        nx, ny, nz = flat_normals[:, 0], flat_normals[:, 1], flat_normals[:, 2]
        valid, flag = ws["valid"], ws["flag"]
        np.not_equal(nx, 0, out=valid)  # any component of the normal non-zero, column by column
        valid |= np.not_equal(ny, 0, out=flag)
        valid |= np.not_equal(nz, 0, out=flag)
        valid &= np.greater(flat_depth, 0, out=flag)
        valid &= np.isfinite(flat_depth, out=flag)
        if run == 0 or not valid.any():
            return out
        # every pixel in float64, as rows of (3, H*W) (pixels without depth or normal at z = 0, masked below)
        k = np.asarray(K, dtype=np.float64)
        z = ws["z"]
        z.fill(0.0)
        np.copyto(z, flat_depth, where=valid)
        cam, pts = ws["cam"], ws["pts"]
        image = cam.reshape(3, h, w)
        np.multiply((np.arange(w) - k[0, 2]) / k[0, 0], z.reshape(h, w), out=image[0])
        np.multiply(((np.arange(h) - k[1, 2]) / k[1, 1])[:, None], z.reshape(h, w), out=image[1])
        image[2] = z.reshape(h, w)
        np.matmul(cam_to_world[:3, :3], cam, out=pts)  # (3, 3) @ (3, N): rows x, y, z of the world points
        pts += cam_to_world[:3, 3, None]
        cell = np.divide(pts, self.config.voxel_m, out=cam)
        np.floor(cell, out=cell)
        start, count = self._occupied(cell, valid, ws)
        pc = self.plane_config
        thresh = depth_sigma(z, pc.noise_coeff, out=z)  # inlier_sigmas sigma(z) + inlier_floor_m, in place
        thresh *= pc.inlier_sigmas
        thresh += pc.inlier_floor_m
        cos_max = np.cos(np.deg2rad(pc.normal_angle_deg))
        cos_loose = np.cos(np.deg2rad(self.config.search_assign_angle_deg))  # planes found by the search
        # per entry of the index (voxel, plane), column by column: the loop gathers scalars, not rows
        rows = ids_all - 1
        world = self.table.planes[rows]
        wx, wy, wz, wd = (np.ascontiguousarray(world[:, c]) for c in range(4))
        cam_planes = self.table.in_camera(cam_to_world)[rows]
        cx, cy, cz = (np.ascontiguousarray(cam_planes[:, c]) for c in range(3))
        cos_min = np.where(self._ungated, cos_loose, cos_max)[rows]
        px, py, pz = pts
        flat_out = out.ravel()
        # the entries of a voxel are consecutive in codes_all (ids ascending): offset o tries every pixel's o-th
        # candidate; a pixel takes a candidate that passes both gates and is nearer than its best so far (ties:
        # the smaller id). Offset 0 on every pixel, dense (most have a candidate), into the workspace's buffers;
        # the others on the pixels with more candidates.
        cost, part, cos = cam  # the voxel indices are spent: their rows are the buffers of offset 0
        take = ws["flag"]
        np.multiply(px, np.take(wx, start, out=part, mode="clip"), out=cost)
        cost += np.multiply(py, np.take(wy, start, out=part, mode="clip"), out=part)
        cost += np.multiply(pz, np.take(wz, start, out=part, mode="clip"), out=part)
        cost += np.take(wd, start, out=part, mode="clip")
        np.abs(cost, out=cost)
        cost /= thresh
        np.multiply(nx, np.take(cx, start, out=part, mode="clip"), out=cos)
        cos += np.multiply(ny, np.take(cy, start, out=part, mode="clip"), out=part)
        cos += np.multiply(nz, np.take(cz, start, out=part, mode="clip"), out=part)
        np.greater_equal(cos, np.take(cos_min, start, out=part, mode="clip"), out=take)
        take &= np.less_equal(cost, 1.0, out=valid)
        take &= np.greater(count, 0, out=valid)
        np.copyto(flat_out, np.take(ids_all, start, out=ws["index"], mode="clip"), where=take, casting="unsafe")
        best_cost = cost  # meaningful where a plane was taken (the later offsets compare only there)
        taken = take
        active = None
        for offset in range(1, run):
            active = np.flatnonzero(count > offset) if active is None else active[count[active] > offset]
            if len(active) == 0:
                break
            entry = start[active] + offset
            cost = px[active] * wx[entry]
            cost += py[active] * wy[entry]
            cost += pz[active] * wz[entry]
            cost += wd[entry]
            np.abs(cost, out=cost)
            cost /= thresh[active]
            near = cost <= 1.0
            near &= ~taken[active] | (cost < best_cost[active])
            hit = np.flatnonzero(near)  # the normal gate only where the distance passes
            pix, entry = active[hit], entry[hit]
            cos = nx[pix] * cx[entry]
            cos += ny[pix] * cy[entry]
            cos += nz[pix] * cz[entry]
            agree = cos >= cos_min[entry]
            pix = pix[agree]
            flat_out[pix] = ids_all[entry[agree]]
            best_cost[pix] = cost[hit[agree]]
            taken[pix] = True
        return out

    def covers(self, points: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Whether scan plane ``ids[i]`` occupies the voxel of world point ``points[i]`` (after :meth:`finish`):
        where :meth:`label_frame` would try it. ``points`` (M, 3) float world metres, ``ids`` (M,) int table ids
        (1..P); returns (M,) bool."""
        if self._index is None:
            raise InputError("covers: call finish() first")
        check_array("points", points, ndim=2, dtype_kind="f")
        if points.shape[1] != 3:
            raise InputError(f"points: expected shape (M, 3), got {points.shape}")
        check_array("ids", ids, shape=(len(points),), dtype_kind="iu")
        codes_all, ids_all, run = self._index
        out = np.zeros(len(points), dtype=bool)
        if run == 0 or len(points) == 0:
            return out
        points = np.asarray(points, np.float64)
        codable = np.all(np.abs(points) < (VOXEL_BIAS - 1) * self.config.voxel_m, axis=1)  # else the codes wrap
        codes = pack_voxels(np.where(codable[:, None], points, 0.0), self.config.voxel_m)
        first = np.searchsorted(codes_all, codes)
        for offset in range(run):  # the entries of a voxel are consecutive in codes_all
            entry = np.minimum(first + offset, len(codes_all) - 1)
            out |= (codes_all[entry] == codes) & (ids_all[entry] == ids)
        return out & codable

    def _workspace(self, n: int) -> dict[str, np.ndarray]:
        """The buffers of :meth:`label_frame` for frames of ``n`` pixels, kept between frames (74 bytes a pixel:
        23 MB at 640x480): fresh large arrays cost their page faults on every frame."""
        ws = self._buffers
        if "z" not in ws or len(ws["z"]) != n:
            ws.clear()
            ws.update(cam=np.empty((3, n)), pts=np.empty((3, n)), z=np.empty(n), index=np.empty(n, np.intp),
                      start=np.empty(n, np.intp), valid=np.empty(n, bool), flag=np.empty(n, bool))
        return ws

    def _occupied(self, cell: np.ndarray, valid: np.ndarray, ws: dict[str, np.ndarray]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Where the pixels' voxels are in the index: ``cell`` (3, N) float voxel indices of the pixels' points
        (overwritten), ``valid`` (N,) bool, ``ws`` the workspace. Returns per pixel the position of its voxel's
        first entry in codes_all and the voxel's number of entries (0: no scan plane occupies it, or the pixel is
        not valid)."""
        if self._voxels is None:
            raise InputError("label_frame: call finish() first")
        voxels, starts, counts, _, lookup = self._voxels
        if lookup is None:  # the scan's voxels span a box too large for a table: the frame's box, if small
            lookup = self._frame_lookup(cell, valid)
        start = ws["start"]
        if lookup is not None:
            origin, dims, start_lut, count_lut = lookup
            for c in range(3):
                cell[c] -= origin[c]
                np.clip(cell[c], 0, dims[c] - 1, out=cell[c])  # outside the box: its empty border
            lin = cell[0]  # the table's cell, in place
            lin *= float(dims[1])
            lin += cell[1]
            lin *= float(dims[2])
            lin += cell[2]
            index = ws["index"]
            index[...] = lin
            count = count_lut[index]
            count[~valid] = 0
            start[...] = np.take(start_lut, index, mode="clip")
            return start, count
        use = np.flatnonzero(valid)
        ijk = cell[:, use].astype(np.int64)
        ijk += VOXEL_BIAS
        codes = ijk[0] << 42
        codes |= ijk[1] << 21
        codes |= ijk[2]
        pos = np.minimum(np.searchsorted(voxels, codes), len(voxels) - 1)
        hit = voxels[pos] == codes
        start.fill(0)
        count = np.zeros(len(valid), counts.dtype)
        start[use[hit]] = starts[pos[hit]]
        count[use[hit]] = counts[pos[hit]]
        return start, count

    def _frame_lookup(self, cell: np.ndarray, valid: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """A dense table over the voxel box of one frame's valid points (None where it exceeds
        ``LOOKUP_MAX_CELLS``)."""
        if self._voxels is None:
            raise InputError("label_frame: call finish() first")
        _, starts, counts, ijk, _ = self._voxels
        inside = cell[:, valid]
        lo, hi = inside.min(axis=1).astype(np.int64), inside.max(axis=1).astype(np.int64)
        if np.prod((hi - lo + 3).astype(np.float64)) > LOOKUP_MAX_CELLS:
            return None
        return _box_lookup(ijk, starts, counts, lo, hi)
