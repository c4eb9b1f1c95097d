"""Frame windows: a reference frame and its source frames, filtered, written as JSON Lines.

A window is a reference frame id and the ids of its sources. With a middle reference the sources are, in
this order, ``[ref + interval, ref - interval, ref + 2 interval, ref - 2 interval, ...]`` (the release's
2-view evaluation: source 1 is the frame ``interval`` after the reference, source 2 the one before); with a
last reference they are ``[ref - interval, ref - 2 interval, ...]``. Ids are the shard's ``frame_id`` values
(or list positions for splits with ``units="position"``, see :mod:`cnmprep.splits`).

Every candidate window that is dropped is counted under exactly one reason, the first that applies, in
the order of :data:`FILTERS`: a frame missing from the shard, a frame with an invalid pose, a reference
depth valid fraction below ``min_valid_depth``, a source closer than ``min_motion`` or farther than
``max_motion`` from the reference (DeepVideoMVS pose distance, :func:`cnmprep.geometry.camera.pose_distance`).

Output (``docs/windows.md``): one JSON object per line, ``{"scan", "shard", "ref", "sources", "split",
"ref_valid_depth", "motion"}``, sorted by scan name then reference id; the settings and counters go to the
side file ``<output stem>.settings.json``, written last, which marks the output complete.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cnmprep import __version__
from cnmprep.errors import DatasetError, InputError, ShardError, check_array
from cnmprep.geometry.camera import pose_distance
from cnmprep.limits import MAX_WINDOW_LINE_BYTES
from cnmprep.names import scan_name_problem
from cnmprep.progress import report_frames
from cnmprep.shards import atomic_replace, file_sha256, open_shard, temporary_path
from cnmprep.splits import Split, all_scans

__all__ = ["FILTERS", "KEYFRAME_DISTANCE", "REFERENCES", "SELECTIONS", "WINDOW_KEYS", "WINDOWS_FORMAT",
           "WINDOWS_FORMAT_VERSION", "empty_counters", "frame_table_job", "frame_valid_depth_fraction", "FrameTable",
           "FrameTableTask", "generate_windows", "iter_window_records", "pose_distances", "read_frame_table",
           "read_windows", "run_settings", "ScanWindows", "select_keyframes", "settings_path", "Window",
           "window_lines", "window_records", "WindowConfig", "windows_for_table", "windows_output_state",
           "WindowsSummary", "write_windows"]

WINDOWS_FORMAT = "cnmprep-windows"
WINDOWS_FORMAT_VERSION = 1
#: Reasons a candidate window is dropped, in the order they are tested (each window counts under one).
FILTERS = ("missing_frames", "invalid_pose", "low_valid_depth", "too_little_motion", "too_much_motion")
REFERENCES = ("middle", "last")
SELECTIONS = ("interval", "pose")
KEYFRAME_DISTANCE = 0.1  # DeepVideoMVS's keyframe threshold


@dataclass(frozen=True)
class WindowConfig:
    """How windows are formed and filtered.

    Attributes:
        interval: frames (ids, or positions) between consecutive views; paper: 10.
        views: frames per window including the reference; 3, 5 or 7 for a middle reference (odd), any >= 2
            for a last reference. Paper: 3.
        reference: ``"middle"`` (paper) or ``"last"``.
        stride: reference candidates are the frame ids (positions) divisible by ``stride``; None takes the
            split's ``ref_step`` (3 for the 7-Scenes protocol) or 1. Not applied to explicit frame lists.
        min_valid_depth: minimum fraction (0..1) of reference depth pixels that are valid (non-zero).
        min_motion: minimum pose distance (metres-like, DeepVideoMVS) between the reference and every source.
        max_motion: maximum pose distance between the reference and every source; None = no limit.
        select: ``"interval"`` (sources at fixed id offsets, the paper) or ``"pose"`` (DeepVideoMVS keyframes: a
            frame becomes a keyframe when its pose distance to the previous keyframe is at least
            ``keyframe_distance``; references are keyframes and their sources the neighbouring keyframes,
            ordered by pose distance to the reference, as DeepVideoMVS's keyframe buffer and SimpleRecon's
            tuples).
        keyframe_distance: the keyframe threshold of ``select="pose"`` (pose distance, metres-like); 0.1 as
            DeepVideoMVS.
    """

    interval: int = 10
    views: int = 3
    reference: str = "middle"
    stride: int | None = None
    min_valid_depth: float = 0.0
    min_motion: float = 0.0
    max_motion: float | None = None
    select: str = "interval"
    keyframe_distance: float = KEYFRAME_DISTANCE

    def __post_init__(self) -> None:
        if self.select not in SELECTIONS:
            raise InputError(f"select: expected one of {SELECTIONS}, got {self.select!r}")
        if not (np.isfinite(self.keyframe_distance) and self.keyframe_distance > 0):
            raise InputError(f"keyframe_distance: expected a finite value > 0, got {self.keyframe_distance}")
        if not isinstance(self.interval, int) or self.interval < 1:
            raise InputError(f"interval: expected an integer >= 1, got {self.interval!r}")
        if self.reference not in REFERENCES:
            raise InputError(f"reference: expected one of {REFERENCES}, got {self.reference!r}")
        if not isinstance(self.views, int) or self.views < 2:
            raise InputError(f"views: expected an integer >= 2, got {self.views!r}")
        if self.reference == "middle" and self.views % 2 == 0:
            raise InputError(f"views: a middle reference needs an odd number of views (3, 5, 7), got {self.views}")
        if self.stride is not None and (not isinstance(self.stride, int) or self.stride < 1):
            raise InputError(f"stride: expected an integer >= 1 or None, got {self.stride!r}")
        if not 0.0 <= self.min_valid_depth <= 1.0:
            raise InputError(f"min_valid_depth: expected a fraction in [0, 1], got {self.min_valid_depth}")
        if not self.min_motion >= 0.0:
            raise InputError(f"min_motion: expected >= 0, got {self.min_motion}")
        if self.max_motion is not None and not self.max_motion >= self.min_motion:
            raise InputError(f"max_motion: expected >= min_motion ({self.min_motion}), got {self.max_motion}")

    def source_offsets(self) -> tuple[int, ...]:
        """Offsets of the sources from the reference, in source order (see the module docstring); for
        ``select="pose"`` the offsets in keyframes (neighbouring keyframes), before ordering by distance."""
        if self.reference == "middle":
            out: list[int] = []
            step = 1 if self.select == "pose" else self.interval
            for k in range(1, (self.views - 1) // 2 + 1):
                out += [k * step, -k * step]
            return tuple(out)
        return tuple(-k * (1 if self.select == "pose" else self.interval) for k in range(1, self.views))

    def rule(self) -> dict:
        """The selection rule, as recorded in the header line of a windows file."""
        if self.select == "pose":
            return {"select": "pose", "keyframe_distance": self.keyframe_distance,
                    "distance": "sqrt(|t|^2 + r^2), r = sqrt(2 (1 - tr(R)/3)) of the relative pose (DeepVideoMVS)",
                    "keyframe": "first valid pose; then each frame at distance >= keyframe_distance from the "
                                "previous keyframe", "reference": self.reference, "views": self.views,
                    "sources": "the neighbouring keyframes (before and after for a middle reference, before for a "
                               "last one), ordered by pose distance to the reference"}
        return {"select": "interval", "interval": self.interval, "reference": self.reference, "views": self.views,
                "source_offsets": list(self.source_offsets())}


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


def window_lines(windows: ScanWindows, shard_field: str, split_name: str) -> Iterator[str]:
    """The JSON Lines text of one scan's windows (no newline): ``json.dumps(record, separators=(",", ":"))``
    of each :func:`window_records` object, formatted directly (several times faster on millions of lines)."""
    head = (f'{{"scan":{json.dumps(windows.scan)},"shard":{json.dumps(shard_field)},"ref":')
    tail_split = f',"split":{json.dumps(split_name)},"ref_valid_depth":'
    for ref, sources, motion, valid in zip(windows.refs.tolist(), windows.sources.tolist(),
                                           np.round(windows.motion, 4).tolist(),
                                           np.round(windows.ref_valid_depth, 4).tolist()):
        yield (f'{head}{ref},"sources":[{",".join(map(str, sources))}]{tail_split}{valid!r},'
               f'"motion":[{",".join(map(repr, motion))}]}}')


def window_records(windows: ScanWindows, shard_field: str, split_name: str) -> Iterator[dict]:
    """The JSON Lines objects of one scan's windows (``shard_field``: the shard path to write)."""
    for ref, sources, motion, valid in zip(windows.refs.tolist(), windows.sources.tolist(),
                                           np.round(windows.motion, 4).tolist(),
                                           np.round(windows.ref_valid_depth, 4).tolist()):
        yield {"scan": windows.scan, "shard": shard_field, "ref": ref, "sources": sources, "split": split_name,
               "ref_valid_depth": valid, "motion": motion}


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


