"""Pinhole camera conventions and small pose utilities.

Conventions (the only place they are defined; everything else imports from here):

* Camera frame: x right, y down, z forward (OpenCV). A pixel (u, v) = (column, row) has its *centre*
  at integer coordinates: pixel (0, 0) covers [-0.5, 0.5] x [-0.5, 0.5]. The image of width W spans
  [-0.5, W - 0.5].
* Intrinsics ``K`` (3, 3) float64: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels, in the convention above.
* Poses are camera-to-world (4, 4) float64 homogeneous matrices, named ``cam_to_world``: a point X_c in the
  camera frame is X_w = cam_to_world @ [X_c, 1]. An invalid pose (lost tracking) is stored all NaN.
* Depth is the z coordinate in metres (float32), 0 = invalid.
"""

from __future__ import annotations

import numpy as np

from cnmprep.errors import InputError, check_array


def scale_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image resized from ``src_size`` to ``dst_size`` (both (width, height)).

    Exact under the pixel-centre convention of this module (the one ``cv2.resize`` uses):
    a point at x in the source maps to ``(x + 0.5) * sx - 0.5``, so ``fx' = sx fx`` and
    ``cx' = sx (cx + 0.5) - 0.5`` (likewise for y), with ``sx = W'/W``, ``sy = H'/H``.

    Args:
        K: (3, 3) float intrinsics of the source image.
        src_size, dst_size: (width, height) in pixels, positive.
    Returns:
        (3, 3) float64 intrinsics of the resized image.
    """
    check_array("K", K, shape=(3, 3), dtype_kind="fiu")
    (sw, sh), (dw, dh) = src_size, dst_size
    if min(sw, sh, dw, dh) <= 0:
        raise InputError(f"image sizes must be positive, got src {src_size} and dst {dst_size}")
    sx, sy = dw / sw, dh / sh
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    out[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return out


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 intrinsics from focal lengths and principal point in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points of every pixel.

    Args:
        depth: (H, W) float depth in metres, 0 = invalid.
        K: (3, 3) intrinsics.
    Returns:
        (H, W, 3) float64 points (x right, y down, z forward) in metres; invalid pixels give (0, 0, 0).
    """
    check_array("depth", depth, ndim=2, dtype_kind="fiu")
    check_array("K", K, shape=(3, 3), dtype_kind="fiu")
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = np.asarray(depth, dtype=np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def pose_is_valid(cam_to_world: np.ndarray, atol: float = 1e-3) -> bool:
    """True if the (4, 4) pose is finite, its rotation orthonormal with det +1 and last row (0, 0, 0, 1)."""
    pose = np.asarray(cam_to_world, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    r = pose[:3, :3]
    return bool(np.allclose(r @ r.T, np.eye(3), atol=atol) and abs(np.linalg.det(r) - 1) < atol
                and np.allclose(pose[3], [0, 0, 0, 1], atol=atol))


def invalid_pose() -> np.ndarray:
    """The (4, 4) all-NaN matrix that stands for an invalid pose."""
    return np.full((4, 4), np.nan, dtype=np.float64)


def relative_pose(src_cam_to_world: np.ndarray, ref_cam_to_world: np.ndarray) -> np.ndarray:
    """(4, 4) transform taking reference-camera points into the source camera: ``src_from_ref``.

    ``src_from_ref = inv(src_cam_to_world) @ ref_cam_to_world`` (the release's E_s E_r^-1 with
    E = world-to-camera).
    """
    check_array("src_cam_to_world", src_cam_to_world, shape=(4, 4), dtype_kind="f")
    check_array("ref_cam_to_world", ref_cam_to_world, shape=(4, 4), dtype_kind="f")
    return np.linalg.inv(src_cam_to_world) @ ref_cam_to_world


def pose_distance(a_cam_to_world: np.ndarray, b_cam_to_world: np.ndarray) -> float:
    """DeepVideoMVS pose distance ``sqrt(|t|^2 + r^2)``, ``r = sqrt(2 (1 - tr(R)/3))`` of the relative pose.

    Translation in metres; NaN when either pose is invalid.
    """
    rel = relative_pose(np.asarray(a_cam_to_world, np.float64), np.asarray(b_cam_to_world, np.float64))
    if not np.all(np.isfinite(rel)):
        return float("nan")
    t = rel[:3, 3]
    r2 = max(0.0, 2.0 * (1.0 - np.trace(rel[:3, :3]) / 3.0))
    return float(np.sqrt(t @ t + r2))
