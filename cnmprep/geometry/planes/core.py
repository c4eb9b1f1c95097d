"""Shared machinery of the plane segmenters: configuration, result type, input checks, noise model,
plane fits, per-pixel assignment and connected components.

Frames and units: everything is in the camera frame of :mod:`cnmprep.geometry.camera` (x right, y down,
z forward), metres. A plane is a row ``(nx, ny, nz, d)`` with ``n . X = d``, ``n`` unit and facing the
camera (``d < 0``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.noise import KINECT_SIGMA0, depth_sigma

REFERENCE_PIXELS = 640 * 480
MAX_MERGE_ANGLE_DEG = 60.0  # PlaneRCNN's guard: segments more than 60 deg apart never merge
MAX_PLANES_LIMIT = 254  # full-resolution labels are processed as uint8 (0 = none, 255 a sentinel)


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
            see ``cleaning.label_step``).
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


@dataclass
class Frame:
    """Prepared inputs shared by the methods (internal).

    ``xyz`` (3, H, W) float32 camera-frame point coordinates in metres (planar layout, so per-pixel
    arithmetic is elementwise); ``nrm`` (3, H, W) float32 normals (0 where not usable); ``usable`` (H, W)
    bool (valid depth and defined normal); ``depth_valid`` (H, W) bool; ``thresh`` (H, W) float32 inlier
    distance in metres (0 where depth is invalid); ``area_scale`` = H*W / (640*480).
    """

    xyz: np.ndarray
    nrm: np.ndarray
    usable: np.ndarray
    depth_valid: np.ndarray
    thresh: np.ndarray
    area_scale: float
    _subsampled: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.usable.shape

    @property
    def length_scale(self) -> float:
        return float(np.sqrt(self.area_scale))

    def subsampled(self, step: int) -> Frame:
        """The frame on every ``step``-th pixel in both directions (contiguous copies, made once per step
        and shared: treat as read-only; sizes in pixels that derive from ``area_scale`` scale with it)."""
        if step not in self._subsampled:
            usable = np.ascontiguousarray(self.usable[::step, ::step])
            self._subsampled[step] = Frame(xyz=np.ascontiguousarray(self.xyz[:, ::step, ::step]),
                                           nrm=np.ascontiguousarray(self.nrm[:, ::step, ::step]), usable=usable,
                                           depth_valid=np.ascontiguousarray(self.depth_valid[::step, ::step]),
                                           thresh=np.ascontiguousarray(self.thresh[::step, ::step]),
                                           area_scale=usable.size / REFERENCE_PIXELS)
        return self._subsampled[step]

    def grid(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every ``step``-th pixel in both directions: points (N, 3), normals (N, 3), thresholds (N,) and
        usable (N,), N = ceil(H / step) * ceil(W / step), row-major (copies: free to modify)."""
        points = np.stack([c[::step, ::step].ravel() for c in self.xyz], axis=1)
        normals = np.stack([c[::step, ::step].ravel() for c in self.nrm], axis=1)
        return (points, normals, self.thresh[::step, ::step].ravel().copy(),
                self.usable[::step, ::step].ravel().copy())


def check_inputs(depth: np.ndarray, K: np.ndarray, normals: np.ndarray, valid: np.ndarray) -> None:
    """Raise :class:`InputError` unless the inputs of ``segment_planes`` have the documented shapes."""
    check_array("depth", depth, ndim=2, dtype_kind="fiu")
    h, w = depth.shape
    if h < 2 or w < 2:
        raise InputError(f"depth: expected an image of at least 2x2 pixels, got shape {depth.shape}")
    check_array("K", K, shape=(3, 3), dtype_kind="fiu")
    k = np.asarray(K, dtype=np.float64)
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputError(f"K: expected finite intrinsics with positive focal lengths, got {k.tolist()}")
    check_array("normals", normals, shape=(h, w, 3), dtype_kind="f")
    check_array("valid", valid, shape=(h, w), dtype_kind="b")