def settings_path(output: str | Path) -> Path:
    """The side file of a windows output: ``<output stem>.settings.json`` in the same folder."""
    output = Path(output)
    return output.with_name(f"{output.stem}.settings.json")


def run_settings(config: WindowConfig, split: Split, shard_dir: str | Path) -> dict:
    """The settings recorded in the side file; a re-run with equal settings resumes (skips)."""
    return {"window": asdict(config), "split": split.describe(), "shard_dir": str(Path(shard_dir).resolve()),
            "source_offsets": list(config.source_offsets()), "selection": config.rule()}


def write_windows(output: str | Path, windows: list[ScanWindows], summary: WindowsSummary, settings: dict,
                  split_name: str) -> Path:
    """Write the JSON Lines file and then its settings side file, each atomically.

    The first line of the JSON Lines file is a header object (``format``, ``format_version``, ``split`` and
    ``selection``: the rule that chose the sources, :meth:`WindowConfig.rule`); it has no ``ref`` key, so
    :func:`iter_window_records` skips it. Every other line is one window.

    ``shard`` fields are written relative to the output's folder (POSIX separators). The side file holds
    ``format``, ``format_version``, ``settings``, ``counters``, ``per_scan``, the scan counts, ``failed``,
    ``windows`` (line count), ``sha256`` of the JSON Lines file and ``complete`` (True when no scan failed).
    Returns the side file's path.
    """
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(output)
    base = output.parent.resolve()
    count = 0
    header = {"format": WINDOWS_FORMAT, "format_version": WINDOWS_FORMAT_VERSION, "split": split_name,
              "selection": settings.get("selection")}
    with open(tmp, "w") as fh:
        fh.write(json.dumps(header, separators=(",", ":"), sort_keys=True) + "\n")  # no "ref": not a window
        for scan_windows in windows:
            rel = Path(os.path.relpath(Path(scan_windows.shard).resolve(), base)).as_posix()
            for line in window_lines(scan_windows, rel, split_name):
                fh.write(line)
                fh.write("\n")
                count += 1
    atomic_replace(tmp, output)
    side = {
        "format": WINDOWS_FORMAT, "format_version": WINDOWS_FORMAT_VERSION, "output": output.name,
        "settings": settings, "counters": summary.counters, "scans": summary.scans,
        "scans_not_in_split": summary.scans_not_in_split,
        "split_scans_without_shard": summary.split_scans_without_shard, "failed": summary.failed,
        "per_scan": summary.per_scan, "windows": count, "sha256": file_sha256(output),
        "complete": not summary.failed, "created_by": f"cnmprep {__version__}",
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path = settings_path(output)
    tmp_side = temporary_path(path)
    tmp_side.write_text(json.dumps(side, indent=2, sort_keys=True))
    atomic_replace(tmp_side, path)
    return path


def windows_output_state(output: str | Path, settings: dict) -> str:
    """What is already at ``output``.

    Returns:
        ``"absent"``; ``"done"`` (complete, same settings, checksum matches: a re-run skips it);
        ``"different"`` (complete but made with other settings: only ``--overwrite`` replaces it);
        ``"incomplete"`` (a run that had failed scans, a file without its side file, a checksum mismatch,
        or an unreadable side file: a re-run recomputes it).
    """
    output = Path(output)
    side = settings_path(output)
    if not output.exists() and not side.exists():
        return "absent"
    try:
        data = json.loads(side.read_text())
    except (OSError, json.JSONDecodeError):
        return "incomplete"
    if (data.get("format") != WINDOWS_FORMAT or not data.get("complete") or not output.exists()
            or file_sha256(output) != data.get("sha256")):
        return "incomplete"
    return "done" if data.get("settings") == settings else "different"


WINDOW_KEYS = ("scan", "shard", "ref", "sources")  # the keys every reader of a windows file needs


def iter_window_records(path: str | Path, required: Iterable[str] = WINDOW_KEYS) -> Iterator[tuple[int, dict]]:
    """(line number, record) of every window of a windows JSON Lines file, in file order.

    Blank lines and a leading header object without ``ref`` (settings) are skipped. Every other line must be
    a UTF-8 JSON object (at most :data:`MAX_WINDOW_LINE_BYTES`) with the ``required`` keys, a valid scan
    name in ``scan``, an int ``ref`` and a list of int ``sources`` (not booleans), none equal to ``ref`` and
    no two equal. Raises :class:`~cnmprep.errors.DatasetError` naming the file and line otherwise.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "windows file not found")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DatasetError(path, f"cannot read windows file: {exc.strerror or exc}") from exc
    required = tuple(required)
    seen_data = False
    for number, data in enumerate(raw.splitlines(), start=1):
        if len(data) > MAX_WINDOW_LINE_BYTES:
            raise DatasetError(path, f"line {number}: {len(data)} bytes, more than a window line can hold "
                                     f"({MAX_WINDOW_LINE_BYTES})")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise DatasetError(path, f"line {number}: not UTF-8 text (byte {exc.start})") from None
        if not text.strip():
            continue
        try:
            record = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DatasetError(path, f"line {number}: not valid JSON ({exc.msg})") from None
        except RecursionError:
            raise DatasetError(path, f"line {number}: JSON nested too deeply") from None
        if not isinstance(record, dict):
            raise DatasetError(path, f"line {number}: expected a JSON object, got {type(record).__name__}")
        if not seen_data and "ref" not in record:
            continue  # header line with the settings
        seen_data = True
        missing = [k for k in required if k not in record]
        if missing:
            raise DatasetError(path, f"line {number}: missing key(s) {', '.join(missing)}")
        sources = record["sources"]
        if not isinstance(sources, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in sources):
            raise DatasetError(path, f"line {number}: 'sources' must be a list of frame ids, got {sources!r}"[:300])
        ref = record["ref"]
        if not isinstance(ref, int) or isinstance(ref, bool):
            raise DatasetError(path, f"line {number}: 'ref' must be a frame id, got {ref!r}"[:300])
        if ref in sources:
            raise DatasetError(path, f"line {number}: source frame {ref} is the reference itself")
        if len(set(sources)) != len(sources):
            raise DatasetError(path, f"line {number}: 'sources' lists a frame twice: {sources}")
        if "scan" in record:
            problem = scan_name_problem(record["scan"])
            if problem is not None:
                raise DatasetError(path, f"line {number}: {problem}")
        for key in ("shard", "split"):
            if key in record and not isinstance(record[key], str):
                raise DatasetError(path, f"line {number}: {key!r} must be a string, got {type(record[key]).__name__}")
        yield number, record


@dataclass(frozen=True)
class Window:
    """One window: ``shard`` is an absolute path; ``ref`` and ``sources`` are frame ids."""

    scan: str
    shard: Path
    ref: int
    sources: tuple[int, ...]
    split: str
    line: int


def read_windows(path: str | Path, split: str | None = None) -> list[Window]:
    """The windows of a JSON Lines windows file, in file order.

    Args:
        path: the ``.jsonl`` file. Blank lines and a leading header object without ``ref`` (settings) are
            skipped; every other line must be an object with ``scan``, ``shard``, ``ref``, ``sources``.
        split: keep only windows whose ``split`` equals this (None or "" keeps all).
    Returns:
        list of :class:`Window` with shard paths resolved against the file's folder.
    Raises:
        DatasetError naming the file and line on a malformed line.
    """
    path = Path(path)
    out: list[Window] = []
    for lineno, obj in iter_window_records(path):
        win_split = str(obj.get("split", ""))
        if split and win_split != split:
            continue
        out.append(Window(scan=str(obj["scan"]), shard=(path.parent / obj["shard"]).resolve(), ref=obj["ref"],
                          sources=tuple(obj["sources"]), split=win_split, line=lineno))
    return out
