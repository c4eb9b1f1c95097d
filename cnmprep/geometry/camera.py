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

__all__ = ["backproject", "camera_motion", "intrinsics_matrix", "invalid_pose", "pose_distance", "pose_is_valid",
           "quaternion_to_rotation", "relative_pose", "rotation_to_quaternion", "scale_intrinsics", "upright_axis"]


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

    Convention: pixel centres at integers; halving 640x480 moves a principal point at 319.5 to 159.5.

    >>> scale_intrinsics(intrinsics_matrix(500, 500, 319.5, 239.5), (640, 480), (320, 240)).tolist()
    [[250.0, 0.0, 159.5], [0.0, 250.0, 119.5], [0.0, 0.0, 1.0]]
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

    Convention: camera x right, y down, z forward (OpenCV); a pixel right of and below the principal point
    has x > 0 and y > 0.

    >>> K = intrinsics_matrix(100, 100, 0.0, 0.0)
    >>> backproject(np.full((2, 2), 2.0), K)[1, 1].tolist()  # pixel (u, v) = (1, 1) at 2 m
    [0.02, 0.02, 2.0]
    """
    check_array("depth", depth, ndim=2, dtype_kind="fiu")
    check_array("K", K, shape=(3, 3), dtype_kind="fiu")
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = np.asarray(depth, dtype=np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def plane_pixel_coefficients(params: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame planes as functions of the pixel: row ``1 + i`` holds ``(a, b, c, d)`` with
    ``n . X - d = (a u + b v + c) z - d`` for the point ``X`` that pixel (u, v) back-projects to at depth z
    (:func:`backproject`), plane ``i`` being ``params[i] = (n, d)``, ``n . X = d``; row 0 is zeros (id 0: none).

    Args:
        params: (P, 4) float camera-frame plane rows.
        K: (3, 3) intrinsics in pixels.
    Returns:
        (P + 1, 4) float64.

    >>> plane_pixel_coefficients(np.array([[0.0, 0.0, -1.0, -2.0]]), intrinsics_matrix(100, 100, 50, 40))[1].tolist()
    [0.0, 0.0, -1.0, -2.0]
    """
    check_array("K", K, shape=(3, 3), dtype_kind="fiu")
    params = np.asarray(params, dtype=np.float64).reshape(-1, 4)
    k = np.asarray(K, dtype=np.float64)
    coef = np.zeros((len(params) + 1, 4))
    coef[1:, 0] = params[:, 0] / k[0, 0]
    coef[1:, 1] = params[:, 1] / k[1, 1]
    coef[1:, 2] = params[:, 2] - params[:, 0] * k[0, 2] / k[0, 0] - params[:, 1] * k[1, 2] / k[1, 1]
    coef[1:, 3] = params[:, 3]
    return coef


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


def pose_distance(a_cam_to_world: np.ndarray, b_cam_to_world: np.ndarray) -> float | np.ndarray:
    """DeepVideoMVS pose distance ``sqrt(|t|^2 + r^2)``, ``r = sqrt(2 (1 - tr(R)/3))`` of the relative pose
    ``inv(a) @ b`` (translation in metres; symmetric in a and b).

    Args:
        a_cam_to_world, b_cam_to_world: (4, 4) poses, or stacks (..., 4, 4) that broadcast against each other.
    Returns:
        A float for two (4, 4) poses, else an array of the broadcast shape; NaN where either pose is invalid
        (non-finite).

    >>> b = np.eye(4); b[:3, 3] = [0.3, 0.0, 0.4]  # 0.5 m apart, same orientation
    >>> pose_distance(np.eye(4), b)
    0.5
    >>> pose_distance(np.eye(4), invalid_pose())
    nan
    """
    a = np.asarray(a_cam_to_world, np.float64)
    b = np.asarray(b_cam_to_world, np.float64)
    if a.shape[-2:] != (4, 4) or b.shape[-2:] != (4, 4):
        raise InputError(f"poses: expected (..., 4, 4) arrays, got shapes {a.shape} and {b.shape}")
    finite_a = np.asarray(np.isfinite(a).all(axis=(-2, -1)))
    finite_b = np.asarray(np.isfinite(b).all(axis=(-2, -1)))
    finite = finite_a & finite_b
    if not finite.all():  # invalid poses: computed on the identity, reported as NaN
        a = np.where(finite_a[..., None, None], a, np.eye(4))
        b = np.where(finite_b[..., None, None], b, np.eye(4))
    rel = np.linalg.inv(a) @ b
    t = rel[..., :3, 3]
    r2 = np.maximum(0.0, 2.0 * (1.0 - np.trace(rel[..., :3, :3], axis1=-2, axis2=-1) / 3.0))
    dist = np.sqrt((t * t).sum(axis=-1) + r2)
    if not finite.all():
        dist = np.where(finite, dist, np.nan)
    return float(dist) if dist.ndim == 0 else dist