def prepare_frame(depth: np.ndarray, K: np.ndarray, normals: np.ndarray, valid: np.ndarray,
                  config: PlaneConfig) -> Frame:
    """Back-project the depth and compute the per-pixel noise threshold (inputs already checked)."""
    h, w = depth.shape
    z = np.asarray(depth, dtype=np.float32)
    depth_valid = np.isfinite(z) & (z > 0)
    z = np.where(depth_valid, z, np.float32(0))
    k = np.asarray(K, dtype=np.float64)
    u = ((np.arange(w, dtype=np.float64) - k[0, 2]) / k[0, 0]).astype(np.float32)
    v = ((np.arange(h, dtype=np.float64) - k[1, 2]) / k[1, 1]).astype(np.float32)
    xyz = np.empty((3, h, w), dtype=np.float32)
    np.multiply(z, u[None, :], out=xyz[0])
    np.multiply(z, v[:, None], out=xyz[1])
    xyz[2] = z
    nrm = np.empty((3, h, w), dtype=np.float32)
    cv2.split(np.ascontiguousarray(normals, dtype=np.float32), list(nrm))  # (H, W, 3) -> planar, fast
    usable = depth_valid & np.asarray(valid, dtype=bool)
    usable &= np.isfinite(nrm[0] + nrm[1] + nrm[2])  # NaN or inf in any channel
    unusable = ~usable
    for channel in nrm:
        np.copyto(channel, 0, where=unusable)
    thresh = np.float32(config.inlier_sigmas) * depth_sigma(z, np.float32(config.noise_coeff))
    thresh += np.float32(config.inlier_floor_m)
    thresh[~depth_valid] = 0
    return Frame(xyz=xyz, nrm=nrm, usable=usable, depth_valid=depth_valid, thresh=thresh,
                 area_scale=h * w / REFERENCE_PIXELS)


