"""Conventions of cnmprep.geometry.camera pinned with literal values."""

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.camera import (
    backproject,
    intrinsics_matrix,
    invalid_pose,
    pose_distance,
    pose_is_valid,
    relative_pose,
    scale_intrinsics,
    upright_axis,
)
from cnmprep.synth.sequence import look_at


def test_scale_intrinsics_pixel_centre_convention():
    K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
    K2 = scale_intrinsics(K, (640, 480), (320, 240))
    np.testing.assert_allclose(K2, [[292.5, 0, 159.75], [0, 292.5, 119.75], [0, 0, 1]])
    # The centre of the image stays the centre: (W - 1) / 2 maps to (W' - 1) / 2.
    K3 = scale_intrinsics(intrinsics_matrix(100, 100, 319.5, 239.5), (640, 480), (256, 192))
    assert K3[0, 2] == pytest.approx(127.5) and K3[1, 2] == pytest.approx(95.5)


def test_scale_intrinsics_rejects_bad_sizes():
    with pytest.raises(InputError, match="positive"):
        scale_intrinsics(np.eye(3), (640, 480), (0, 10))
    with pytest.raises(InputError, match=r"expected shape \(3, 3\)"):
        scale_intrinsics(np.eye(4), (640, 480), (320, 240))


def test_backproject_axes_follow_opencv():
    K = intrinsics_matrix(100.0, 100.0, 2.0, 1.0)
    depth = np.full((3, 5), 2.0, np.float32)
    pts = backproject(depth, K)
    # pixel right of the principal point -> +x; below -> +y; z = depth.
    np.testing.assert_allclose(pts[1, 4], [0.04, 0.0, 2.0])
    np.testing.assert_allclose(pts[2, 2], [0.0, 0.02, 2.0])
    assert backproject(np.zeros((2, 2), np.float32), K)[0, 0].tolist() == [0, 0, 0]


def test_pose_validity_and_relative_pose():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, 3] = [0.3, 0.0, 0.4]
    assert pose_is_valid(a) and not pose_is_valid(invalid_pose())
    bad = np.eye(4)
    bad[0, 0] = 2.0
    assert not pose_is_valid(bad)
    rel = relative_pose(b, a)  # a's points in b's frame: shifted by -t
    np.testing.assert_allclose(rel[:3, 3], [-0.3, 0.0, -0.4])
    assert pose_distance(a, b) == pytest.approx(0.5)
    assert np.isnan(pose_distance(a, invalid_pose()))


def test_pose_distance_rotation_term():
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    rot = np.eye(4)
    rot[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    # tr(R) = 1 -> r = sqrt(2 (1 - 1/3)) = sqrt(4/3)
    assert pose_distance(np.eye(4), rot) == pytest.approx(np.sqrt(4 / 3))


def test_upright_axis_from_level_cameras():
    # cameras at eye height looking around the room (world z up), slightly down, with a small roll
    poses = [look_at(np.zeros(3), np.array([np.cos(a), np.sin(a), -0.3]), roll=0.03 * np.sin(5 * a))
             for a in np.linspace(0.0, 1.5, 12)]
    right = np.array([p[:3, 0] for p in poses])
    up = upright_axis(right.T @ right)
    assert abs(up[2]) > 0.999  # within 2.6 deg of z; the pitch does not tilt it
    # cameras that never turned do not fix the vertical: any direction perpendicular to their x axis would do
    same = np.array([poses[0][:3, 0]] * 5)
    assert upright_axis(same.T @ same) is None
    with pytest.raises(InputError, match="right_axes_moment"):
        upright_axis(np.eye(2))
    with pytest.raises(InputError, match="upright_axis"):
        upright_axis(np.full((3, 3), np.nan))