def camera_motion(a_cam_to_world: np.ndarray, b_cam_to_world: np.ndarray) -> tuple[float, float]:
    """How far camera b is from camera a: ``(distance between the centres (metres), rotation angle (degrees)
    of the relative rotation)``, both non-negative; NaN, NaN when either (4, 4) pose is not finite.

    >>> b = np.eye(4); b[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]; b[:3, 3] = [0.3, 0, 0.4]
    >>> camera_motion(np.eye(4), b)  # 0.5 m apart, turned 90 deg about z
    (0.5, 90.0)
    """
    check_array("a_cam_to_world", a_cam_to_world, shape=(4, 4), dtype_kind="fiu")
    check_array("b_cam_to_world", b_cam_to_world, shape=(4, 4), dtype_kind="fiu")
    a, b = np.asarray(a_cam_to_world, np.float64), np.asarray(b_cam_to_world, np.float64)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return float("nan"), float("nan")
    cos = np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(b[:3, 3] - a[:3, 3])), float(np.degrees(np.arccos(cos)))


def upright_axis(right_axes_moment: np.ndarray, max_ratio: float = 0.25) -> np.ndarray | None:
    """The world's vertical as seen by cameras held upright: the unit direction (3,) float64 most perpendicular to
    the cameras' x axes (right, which handheld and robot cameras keep level: little roll; its sign is not fixed),
    or None when the cameras do not fix it (they never turned, so every direction perpendicular to their common x
    axis is as good).

    Args:
        right_axes_moment: (3, 3) float ``sum_i x_i x_i^T`` over the cameras' unit x axes in the world frame
            (``cam_to_world[:3, 0]``).
        max_ratio: the smallest eigenvalue must be at most this share of the middle one (else None).

    >>> right = np.array([[1.0, 0, 0], [0, 1.0, 0]])  # two level cameras, turned 90 deg apart
    >>> np.abs(upright_axis(right.T @ right)).round(6).tolist()
    [0.0, 0.0, 1.0]
    """
    check_array("right_axes_moment", right_axes_moment, shape=(3, 3), dtype_kind="f")
    m = np.asarray(right_axes_moment, np.float64)
    if not np.all(np.isfinite(m)) or not 0 < max_ratio < 1:
        raise InputError(f"upright_axis: expected a finite moment and max_ratio in (0, 1), got {max_ratio}")
    values, vectors = np.linalg.eigh(0.5 * (m + m.T))
    if not values[1] > 0 or values[0] > max_ratio * values[1]:
        return None
    return vectors[:, 0].copy()


def quaternion_to_rotation(q_xyzw: np.ndarray) -> np.ndarray:
    """(3, 3) float64 rotation of a unit quaternion given as ``(qx, qy, qz, qw)`` (TUM RGB-D's order, Hamilton
    convention: ``qw = cos(angle / 2)``, ``(qx, qy, qz) = sin(angle / 2) * axis``).

    The quaternion is normalised first; a non-finite one, or one whose norm is not within 1e-2 of 1, raises
    :class:`InputError` (a file's quaternion that far from unit is corrupt, not rounding).
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    check_array("q_xyzw", q, shape=(4,), dtype_kind="f")
    norm = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else float("nan")
    if not abs(norm - 1.0) <= 1e-2:
        raise InputError(f"q_xyzw: expected a unit quaternion (x, y, z, w), got norm {norm} for {q.tolist()}")
    x, y, z, w = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(4,) float64 unit quaternion ``(qx, qy, qz, qw)`` with ``qw >= 0`` of a (3, 3) rotation matrix
    (inverse of :func:`quaternion_to_rotation`; Shepperd's method, stable for every angle)."""
    R = np.asarray(R, dtype=np.float64)
    check_array("R", R, shape=(3, 3), dtype_kind="f")
    trace = np.trace(R)
    diag = np.diag(R)
    k = int(np.argmax([trace, *diag]))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    quat = np.asarray(q, dtype=np.float64)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat
