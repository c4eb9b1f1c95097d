"""The plane table of a scan: its planes in the world frame, with the area and the frames each is seen in (made by
:mod:`~cnmprep.geometry.planes.scan` from the frames' planes, or by :mod:`~cnmprep.geometry.planes.mesh` from a
mesh)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cnmprep.errors import check_array


@dataclass
class ScanPlaneTable:
    """The planes of one scan.

    Attributes:
        planes: (P, 4) float64 world-frame rows ``(nx, ny, nz, d)``, ``n . X + d = 0``, n unit facing the
            cameras that saw the plane; row i is plane id i + 1.
        area_m2: (P,) float64 area the scan saw of each plane (its occupied ``voxel_m`` cells, square metres).
        pixels: (P,) int64 pixels labelled with it over all frames (the numbering order).
        frames: per plane, (k,) int64 ascending frame ids it is seen in.
    """

    planes: np.ndarray
    area_m2: np.ndarray
    pixels: np.ndarray
    frames: list[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.planes.shape[0])

    def in_camera(self, cam_to_world: np.ndarray) -> np.ndarray:
        """(P, 4) float64 camera-frame rows ``(n, d)``, ``n . X = d``, ``d < 0`` (n facing the camera), of
        every plane seen from the finite pose ``cam_to_world`` (4, 4)."""
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="f")
        rot, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        n_cam = self.planes[:, :3] @ rot
        d_cam = -self.planes[:, 3] - self.planes[:, :3] @ t
        flip = d_cam > 0
        n_cam[flip] *= -1
        d_cam[flip] *= -1
        return np.concatenate([n_cam, d_cam[:, None]], axis=1)
