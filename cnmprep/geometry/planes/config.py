"""Settings and result type of the plane segmenters.

Frames and units: everything is in the camera frame of :mod:`cnmprep.geometry.camera` (x right, y down,
z forward), metres. A plane is a row ``(nx, ny, nz, d)`` with ``n . X = d``, ``n`` unit and facing the
camera (``d < 0``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cnmprep.errors import InputError
from cnmprep.geometry.noise import KINECT_SIGMA0

REFERENCE_PIXELS = 640 * 480

MAX_MERGE_ANGLE_DEG = 60.0  # PlaneRCNN's guard: segments more than 60 deg apart never merge
MAX_PLANES_LIMIT = 254  # full-resolution labels are processed as uint8 (0 = none, 255 a sentinel)


def scaled_length_px(length_px: int, pixels: int) -> int:
    """A length (pixels) set at 640x480 on an image of ``pixels`` pixels: scaled with the square root of the
    pixel count and rounded, at least 1 pixel."""
    return max(1, round(length_px * np.sqrt(pixels / REFERENCE_PIXELS)))


def scaled_area_px(area_px: int, pixels: int) -> int:
    """An area (pixels) set at 640x480 on an image of ``pixels`` pixels: scaled with the pixel count and rounded
    (may be 0)."""
    return int(round(area_px * pixels / REFERENCE_PIXELS))


@dataclass(frozen=True)
class PlaneConfig:
    """Settings of :func:`cnmprep.geometry.planes.segment_planes` (saved with the outputs they produce).

    Sizes in pixels are given at 640x480 and scaled with the image: areas by ``H*W / (640*480)``, lengths
    by its square root.
    """

    noise_coeff: float = KINECT_SIGMA0
    """Axial depth noise model of :mod:`cnmprep.geometry.noise`: ``sigma(z) = noise_coeff * z**2`` (metres,
    z in metres; Kinect v1)."""
    inlier_sigmas: float = 3.0
    """A pixel is a plane inlier when its point-to-plane distance is below ``inlier_sigmas * sigma(z)
    + inlier_floor_m``."""
    inlier_floor_m: float = 0.005
    """Constant part of the inlier distance threshold (metres): discretisation and model error."""
    normal_angle_deg: float = 20.0
    """While planes are searched, a point supports a plane only if its local normal is within this angle
    of the plane normal."""
    assign_angle_deg: float = 40.0
    """In the final per-pixel labelling a pixel may join a plane only if its local normal is within this
    angle (looser: local normals smear near edges, where the nearest plane by distance decides)."""
    max_planes: int = 30
    """At most this many planes are returned (the largest ones; at most :data:`MAX_PLANES_LIMIT`)."""
    merge_angle_deg: float = 10.0
    """Adjacent pieces merge only when their normals are within this angle (must be < 60 deg)."""
    merge_rms_sigmas: float = 2.0
    """...and the merged fit's RMS distance, in units of sigma(z), stays below this (or below 1.25x the
    worse of the two separate fits, whichever is larger)."""
    max_curvature: float = 1.5
    """Quadric test: a region whose fitted quadric has a principal curvature above this (1/m, i.e. a
    radius under 0.67 m), significantly (``curvature_wald``) and noticeably (``curvature_min_bending``)
    is curved, not planar."""
    curvature_wald: float = 9.0
    """Wald statistic (chi-square, 3 dof) above which the quadratic terms of a region are significant."""
    curvature_min_bending: float = 0.3
    """RMS of the bending the quadratic terms describe, in noise sigmas, above which it counts (so that a
    significant but negligible curvature, e.g. of a wall seen at a grazing angle, stays planar)."""
    normal_max_curvature: float = 3.0
    """Normal test: a region is also curved when its local normals turn with position like a surface of
    curvature above this (1/m, a radius under 0.33 m; higher than ``max_curvature`` because local normals
    bend near the edges of thin planar strips) and by more than ``curvature_min_turn_deg``."""
    curvature_min_turn_deg: float = 2.5
    """RMS turn of the local normals over the region (degrees) above which the normal test counts."""
    curvature_normal_margin: int = 1
    """Normal test of a frame's pieces and of the scan planes: the gradient of the local normals is fitted on the
    points at least this many labelling-grid cells (4 pixels at 640x480; for the scan planes, samples of their
    frame planes) inside their frame region's border (when 12 or more are left), and its turn taken over the
    whole region: the normals' windows reach across the border into the neighbouring surfaces and bend a thin flat
    strip's normals like a cylinder's (a table leg's front face 14 px wide: 8.5 deg RMS with its border, 1.3 deg
    without). 0 uses them all. Seeds 1-10: mean IoU 0.880 -> 0.885, recall 0.928 -> 0.936 (docs/scan_planes.md)."""
    min_area_px: float = 500.0
    """PlaneRCNN cleaning: planes with fewer pixels (at 640x480) are dropped."""
    min_valid_fraction: float = 0.5
    """PlaneRCNN cleaning: planes whose mask has fewer valid-depth pixels than this fraction are dropped."""
    min_width_px: float = 10.0
    """PlaneRCNN cleaning: planes with area / bounding-box diagonal below this (pixels at 640x480)."""
    fill_holes_px: float = 3.0
    """A region of unlabelled pixels enclosed by one plane joins it when it is mostly invalid depth
    (sensor holes) or fits in a square of side ``2 * fill_holes_px + 1`` pixels at 640x480 (outliers);
    0 disables."""
    ransac_grid_step: float = 4.0
    """``ransac``: hypotheses are found on every k-th pixel in both directions (k at 640x480)."""
    ransac_hypotheses: int = 96
    """``ransac``: hypotheses (point + its local normal) scored per extracted plane."""
    ransac_score_points: int = 1500
    """``ransac``: size of the random subsample the hypotheses are scored on."""
    ransac_max_failures: int = 6
    """``ransac``: stop after this many hypotheses that give no acceptable plane."""
    grow_cell_px: float = 10.0
    """``grow``: cell size in pixels at 640x480."""
    grow_min_fill: float = 0.6
    """``grow``: a cell is fitted only if this fraction of its pixels has valid depth."""
    grow_cell_sigmas: float = 2.0
    """``grow``: a cell is planar when its plane-fit RMS is below ``grow_cell_sigmas * sigma(z)``
    (plus the floor)."""
    grow_angle_deg: float = 20.0
    """``grow``: a cell joins a region when its normal is within this angle of the region's plane."""

    def inlier_threshold(self, sigma: np.ndarray) -> np.ndarray:
        """(N,) inlier distance thresholds (metres) ``inlier_sigmas * sigma + inlier_floor_m`` of points whose axial
        noise standard deviation is ``sigma`` (N,) metres (see ``inlier_sigmas``)."""
        return self.inlier_sigmas * sigma + self.inlier_floor_m

    def __post_init__(self) -> None:
        positive = ("noise_coeff", "inlier_sigmas", "merge_rms_sigmas", "max_curvature", "curvature_wald",
                    "curvature_min_bending", "curvature_min_turn_deg", "normal_max_curvature",
                    "ransac_grid_step", "grow_cell_px", "grow_cell_sigmas")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(f"PlaneConfig.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("inlier_floor_m", "min_area_px", "min_width_px", "fill_holes_px"):
            if not getattr(self, name) >= 0:
                raise InputError(f"PlaneConfig.{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("normal_angle_deg", "assign_angle_deg", "grow_angle_deg"):
            if not 0 < getattr(self, name) < 90:
                raise InputError(f"PlaneConfig.{name}: expected in (0, 90) degrees, got {getattr(self, name)}")
        if not 0 < self.merge_angle_deg < MAX_MERGE_ANGLE_DEG:
            raise InputError(f"PlaneConfig.merge_angle_deg: expected in (0, {MAX_MERGE_ANGLE_DEG}) degrees, "
                             f"got {self.merge_angle_deg}")
        for name in ("min_valid_fraction", "grow_min_fill"):
            if not 0 <= getattr(self, name) <= 1:
                raise InputError(f"PlaneConfig.{name}: expected in [0, 1], got {getattr(self, name)}")
        if not isinstance(self.curvature_normal_margin, int) or isinstance(self.curvature_normal_margin, bool) \
                or self.curvature_normal_margin < 0:
            raise InputError(f"PlaneConfig.curvature_normal_margin: expected an integer >= 0, got "
                             f"{self.curvature_normal_margin!r}")
        for name in ("max_planes", "ransac_hypotheses", "ransac_score_points", "ransac_max_failures"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InputError(f"PlaneConfig.{name}: expected an integer >= 1, got {value!r}")
        if self.max_planes > MAX_PLANES_LIMIT:
            raise InputError(f"PlaneConfig.max_planes: expected at most {MAX_PLANES_LIMIT}, got {self.max_planes}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form of the settings."""
        return dataclasses.asdict(self)


@dataclass
class PlaneSegmentation:
    """Planes of one depth frame.

    Attributes:
        labels: (H, W) int32, 0 = not planar, planes 1..P numbered by decreasing area.
        params: (P, 4) float64 rows ``(nx, ny, nz, d)``, ``n . X = d`` in the camera frame (metres),
            ``n`` unit and facing the camera (``d < 0``); row i is plane i + 1.
        residuals: (P,) float64 mean absolute point-to-plane distance (metres) over the plane's inlier
            pixels on the grid the planes are fitted on (every 4th pixel in both directions at 640x480,
            see :func:`~cnmprep.geometry.planes.frame.label_step`).
        stats: per-frame statistics: ``num_planes``, ``planar_coverage`` (fraction of valid-depth pixels
            labelled planar), ``ms`` (wall time), and method-specific counters.
        method: ``"ransac"`` or ``"grow"``.
        config: the :class:`PlaneConfig` that produced it.
    """

    labels: np.ndarray
    params: np.ndarray
    residuals: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)
    method: str = "ransac"
    config: PlaneConfig = field(default_factory=PlaneConfig)

    @property
    def num_planes(self) -> int:
        return int(self.params.shape[0])
