"""The frame record that travels from the jobs to the shard writer: one frame at the shard's size.

A dataset reader streams :class:`cnmprep.datasets.base.Frame` (the source's sizes and cameras); the convert
job resamples each into the depth camera at the shard size and hands a :class:`ShardFrame` to
:meth:`cnmprep.formats.writer.ShardWriter.add`; ``build-cnm`` makes the same record from a shard's frame (or a
raw scan's) and adds the CNM fields.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cnmprep.errors import InputError, check_shape

__all__ = ["ShardFrame"]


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

    def __post_init__(self) -> None:
        if isinstance(self.frame_id, bool) or not isinstance(self.frame_id, int | np.integer):
            raise InputError(f"frame_id: expected an int, got {type(self.frame_id).__name__}")
        sizes = check_shape("depth", self.depth, "H W", kind="fiu")
        check_shape("K", self.K, "3 3", kind="fiu")
        check_shape("cam_to_world", self.cam_to_world, "4 4", kind="fiu")
        if self.color is None and self.color_jpeg is None:
            raise InputError("give color (array), color_jpeg (bytes), or both (the same image)")
        if self.color_png is not None and self.color is None:
            raise InputError("color_png: give the decoded image as color too")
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
