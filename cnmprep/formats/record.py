"""The frame record that travels from the jobs to the shard writer: one frame at the shard's size.

A dataset reader streams :class:`cnmprep.datasets.base.Frame` (the source's sizes and cameras); the convert
job resamples each into the depth camera at the shard size and hands a :class:`ShardFrame` to
:meth:`cnmprep.formats.writer.ShardWriter.add`; ``build-cnm`` makes the same record from a shard's frame (or a
raw scan's) and adds the CNM fields.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cnmprep.errors import InputError, check_array, check_shape
from cnmprep.formats.chunks import StoredChunk
from cnmprep.formats.schema import plane_normal_table

__all__ = ["ShardFrame", "cnm_tables", "plane_rows"]


@dataclasses.dataclass(frozen=True)
class ShardFrame:
    """One frame at the shard size, as a shard stores it; checked at construction (:class:`InputError` naming
    the field, with the expected and the actual).

    Convention: camera frame x right, y down, z forward (OpenCV); pixel centres at integer coordinates; depth in
    metres, 0 = invalid; the pose is camera-to-world, all NaN when invalid.

    Attributes:
        frame_id: the frame's index in the source sequence.
        depth: (H, W) float metres (float32 from the readers), 0 = invalid.
        K: (3, 3) float64 intrinsics of the depth camera at (W, H).
        cam_to_world: (4, 4) float64 camera-to-world pose; all NaN when invalid (a non-finite pose is stored
            as all NaN).
        color: (H, W, 3) uint8 RGB in the depth camera, or None when only ``color_jpeg`` is given.
        color_jpeg: the source's JPEG bytes of ``color`` (a "jpeg" shard stores them untouched: no
            decode/encode cycle), or None. When both are given they are the same image.
        color_png: the source's PNG bytes of ``color`` (which must be given too), stored as they are by a "png"
            shard, or None.
        timestamp: seconds, NaN if the source has none.
        color_lossless: whether the source colour is lossless (PNG, raw): decides the colour encoding of a
            writer made with ``color_encoding="auto"`` at its first frame (None: lossless unless
            ``color_jpeg`` is given).
        stored_depth: the source shard's compressed depth chunk of this frame
            (:meth:`~cnmprep.formats.reader.Shard.depth_chunk`), or None. A writer whose depth is stored the same
            way copies its bytes instead of compressing ``depth`` again, when its values are ``depth`` as the writer
            stores it (otherwise it is ignored).

    >>> import numpy as np
    >>> f = ShardFrame(frame_id=3, depth=np.ones((2, 4), np.float32), K=np.eye(3), cam_to_world=np.eye(4),
    ...                color=np.zeros((2, 4, 3), np.uint8))
    >>> f.size, f.pose_valid
    ((4, 2), True)
    >>> ShardFrame(frame_id=3, depth=np.ones((2, 4), np.float32), K=np.eye(3), cam_to_world=np.eye(4),
    ...            color=np.zeros((2, 5, 3), np.uint8))
    Traceback (most recent call last):
    ...
    cnmprep.errors.InputError: color: expected shape (H=2, W=4, 3), got (2, 5, 3)
    """

    frame_id: int
    depth: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray
    color: np.ndarray | None = None
    color_jpeg: bytes | None = None
    color_png: bytes | None = None
    timestamp: float = float("nan")
    color_lossless: bool | None = None
    stored_depth: StoredChunk | None = None

    def __post_init__(self) -> None:
        if isinstance(self.frame_id, bool) or not isinstance(self.frame_id, int | np.integer):
            raise InputError(f"frame_id: expected an int, got {type(self.frame_id).__name__}")
        if not 0 <= int(self.frame_id) < 2 ** 62:  # an index in the source sequence
            raise InputError(f"frame_id: expected an index >= 0, got {self.frame_id}")
        sizes = check_shape("depth", self.depth, "H W", kind="fiu")
        check_shape("K", self.K, "3 3", kind="fiu")
        check_shape("cam_to_world", self.cam_to_world, "4 4", kind="fiu")
        if self.color is None and self.color_jpeg is None:
            raise InputError("give color (array), color_jpeg (bytes), or both (the same image)")
        if self.color_png is not None and self.color is None:
            raise InputError("color_png: give the decoded image as color too")
        if self.stored_depth is not None:
            if not isinstance(self.stored_depth, StoredChunk):
                raise InputError("stored_depth: expected a StoredChunk or None, got "
                                 f"{type(self.stored_depth).__name__}")
            check_shape("stored_depth", self.stored_depth.values, "H W", kind="u", sizes=sizes)
        if self.color is not None:
            check_shape("color", self.color, "H W 3", kind="u", sizes=sizes)
            if self.color.dtype != np.uint8:
                raise InputError(f"color: expected dtype uint8, got {self.color.dtype}")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.depth.shape[1]), int(self.depth.shape[0])

    @property
    def pose_valid(self) -> bool:
        """Whether the pose is usable (finite)."""
        return bool(np.all(np.isfinite(self.cam_to_world)))


def cnm_tables(height: int, width: int, max_plane_id: int, *, normal: np.ndarray | None, plane: np.ndarray | None,
               cnm: np.ndarray | None, plane_params: np.ndarray | None, plane_normals: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Check the CNM fields of one frame of a (height, width) CNM shard; return what the shard stores of them:
    the (P, 3) float32 table of each plane's CNM normal and the (P, 4) float32 plane parameters.

    Args:
        normal: (H, W, 3) float local unit normals (camera frame, facing the camera; 0 = undefined).
        plane: (H, W) int plane ids in [0, ``max_plane_id``], 0 = not planar.
        cnm: (H, W, 3) float CNM of ``normal`` and ``plane`` (:func:`cnmprep.geometry.cnm.combine_normals`):
            each plane's normal over the local normals; or instead ``plane_normals``: (P, 3) float, that table
            itself (rows of zeros: the plane's pixels keep their local normals).
        plane_params: (P, 4) float ``(n_x, n_y, n_z, d)`` per plane id 1..P, ``n . X = d`` in the camera frame.
    Raises:
        InputError: naming the field that is missing, of the wrong shape or dtype, or inconsistent.
    """
    h, w = height, width
    if normal is None or plane is None or plane_params is None or (cnm is None) == (plane_normals is None):
        raise InputError("a CNM shard needs normal, plane, plane_params and one of cnm and plane_normals "
                         "for every frame")
    check_array("normal", normal, shape=(h, w, 3), dtype_kind="f")
    check_array("plane", plane, shape=(h, w), dtype_kind="iu")
    if plane.size and (int(plane.min()) < 0 or int(plane.max()) > max_plane_id):
        raise InputError(f"plane: expected ids in [0, {max_plane_id}], got [{plane.min()}, "
                         f"{plane.max()}]")
    if cnm is not None:
        check_array("cnm", cnm, shape=(h, w, 3), dtype_kind="f")
        rest = plane == 0
        if not np.array_equal(np.asarray(cnm)[rest], np.asarray(normal)[rest]):
            raise InputError("cnm: differs from the local normal at non-planar pixels; a shard stores the "
                             "CNM as its planes' normals over the local normals (combine_normals)")
        plane_normals = plane_normal_table(cnm, plane)
    return plane_rows(plane, plane_params, np.asarray(plane_normals))


