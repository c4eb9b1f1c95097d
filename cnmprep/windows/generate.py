"""Windows of one frame table (interval or pose selection, the filters and their counters) and of many."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.formats.splits import Split, all_scans
from cnmprep.geometry.camera import pose_distance
from cnmprep.windows.config import FILTERS, WindowConfig
from cnmprep.windows.tables import FrameTable

__all__ = ["empty_counters", "generate_windows", "pose_distances", "ScanWindows", "select_keyframes",
           "windows_for_table", "WindowsSummary"]


@dataclass
class ScanWindows:
    """The kept windows of one scan and the counters of its candidates.

    Attributes:
        scan, shard: as in the :class:`FrameTable`.
        refs: (M,) int64 reference frame ids, ascending.
        sources: (M, S) int64 source frame ids in source order.
        motion: (M, S) float64 pose distance from the reference to each source.
        ref_valid_depth: (M,) float64 valid depth fraction of the reference.
        counters: ``candidates``, one entry per :data:`FILTERS` reason, ``kept``.
    """

    scan: str
    shard: str
    refs: np.ndarray
    sources: np.ndarray
    motion: np.ndarray
    ref_valid_depth: np.ndarray
    counters: dict[str, int] = field(default_factory=dict)


def empty_counters() -> dict[str, int]:
    """A counter dict with every key at zero: ``candidates``, each reason of :data:`FILTERS`, ``kept``."""
    return {"candidates": 0, **{k: 0 for k in FILTERS}, "kept": 0}


def _lookup(frame_ids: np.ndarray, wanted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions of ``wanted`` ids in sorted ``frame_ids`` and whether each is present."""
    if len(frame_ids) == 0:
        return np.zeros(wanted.shape, dtype=np.int64), np.zeros(wanted.shape, dtype=bool)
    pos = np.clip(np.searchsorted(frame_ids, wanted), 0, len(frame_ids) - 1)
    return pos, frame_ids[pos] == wanted


def pose_distances(cam_to_world: np.ndarray, ref_pos: np.ndarray, src_pos: np.ndarray) -> np.ndarray:
    """:func:`~cnmprep.geometry.camera.pose_distance` between reference and source frames of one table.

    Args:
        cam_to_world: (N, 4, 4) float64 valid poses.
        ref_pos: (M,) positions of the references; src_pos: (M, S) positions of their sources.
    Returns:
        (M, S) float64 ``sqrt(|t|^2 + r^2)`` of ``inv(src) @ ref`` with ``r = sqrt(2 (1 - tr(R) / 3))``.
    """
    check_array("cam_to_world", cam_to_world, shape=(None, 4, 4), dtype_kind="f")
    if len(ref_pos) == 0:
        return np.zeros((0, src_pos.shape[1] if src_pos.ndim == 2 else 0))
    return np.asarray(pose_distance(cam_to_world[src_pos], cam_to_world[ref_pos][:, None]))


def select_keyframes(cam_to_world: np.ndarray, pose_valid: np.ndarray, threshold: float) -> np.ndarray:
    """Positions of the DeepVideoMVS keyframes of a sequence, in order.

    The first frame with a valid pose is a keyframe; each later valid frame whose pose distance
    (:func:`~cnmprep.geometry.camera.pose_distance`) to the previous keyframe is at least ``threshold`` is the
    next one. Frames with invalid poses are never keyframes.

    Args:
        cam_to_world: (N, 4, 4) float64 poses in sequence order. pose_valid: (N,) bool.
        threshold: pose distance > 0.
    Returns:
        (K,) int64 positions into the sequence, ascending.
    """
    check_array("cam_to_world", cam_to_world, shape=(None, 4, 4), dtype_kind="f")
    check_array("pose_valid", pose_valid, shape=(len(cam_to_world),), dtype_kind="b")
    if not (np.isfinite(threshold) and threshold > 0):
        raise InputError(f"threshold: expected a finite value > 0, got {threshold}")
    candidates = np.flatnonzero(pose_valid)
    if len(candidates) == 0:
        return np.zeros(0, dtype=np.int64)
    keyframes = [int(candidates[0])]
    i, look = 1, 64
    while i < len(candidates):  # vectorised look-ahead: distances from the last keyframe to the next frames
        chunk = candidates[i:i + look]
        hits = np.flatnonzero(np.asarray(pose_distance(cam_to_world[keyframes[-1]], cam_to_world[chunk])) >= threshold)
        if hits.size:
            keyframes.append(int(chunk[hits[0]]))
            i += int(hits[0]) + 1
            look = 64
        else:
            i += len(chunk)
            look *= 2
    return np.asarray(keyframes, dtype=np.int64)


