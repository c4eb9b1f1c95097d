"""The neighbour snap of the scan planes (``ScanPlaneConfig.snap_neighbour_deg``): on a box corner seen from a moving
camera, a thin vertical face 2.5 cm wide beside a broad one takes the yaw at a right angle to it (the upright snap
fixes its tilt, its few points fix its yaw to 0.2-0.7 deg); a thin face at 80 deg to its neighbour keeps its own
fit, its points refuse the right angle."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.scan import ScanPlaneConfig, ScanPlanes
from cnmprep.synth.sequence import look_at

W, H = 320, 240
K = intrinsics_matrix(292.5, 292.5, 160.0, 120.0)
STRIP_M = 0.025


def corner(strip_deg: float) -> list[tuple[np.ndarray, np.ndarray, tuple[float, float], np.ndarray,
                                           tuple[float, float]]]:
    """World z up, rectangles (normal, axis u, u extent, axis v, v extent) through the origin: the floor, face A
    (y = 0, x in [0, 0.5]) and the strip B (x in [0, 0.5] along z, ``STRIP_M`` wide from the origin), at
    ``strip_deg`` to A (90: the box's corner)."""
    t = np.radians(strip_deg)
    along = np.array([np.cos(np.pi - t), np.sin(np.pi - t), 0.0]) * -1.0  # from the corner, away from face A's side
    strip_normal = np.cross(along, [0.0, 0.0, 1.0])
    strip_normal = strip_normal if strip_normal[0] < 0 else -strip_normal
    up = np.array([0.0, 0.0, 1.0])
    return [(up, np.array([1.0, 0, 0]), (-3.0, 3.0), np.array([0, 1.0, 0]), (-3.0, 3.0)),
            (np.array([0, -1.0, 0]), np.array([1.0, 0, 0]), (0.0, 0.5), up, (0.0, 0.5)),
            (strip_normal, along, (0.0, STRIP_M), up, (0.0, 0.5))]


def render(rects, pose: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth (Kinect-like noise), labels (rectangle index + 1, the first hit) and camera-frame normals."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    rays = rays_c @ pose[:3, :3].T
    o = pose[:3, 3]
    t = np.full((H, W), np.inf)
    which = np.zeros((H, W), np.int32)
    for i, (n, a, (a0, a1), b, (b0, b1)) in enumerate(rects):
        denom = rays @ n
        tt = (-o @ n) / np.where(np.abs(denom) > 1e-9, denom, np.nan)
        p = o + rays * tt[..., None]
        hit = (tt > 0) & (tt < t) & (p @ a >= a0) & (p @ a <= a1) & (p @ b >= b0) & (p @ b <= b1)
        t = np.where(hit, tt, t)
        which[hit] = i + 1
    depth = np.where(np.isfinite(t), t * rays_c[..., 2], 0.0)
    depth = np.where(depth > 0, depth + rng.standard_normal(depth.shape) * depth_sigma(depth), 0.0)
    normals = np.zeros((H, W, 3))
    for i, rect in enumerate(rects):
        normals[which == i + 1] = rect[0] @ pose[:3, :3]
    normals *= -np.sign(np.sum(normals * rays_c, axis=-1, keepdims=True) + 1e-12)
    return depth.astype(np.float32), which, normals.astype(np.float32)


def strip_error_deg(strip_deg: float, seed: int, snap_deg: float) -> tuple[float, float]:
    """The strip's and face A's scan plane normal errors (degrees) after a scan of 8 frames."""
    rects = corner(strip_deg)
    rng = np.random.default_rng(seed)
    planes = ScanPlanes(ScanPlaneConfig(search=False, snap_neighbour_deg=snap_deg))
    for i in range(8):
        pose = look_at(np.array([-1.0 + 0.05 * i, -1.2, 1.0]), np.array([0.1, 0.1, 0.2]))
        depth, which, normals = render(rects, pose, rng)
        assert np.count_nonzero(which == 3) > 100  # the strip is seen in every frame
        planes.observe(i, which, np.zeros((3, 4)), depth, K, pose, normals)
    table, _ = planes.finish()
    assert len(table) == 3

    def error(n_true: np.ndarray) -> float:
        return min(float(np.degrees(np.arccos(min(1.0, abs(row[:3] @ n_true))))) for row in table.planes)

    return error(rects[2][0]), error(rects[1][0])


def test_a_thin_face_takes_the_right_angle_to_the_broad_face_it_touches():
    for seed in range(3):
        snapped, face = strip_error_deg(90.0, seed, 12.0)
        alone, _ = strip_error_deg(90.0, seed, 0.0)
        assert face < 0.05
        assert snapped <= face + 1e-6  # at a right angle to face A: its error is A's
        assert alone > 0.1  # its own points fix its yaw to 0.2-0.7 deg here


def test_a_thin_face_not_at_a_right_angle_keeps_its_own_fit():
    for seed in range(2):
        error, _ = strip_error_deg(80.0, seed, 12.0)  # the right angle is 10 deg off: well within the 12 deg window
        assert error < 3.0


def test_the_neighbour_snap_settings_are_checked():
    with pytest.raises(InputError, match="snap_neighbour"):
        ScanPlaneConfig(snap_neighbour_deg=50.0)
    with pytest.raises(InputError, match="snap_neighbour"):
        ScanPlaneConfig(snap_neighbour_chi2=0.0)