def plane_rows(plane: np.ndarray, plane_params: np.ndarray, plane_normals: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Check a frame's plane tables against its plane ids and return them as stored: (P, 3) float32 plane
    normals, finite, and (P, 4) float32 plane parameters, finite for every id the frame uses; both with a row
    for each id up to the largest in ``plane`` ((H, W) int, 0 = not planar).

    Raises:
        InputError: naming the table, with the expected and the actual.
    """
    num = int(plane.max()) if plane.size else 0
    if plane.size and plane.dtype.kind == "i" and int(plane.min()) < 0:
        raise InputError(f"plane: expected ids >= 0, got {int(plane.min())}")
    table = np.asarray(plane_normals, dtype=np.float32)
    if table.ndim != 2 or table.shape[1] != 3 or table.shape[0] < num:
        raise InputError(f"plane_normals: expected (P, 3) rows for plane ids 1..{num}, got shape {table.shape}")
    if not np.all(np.isfinite(table)):
        raise InputError("plane_normals: expected finite values, got NaN or infinite ones")
    params = np.asarray(plane_params, dtype=np.float32)
    if params.size % 4:
        raise InputError(f"plane_params: expected (P, 4) values, got shape {params.shape}")
    params = params.reshape(-1, 4)
    if params.shape[0] < num:
        raise InputError(f"plane_params: expected a row for each plane id 1..{num}, got {params.shape[0]} rows")
    used = np.flatnonzero(np.bincount(plane.ravel(), minlength=num + 1)[1:])  # ids present, without a sort
    if not np.all(np.isfinite(params[used])):
        raise InputError("plane_params: expected finite parameters for the planes the frame's pixels use, got NaN "
                         "or infinite ones")
    return table, params
