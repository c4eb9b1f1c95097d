"""Plane segmentation of depth frames, standing in for PlaneRCNN's planes in the CNM ground truth.

Two methods behind one function, :func:`segment_planes`:

* ``"ransac"`` (default): sequential RANSAC with point + normal hypotheses scored in one vectorised
  batch on a subsample (:mod:`.ransac`).
* ``"grow"``: cell-based region growing in the spirit of PEAC / CAPE (:mod:`.grow`).

Both share the depth-dependent noise model (Kinect ``sigma(z) = 1.425e-3 z^2`` m), the per-pixel normal
consistency test, connected components, merging of adjacent coplanar pieces (never across 60 deg),
rejection of curved regions and PlaneRCNN's per-frame cleaning (:mod:`.cleaning`). Evaluation metrics
(best-match IoU, curved-as-planar, Rand index, variation of information, segmentation covering) are in
:mod:`.metrics`; scan-level planes (one plane map per scan) in :mod:`.scan`.

The modules, by stage (each reads from the ones above it):

* :mod:`.config`: :class:`PlaneConfig`, :class:`PlaneSegmentation`;
* :mod:`.fitting`: least-squares plane fits, moments, the closed-form smallest eigenpair;
* :mod:`.frame`: frame preparation (input checks, back-projection, noise thresholds, grids);
* :mod:`.curvature`: the curvature test;
* :mod:`.ransac`, :mod:`.grow`: the proposers of candidate planes;
* :mod:`.labelling`: per-pixel labels, connected components, full-resolution boundaries;
* :mod:`.filling`: the holes one plane encloses (sensor holes, outliers, a rendering's specks);
* :mod:`.merging`: adjacent coplanar pieces under the 60 deg guard;
* :mod:`.cleaning`: PlaneRCNN's per-frame cleaning (one copy of its rules), curved regions, final fits;
* :mod:`.segment`: the pipeline of one frame, :func:`segment_planes`;
* :mod:`.scan`: scan-level planes from the frames' planes (its voxels and store of unexplained points:
  :mod:`.scan_store`; the multi-view search on them: :mod:`.scan_search`; the split of a step: :mod:`.scan_split`);
  :mod:`.mesh`: from a mesh (files: :mod:`.mesh_io`); :mod:`.table`: the scan's plane table;
* :mod:`.metrics`: evaluation.
"""

from __future__ import annotations

from cnmprep.geometry.planes.cleaning import clean_labels
from cnmprep.geometry.planes.config import PlaneConfig, PlaneSegmentation
from cnmprep.geometry.planes.metrics import (
    PlaneIouScores,
    curved_as_planar,
    plane_iou_scores,
    rand_index,
    segmentation_covering,
    segmentation_scores,
    variation_of_information,
)
from cnmprep.geometry.planes.segment import METHODS, segment_planes

__all__ = [
    "METHODS",
    "PlaneConfig",
    "PlaneIouScores",
    "PlaneSegmentation",
    "clean_labels",
    "curved_as_planar",
    "plane_iou_scores",
    "rand_index",
    "segment_planes",
    "segmentation_covering",
    "segmentation_scores",
    "variation_of_information",
]