def _motion_filter(motion: np.ndarray, config: WindowConfig, counters: dict[str, int]) -> np.ndarray:
    """(N,) bool: windows whose (N, S) source ``motion`` is within [min_motion, max_motion]; counts the
    dropped ones in ``counters`` (``too_little_motion``, ``too_much_motion``) and the ``kept``."""
    enough = np.all(motion >= config.min_motion, axis=1)
    counters["too_little_motion"] = int(np.count_nonzero(~enough))
    not_too_much = np.ones(len(motion), dtype=bool) if config.max_motion is None else np.all(
        motion <= config.max_motion, axis=1)
    counters["too_much_motion"] = int(np.count_nonzero(enough & ~not_too_much))
    keep = enough & not_too_much
    counters["kept"] = int(np.count_nonzero(keep))
    return keep


def _pose_windows(table: FrameTable, config: WindowConfig, split: Split) -> ScanWindows:
    """:func:`windows_for_table` for ``config.select == "pose"``."""
    if split.frames is not None or split.units == "position":
        raise InputError(f"--select pose chooses its own references (keyframes): it takes a scan list split, not "
                         f"the frame list or protocol {split.name!r}")
    offsets = np.asarray(config.source_offsets(), dtype=np.int64)
    counters = empty_counters()
    keys = select_keyframes(table.cam_to_world, table.pose_valid, config.keyframe_distance)
    step = config.stride or split.ref_step or 1
    ref_k = np.arange(0, len(keys), step, dtype=np.int64)
    src_k = ref_k[:, None] + offsets[None, :]
    present = np.all((src_k >= 0) & (src_k < len(keys)), axis=1) if len(offsets) else np.ones(len(ref_k), bool)
    counters["candidates"] = len(ref_k)
    counters["missing_frames"] = int(np.count_nonzero(~present))  # too few keyframes before / after
    ref_k, src_k = ref_k[present], src_k[present]
    ref_pos, src_pos = keys[ref_k], keys[src_k]
    depth_ok = table.valid_depth[ref_pos] >= config.min_valid_depth
    counters["low_valid_depth"] = int(np.count_nonzero(~depth_ok))
    ref_pos, src_pos = ref_pos[depth_ok], src_pos[depth_ok]
    motion = pose_distances(table.cam_to_world, ref_pos, src_pos).reshape(len(ref_pos), len(offsets))
    order = np.argsort(motion, axis=1, kind="stable")  # sources by distance to the reference
    motion = np.take_along_axis(motion, order, axis=1)
    src_pos = np.take_along_axis(src_pos, order, axis=1)
    keep = _motion_filter(motion, config, counters)
    ids = table.frame_ids
    return ScanWindows(scan=table.scan, shard=table.shard, refs=ids[ref_pos[keep]], sources=ids[src_pos[keep]],
                       motion=motion[keep], ref_valid_depth=table.valid_depth[ref_pos[keep]], counters=counters)