def orient_plane(normal: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    """Flip ``(n, d)`` so that the normal faces the camera (``d < 0``: the origin is on the side ``n``
    points to)."""
    if d > 0:
        return -normal, -d
    return normal, d


def fit_plane(points: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """Total least squares plane through ``points`` (N, 3) metres, optionally weighted (N,).

    Returns ``(n (3,) float64 unit facing the camera, d, weighted mean squared distance)``.
    """
    pts = np.asarray(points, dtype=np.float64)
    if weights is None:
        weights = np.ones(len(pts))
    wsum = float(weights.sum())
    centroid = weights @ pts / wsum
    centred = pts - centroid
    cov = (centred * weights[:, None]).T @ centred / wsum
    return plane_from_moments(wsum, centroid * wsum, cov * wsum + np.outer(centroid, centroid) * wsum)


def plane_from_moments(wsum: float, first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Plane from weighted moment sums: ``wsum = sum w``, ``first`` (3,) ``= sum w X``, ``second`` (3, 3)
    ``= sum w X X^T`` (float64). Returns ``(n, d, weighted mean squared distance)``, n facing the camera."""
    mean = first / wsum
    cov = second / wsum
    cov -= mean[:, None] * mean[None, :]
    n, smallest = smallest_eigenpair(cov)
    n, d = orient_plane(n, float(n @ mean))
    return n, d, max(smallest, 0.0)


def smallest_eigenpair(matrix: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit eigenvector (3,) float64 (sign arbitrary) and eigenvalue of the smallest eigenvalue of a
    symmetric (3, 3) matrix.

    Closed form (a single small matrix is dominated by the call overhead of ``np.linalg.eigh``): the
    eigenvalue by the trigonometric solution of the characteristic cubic, the eigenvector as the largest
    cross product of two rows of ``matrix - lambda I``. Falls back to ``eigh`` when those rows do not span
    a plane (the smallest eigenvalue is not simple: points on a line, or all the same).
    """
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = matrix.tolist()
    q = (a00 + a11 + a22) / 3.0
    off = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0)
    if p > 0.0:
        det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
        r = min(1.0, max(-1.0, det / (2.0 * p * p * p)))
        smallest = q + 2.0 * p * math.cos(math.acos(r) / 3.0 + 2.0 * math.pi / 3.0)
        r0 = (a00 - smallest, a01, a02)
        r1 = (a01, a11 - smallest, a12)
        r2 = (a02, a12, a22 - smallest)
        best, best_norm = None, 0.0
        for x, y in ((r0, r1), (r0, r2), (r1, r2)):
            c = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
            norm = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
            if norm > best_norm:
                best, best_norm = c, norm
        if best is not None and best_norm > 1e-20 * (p * p) ** 2:
            scale = 1.0 / math.sqrt(best_norm)
            return np.array([best[0] * scale, best[1] * scale, best[2] * scale]), smallest
    evals, evecs = np.linalg.eigh(matrix)
    return evecs[:, 0].copy(), float(evals[0])


def planes_from_moments(wsum: np.ndarray, first: np.ndarray, second: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised :func:`plane_from_moments`: (G,), (G, 3), (G, 3, 3) -> normals (G, 3), d (G,), mse (G,).

    Groups with ``wsum <= 0`` give a zero normal, d = 0 and mse = inf.
    """
    ok = wsum > 0
    safe = np.where(ok, wsum, 1.0)
    mean = first / safe[:, None]
    cov = second / safe[:, None, None] - mean[:, :, None] * mean[:, None, :]
    cov[~ok] = np.eye(3)
    evals, evecs = np.linalg.eigh(cov)
    n = evecs[:, :, 0]
    d = np.einsum("gi,gi->g", n, mean)
    flip = d > 0
    n[flip] *= -1
    d[flip] *= -1
    mse = np.maximum(evals[:, 0], 0.0)
    n[~ok] = 0
    d[~ok] = 0
    mse[~ok] = np.inf
    return n, d, mse


def label_bounding_boxes(labels: np.ndarray, num_labels: int) -> np.ndarray:
    """(num_labels + 1, 4) int64 rows ``(row0, row1, col0, col1)`` (half open) of each label of an
    (H, W) int label image; labels absent give an empty box (0, 0, 0, 0)."""
    h, w = labels.shape
    rows = np.bincount((labels * h + np.arange(h)[:, None]).ravel(), minlength=(num_labels + 1) * h)
    cols = np.bincount((labels * w + np.arange(w)[None, :]).ravel(), minlength=(num_labels + 1) * w)
    rows = rows.reshape(num_labels + 1, h) > 0
    cols = cols.reshape(num_labels + 1, w) > 0
    boxes = np.zeros((num_labels + 1, 4), dtype=np.int64)
    present = rows.any(axis=1)
    boxes[present, 0] = np.argmax(rows[present], axis=1)
    boxes[present, 1] = h - np.argmax(rows[present, ::-1], axis=1)
    boxes[present, 2] = np.argmax(cols[present], axis=1)
    boxes[present, 3] = w - np.argmax(cols[present, ::-1], axis=1)
    return boxes


def split_components(labels: np.ndarray, num_labels: int, min_pixels: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split every label of an (H, W) int32 image into its 8-connected components.

    Components under ``min_pixels`` become 0. Components are searched inside each label's bounding box
    on the every-2nd-pixel grid grown by 2 pixels (a 4x cheaper box; only pixels of a label farther than
    that from its grid pixels, i.e. tiny specks, can be left out). Returns ``(new labels (H, W) int32
    numbered 1..M, parent (M,) int64 = the input label each component came from, boxes (M, 4) int64 rows
    (row0, row1, col0, col1), half open)``.
    """
    h, w = labels.shape
    out = np.zeros_like(labels, dtype=np.int32)
    parents: list[int] = []
    comp_boxes: list[np.ndarray] = []
    boxes = label_bounding_boxes(labels[::2, ::2], num_labels) * 2
    present = boxes[:, 1] > boxes[:, 0]
    boxes[:, [0, 2]] = np.maximum(boxes[:, [0, 2]] - 2, 0)
    boxes[:, 1] = np.minimum(boxes[:, 1] + 2, h)
    boxes[:, 3] = np.minimum(boxes[:, 3] + 2, w)
    boxes[~present] = 0
    next_id = 1
    for label in range(1, num_labels + 1):
        r0, r1, c0, c1 = boxes[label]
        if r1 <= r0:
            continue
        crop = labels[r0:r1, c0:c1] == label
        count, comp, stats, _ = cv2.connectedComponentsWithStats(crop.view(np.uint8), connectivity=8)
        keep = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_pixels) + 1
        if len(keep) == 0:
            continue
        remap = np.zeros(count, dtype=np.int32)
        remap[keep] = np.arange(next_id, next_id + len(keep), dtype=np.int32)
        np.copyto(out[r0:r1, c0:c1], remap[comp], where=crop)
        parents.extend([label] * len(keep))
        st = stats[keep]
        top, left = st[:, cv2.CC_STAT_TOP] + r0, st[:, cv2.CC_STAT_LEFT] + c0
        comp_boxes.append(np.stack([top, top + st[:, cv2.CC_STAT_HEIGHT], left, left + st[:, cv2.CC_STAT_WIDTH]],
                                   axis=1))
        next_id += len(keep)
    boxes_out = np.concatenate(comp_boxes).astype(np.int64) if comp_boxes else np.zeros((0, 4), np.int64)
    return out, np.asarray(parents, dtype=np.int64), boxes_out


def label_moments(labels: np.ndarray, points: np.ndarray, weights: np.ndarray, num_labels: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted moment sums of the points of each label.

    Args:
        labels: (N,) int in 0..num_labels (0 ignored); points: (3, N) metres; weights: (N,).
    Returns:
        ``count (L,), wsum (L,), first (L, 3), second (L, 3, 3)`` float64 for labels 1..L.
    """
    size = num_labels + 1
    count = np.bincount(labels, minlength=size)[1:].astype(np.float64)
    wsum = np.bincount(labels, weights=weights, minlength=size)[1:]
    first = np.empty((num_labels, 3))
    second = np.empty((num_labels, 3, 3))
    pts = np.asarray(points, dtype=np.float64)
    for i in range(3):
        wi = weights * pts[i]
        first[:, i] = np.bincount(labels, weights=wi, minlength=size)[1:]
        for j in range(i, 3):
            second[:, i, j] = second[:, j, i] = np.bincount(labels, weights=wi * pts[j], minlength=size)[1:]
    return count, wsum, first, second
