"""The frame table of a shard (ids, poses, valid-depth fractions): what window generation reads, one task per shard."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cnmprep.errors import InputError, ShardError, check_array
from cnmprep.formats.reader import open_shard
from cnmprep.progress import report_frames

__all__ = ["frame_table_job", "frame_valid_depth_fraction", "FrameTable", "FrameTableTask", "read_frame_table"]


@dataclass
class FrameTable:
    """Per-frame metadata of one shard, all that window generation needs.

    Attributes:
        scan: scan name. shard: path of the shard file.
        frame_ids: (N,) int64 unique source frame ids; the table is kept sorted by them.
        cam_to_world: (N, 4, 4) float64 camera-to-world poses, all NaN where invalid.
        pose_valid: (N,) bool; set False here too for any pose that is not finite or not invertible.
        valid_depth: (N,) float64 fraction of depth pixels that are valid (non-zero), in [0, 1].
    """

    scan: str
    shard: str
    frame_ids: np.ndarray
    cam_to_world: np.ndarray
    pose_valid: np.ndarray
    valid_depth: np.ndarray

    def __post_init__(self) -> None:
        check_array("frame_ids", self.frame_ids, ndim=1, dtype_kind="iu")
        n = len(self.frame_ids)
        check_array("cam_to_world", self.cam_to_world, shape=(n, 4, 4), dtype_kind="f")
        check_array("pose_valid", self.pose_valid, shape=(n,), dtype_kind="b")
        check_array("valid_depth", self.valid_depth, shape=(n,), dtype_kind="f")
        order = np.argsort(self.frame_ids, kind="stable")
        self.frame_ids = np.asarray(self.frame_ids, dtype=np.int64)[order]
        if n > 1 and np.any(np.diff(self.frame_ids) == 0):
            raise InputError(f"{self.shard}: frame ids are not unique")
        self.cam_to_world = np.asarray(self.cam_to_world, dtype=np.float64)[order]
        # A pose flagged valid must also be finite and invertible: never trust the flag alone.
        finite = np.all(np.isfinite(self.cam_to_world), axis=(1, 2))
        det = np.linalg.det(np.where(finite[:, None, None], self.cam_to_world, np.eye(4)))
        self.pose_valid = np.asarray(self.pose_valid, dtype=bool)[order] & finite & (np.abs(det) > 1e-12)
        self.valid_depth = np.asarray(self.valid_depth, dtype=np.float64)[order]

    def __len__(self) -> int:
        return len(self.frame_ids)


def frame_valid_depth_fraction(depth: np.ndarray) -> float:
    """Fraction of pixels of an (H, W) depth map (metres, 0 = invalid) that are valid (finite and > 0)."""
    check_array("depth", depth, ndim=2, dtype_kind="fiu")
    if depth.size == 0:
        raise InputError("depth: expected a non-empty image, got shape (0, ...)")
    valid = np.isfinite(depth) & (depth > 0) if depth.dtype.kind == "f" else depth > 0
    return float(np.count_nonzero(valid)) / depth.size


def read_frame_table(shard_path: str | Path, progress: Callable[[int], None] | None = None) -> FrameTable:
    """Read one shard's frame ids, poses and per-frame valid depth fraction (depth is decoded frame by frame).

    Args:
        shard_path: a complete shard file.
        progress: optional callable receiving the number of frames just read (for progress bars).
    Raises:
        ShardError: the file is not a complete, readable shard.
    """
    shard = open_shard(shard_path)
    try:
        valid = np.empty(len(shard), dtype=np.float64)
        for i in range(len(shard)):
            valid[i] = frame_valid_depth_fraction(shard.read(i, fields=("depth",))["depth"])
            if progress is not None:
                progress(1)
        return FrameTable(scan=shard.scan, shard=str(shard.path), frame_ids=shard.frame_ids,
                          cam_to_world=shard.cam_to_world, pose_valid=shard.pose_valid, valid_depth=valid)
    except (OSError, KeyError, ValueError) as exc:
        raise ShardError(shard_path, f"cannot read frames: {exc}") from exc
    finally:
        shard.close()


@dataclass(frozen=True)
class FrameTableTask:
    """The per-scan work of ``make-windows``: read one shard's :class:`FrameTable`."""

    scan: str
    source: str


def frame_table_job(task: FrameTableTask) -> dict:
    """Job function for :func:`pipelines.runner.run_scan_tasks`: ``{"scan", "status", "frames", "table"}``."""

    start = time.perf_counter()
    table = read_frame_table(task.source, progress=report_frames)
    return {"scan": task.scan, "status": "ok", "frames": len(table), "table": table,
            "invalid_poses": int((~table.pose_valid).sum()), "seconds": time.perf_counter() - start}