def windows_for_table(table: FrameTable, config: WindowConfig, split: Split | None = None) -> ScanWindows:
    """Candidate windows of one scan, filtered, with counters.

    Candidates: the explicit reference frames of a frame-list split, else every frame id (or list position
    for ``split.units == "position"``) divisible by the stride. Sources at ``ref + offset`` for the offsets
    of :meth:`WindowConfig.source_offsets`. With ``config.select == "pose"``: every ``stride``-th keyframe of
    :func:`select_keyframes` (frames with invalid poses are never candidates), sources the neighbouring
    keyframes ordered by pose distance to the reference; a frame-list or position split raises InputError.
    """
    split = split or all_scans()
    if not isinstance(table, FrameTable):
        raise InputError(f"table: expected a FrameTable, got {type(table).__name__}")
    if config.select == "pose":
        return _pose_windows(table, config, split)
    ids = table.frame_ids
    n = len(ids)
    offsets = np.asarray(config.source_offsets(), dtype=np.int64)
    step = config.stride or split.ref_step or 1
    counters = empty_counters()
    num_sources = len(offsets)
    if n == 0:
        candidates = len(split.frames.get(table.scan, ())) if split.frames is not None else 0
        counters["candidates"] = counters["missing_frames"] = candidates
        empty = np.zeros((0, num_sources))
        return ScanWindows(scan=table.scan, shard=table.shard, refs=np.zeros(0, np.int64),
                           sources=empty.astype(np.int64), motion=empty, ref_valid_depth=np.zeros(0),
                           counters=counters)
    if split.units == "position":
        ref_pos = np.arange(0, n, step, dtype=np.int64)
        ref_ids = ids[ref_pos]
        src_pos = ref_pos[:, None] + offsets[None, :]
        present = np.all((src_pos >= 0) & (src_pos < n), axis=1)
        src_pos = np.clip(src_pos, 0, n - 1)
    else:
        if split.frames is not None:
            ref_ids = np.asarray(split.frames.get(table.scan, ()), dtype=np.int64)
        else:
            ref_ids = ids[ids % step == 0]
        ref_pos, ref_present = _lookup(ids, ref_ids)
        src_pos, src_present = _lookup(ids, ref_ids[:, None] + offsets[None, :])
        present = ref_present & np.all(src_present, axis=1)
    counters["candidates"] = len(ref_ids)
    keep = present
    counters["missing_frames"] = int(np.count_nonzero(~keep))

    poses_ok = table.pose_valid[ref_pos] & np.all(table.pose_valid[src_pos], axis=1)
    counters["invalid_pose"] = int(np.count_nonzero(keep & ~poses_ok))
    keep = keep & poses_ok

    depth_ok = table.valid_depth[ref_pos] >= config.min_valid_depth
    counters["low_valid_depth"] = int(np.count_nonzero(keep & ~depth_ok))
    keep = keep & depth_ok

    ref_pos, src_pos, ref_ids = ref_pos[keep], src_pos[keep], ref_ids[keep]
    motion = pose_distances(table.cam_to_world, ref_pos, src_pos).reshape(len(ref_pos), num_sources)
    keep = _motion_filter(motion, config, counters)
    return ScanWindows(scan=table.scan, shard=table.shard, refs=ref_ids[keep], sources=ids[src_pos[keep]],
                       motion=motion[keep], ref_valid_depth=table.valid_depth[ref_pos[keep]], counters=counters)


@dataclass
class WindowsSummary:
    """Totals of a ``make-windows`` run.

    Attributes:
        counters: summed window counters (``candidates``, each reason, ``kept``).
        per_scan: scan -> its counters.
        scans: shards whose windows were generated. scans_not_in_split: shards skipped by the split.
        split_scans_without_shard: scans the split lists that have no shard. failed: scan -> error line.
    """

    counters: dict[str, int] = field(default_factory=empty_counters)
    per_scan: dict[str, dict[str, int]] = field(default_factory=dict)
    scans: int = 0
    scans_not_in_split: int = 0
    split_scans_without_shard: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    def add(self, windows: ScanWindows) -> None:
        self.per_scan[windows.scan] = dict(windows.counters)
        for k, v in windows.counters.items():
            self.counters[k] += v
        self.scans += 1

    def lines(self) -> list[str]:
        """Human-readable summary: failures, then the window counters, then the scan counters."""
        out = [f"FAILED {scan}: {err}" for scan, err in sorted(self.failed.items())]
        c = self.counters
        out.append(f"windows: {c['kept']} kept of {c['candidates']} candidates; dropped: "
                   + ", ".join(f"{c[k]} {k.replace('_', ' ')}" for k in FILTERS))
        out.append(f"scans: {self.scans} used, {self.scans_not_in_split} not in the split, "
                   f"{len(self.split_scans_without_shard)} in the split without a shard, {len(self.failed)} failed")
        return out


def generate_windows(tables: Iterable[FrameTable], config: WindowConfig, split: Split | None = None,
                     shard_scans: Iterable[str] = ()) -> tuple[list[ScanWindows], WindowsSummary]:
    """Windows of every table the split includes, sorted by scan name, with the run's summary.

    ``shard_scans``: further scans known to have a shard (e.g. ones that failed to read), so that they are
    not reported as split scans without a shard.
    """
    split = split or all_scans()
    summary = WindowsSummary()
    out = []
    seen = set()
    for table in sorted(tables, key=lambda t: t.scan):
        if table.scan in seen:
            raise InputError(f"scan {table.scan!r} appears twice ({table.shard})")
        seen.add(table.scan)
        if not split.includes(table.scan):
            summary.scans_not_in_split += 1
            continue
        windows = windows_for_table(table, config, split)
        summary.add(windows)
        out.append(windows)
    if split.scans is not None:
        seen.update(shard_scans)
        summary.split_scans_without_shard = [s for s in split.scans if s not in seen]
    return out, summary
