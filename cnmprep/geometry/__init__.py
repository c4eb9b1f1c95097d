"""Pure geometry on arrays and tensors: cameras, normals from depth, plane segmentation, the CNM.

Every function states shapes, dtypes, units and frames in its docstring; conventions are defined once in
:mod:`cnmprep.geometry.camera`.
"""

from cnmprep.geometry.camera import (
    backproject,
    intrinsics_matrix,
    invalid_pose,
    pose_distance,
    pose_is_valid,
    relative_pose,
    scale_intrinsics,
)

__all__ = [
    "backproject",
    "intrinsics_matrix",
    "invalid_pose",
    "pose_distance",
    "pose_is_valid",
    "relative_pose",
    "scale_intrinsics",
]
