"""Converting raw scans into shards: one job per scan, each writing ``<out_dir>/<scan>.h5`` atomically.

A shard frame has one camera, the depth camera: colour of a different camera (ScanNet's 1296x968 colour)
is resampled into it, and the depth intrinsics are kept. Frames are then resized to the shard size
(``--size``; the depth camera's own size by default) with intrinsics scaled exactly (see
:mod:`cnmprep.resize` for the pixel-centre convention and the depth resampling rule).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from cnmprep.datasets.base import Frame, FrameChecks, FrameValidator, ScanReader
from cnmprep.datasets.imageio import jpeg_size, png_size
from cnmprep.errors import DatasetError, InputError
from cnmprep.files import remove_stale_temporaries
from cnmprep.formats.record import ShardFrame
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import scale_intrinsics
from cnmprep.limits import MAX_SIZE_PIXELS, MAX_SIZE_SIDE
from cnmprep.names import check_scan_name, path_under, scan_name_problem
from cnmprep.progress import report_frames
from cnmprep.resize import DEPTH_METHODS, resample_color_to_depth, resize_color, resize_depth

__all__ = ["COLOR_ENCODINGS", "DATASET_CHOICES", "convert_scan", "ConvertConfig", "expected_frames", "open_reader",
           "plan_convert_tasks", "plan_sources", "prepare_frames", "read_split_file", "ScanTask"]

COLOR_ENCODINGS = ("auto", "jpeg", "png", "raw")
DATASET_CHOICES = ("auto", "scannet", "7scenes", "sun3d", "tum", "simplerecon")


@dataclass
class ConvertConfig:
    """Settings of a conversion; saved in each shard's ``config`` attribute and in the manifest.

    Attributes:
        size: (width, height) of the shard frames in pixels, or None for the depth camera's native size.
        every: keep every ``every``-th frame of each source sequence (by position), >= 1.
        color_encoding: ``"auto"`` (default: a JPEG source is stored as JPEG, its own bytes untouched when the
            frame needs no resampling; a lossless source (PNG) losslessly, as
            :data:`cnmprep.formats.color.LOSSLESS_DEFAULT`), ``"jpeg"`` (encoded bytes, small; source JPEGs at the
            shard size still pass through untouched), ``"png"`` (lossless PNG bytes) or ``"raw"`` ((H, W, 3)
            uint8 arrays, lossless, gzip).
        jpeg_quality: JPEG quality 1-100 of the images that are (re-)encoded as JPEG.
        depth_resize: ``"nearest"`` (every stored value is a measured one) or ``"edge_aware"``
            (bilinear inside smooth regions, nearest at discontinuities and holes).
        intrinsics: ``(fx, fy, cx, cy)`` in pixels at the source image size, for datasets whose camera is not
            known from the files (TUM RGB-D sequences not named ``freiburg1/2/3``); None = the dataset's own.
        allow_missing: a frame missing its colour, depth or pose file is kept, flagged, with an invalid pose
            (black colour, no depth), instead of failing the scan.
        max_translation: a pose farther than this from the world origin (metres) is flagged invalid.
        small_color: ``"error"`` refuses colour smaller than depth; ``"resample"`` upsamples it.
    """

    size: tuple[int, int] | None = None
    every: int = 1
    color_encoding: str = "auto"
    jpeg_quality: int = 95
    depth_resize: str = "nearest"
    intrinsics: tuple[float, float, float, float] | None = None
    allow_missing: bool = False
    max_translation: float = 1000.0
    small_color: str = "error"

    def __post_init__(self) -> None:
        if self.size is not None:
            if (not isinstance(self.size, tuple | list) or len(self.size) != 2
                    or not all(isinstance(s, int | np.integer) and s > 0 for s in self.size)):
                raise InputError(f"size: expected None or (width, height) of positive ints, got {self.size!r}")
            self.size = (int(self.size[0]), int(self.size[1]))
        if not isinstance(self.every, int | np.integer) or self.every < 1:
            raise InputError(f"every: expected an int >= 1, got {self.every!r}")
        if self.color_encoding not in COLOR_ENCODINGS:
            raise InputError(f"color_encoding: expected one of {COLOR_ENCODINGS}, got {self.color_encoding!r}")
        if not isinstance(self.jpeg_quality, int | np.integer) or not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality: expected an int in 1..100, got {self.jpeg_quality!r}")
        if self.depth_resize not in DEPTH_METHODS:
            raise InputError(f"depth_resize: expected one of {DEPTH_METHODS}, got {self.depth_resize!r}")
        if self.intrinsics is not None:
            values = tuple(float(v) for v in self.intrinsics) if isinstance(self.intrinsics, tuple | list) else ()
            if (len(values) != 4 or not all(np.isfinite(values)) or values[0] <= 0 or values[1] <= 0
                    or max(values) > 1e5 or min(values[2:]) < 0):
                raise InputError("intrinsics: expected (fx, fy, cx, cy) finite pixels with fx, fy > 0 and "
                                 f"cx, cy >= 0, got {self.intrinsics!r}")
            self.intrinsics = values
        if self.size is not None and (max(self.size) > MAX_SIZE_SIDE or self.size[0] * self.size[1] > MAX_SIZE_PIXELS):
            raise InputError(f"size: {self.size[0]}x{self.size[1]} is above the limit of {MAX_SIZE_SIDE} pixels per "
                             f"side and {MAX_SIZE_PIXELS} pixels in all")
        self.checks()  # validates max_translation and small_color

    def checks(self) -> FrameChecks:
        """The frame checks these settings ask for."""
        return FrameChecks(max_translation=float(self.max_translation), small_color=self.small_color)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (``size`` as a [width, height] list or None)."""
        out = asdict(self)
        out["size"] = None if self.size is None else list(self.size)
        out["intrinsics"] = None if self.intrinsics is None else list(self.intrinsics)
        return out


@dataclass
class ScanTask:
    """One scan to convert (picklable; the reader is re-created in the worker from ``source``).

    Attributes:
        source: path of the scan (folder or ``.sens`` file).
        dataset: the scan's dataset name (``scannet``, ``7scenes``, ``sun3d``), as detected when planning.
        scan: scan name, also the shard's file stem.
        out_dir: folder of the shards.
        config: the conversion settings.
    """

    source: str
    dataset: str
    scan: str
    out_dir: str
    config: ConvertConfig = field(default_factory=ConvertConfig)

    @property
    def shard_path(self) -> Path:
        return path_under(self.out_dir, f"{check_scan_name(self.scan, self.source)}.h5")


def read_split_file(path: str | Path) -> list[str]:
    """Scan names of a split file, in file order without repeats: the first word of each line (so frame
    lists of ``scan frame`` lines work too); blank lines and ``#`` comments ignored."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read split file: {exc}") from exc
    words = (line.split("#", 1)[0].split() for line in text.splitlines())
    names = list(dict.fromkeys(w[0] for w in words if w))
    if not names:
        raise DatasetError(path, "split file lists no scan names")
    return names


def _find_scans(src: str | Path, dataset: str, split_names: list[str] | None) -> list[ScanReader]:
    from cnmprep.datasets import find_scans  # the readers are listed in cnmprep.datasets.READERS

    return find_scans(src, dataset=dataset, split_names=split_names)


def plan_sources(sources: Sequence[str | Path], dataset: str, split_file: str | Path | None,
                 out_dir: str | Path, config: ConvertConfig) -> tuple[list[ScanTask], dict[str, str]]:
    """Plan every source that can be planned: the tasks, and ``source -> error line`` for those that cannot.

    Same arguments as :func:`plan_convert_tasks`. A source that matches no layout, holds no scan, or
    holds a scan whose name an earlier source already gave is reported in the second value instead of
    stopping the other sources.
    """
    if dataset not in DATASET_CHOICES:
        raise InputError(f"dataset: expected one of {DATASET_CHOICES}, got {dataset!r}")
    if not isinstance(config, ConvertConfig):
        raise InputError(f"config: expected a ConvertConfig, got {type(config).__name__}")
    if not isinstance(sources, Sequence) or isinstance(sources, str | Path):
        raise InputError(f"sources: expected a sequence of paths, got {type(sources).__name__}")
    split_names = read_split_file(split_file) if split_file is not None else None
    tasks: list[ScanTask] = []
    failures: dict[str, str] = {}
    seen: dict[str, str] = {}
    for src in sources:
        try:
            readers = _find_scans(src, dataset, split_names)
            if not readers:
                raise DatasetError(src, f"no {'' if dataset == 'auto' else dataset + ' '}scans found"
                                        + (f" among the {len(split_names)} names of {split_file}" if split_names
                                           else ""))
            found = []
            for reader in readers:
                name = reader.name
                problem = scan_name_problem(name)
                if problem is not None:  # this scan fails; the others of the source are still planned
                    failures[str(reader.path)] = f"{reader.path}: {problem}"
                    continue
                if name in seen:
                    raise DatasetError(reader.path, f"scan name {name!r} is also the name of {seen[name]}; "
                                                    "two scans cannot write one shard")
                # absolute paths: the task may run in a worker process with another working directory
                found.append(ScanTask(source=str(Path(reader.path).resolve()), dataset=reader.dataset or dataset,
                                      scan=name, out_dir=str(Path(out_dir).resolve()), config=config))
        except DatasetError as exc:
            failures[str(src)] = str(exc).splitlines()[0]
            continue
        for task in found:
            seen[task.scan] = task.source
        tasks.extend(found)
    return tasks, failures


def plan_convert_tasks(sources: Sequence[str | Path], dataset: str, split_file: str | Path | None,
                       out_dir: str | Path, config: ConvertConfig) -> list[ScanTask]:
    """One :class:`ScanTask` per scan found under ``sources``, in source order.

    Args:
        sources: dataset roots, scan folders or ``.sens`` files.
        dataset: ``auto`` or a dataset name (see :data:`DATASET_CHOICES`).
        split_file: optional file of scan names restricting what dataset roots yield.
        out_dir: folder the shards go to.
        config: conversion settings shared by every task.
    Raises:
        DatasetError: a source matches no layout, holds no scan, or two scans share a name (the first
            such problem).
    """
    tasks, failures = plan_sources(sources, dataset, split_file, out_dir, config)
    if failures:
        raise DatasetError(None, next(iter(failures.values())))
    return tasks


def open_reader(task: ScanTask) -> ScanReader:
    """The reader of ``task.source`` (re-detected in the worker process)."""
    readers = _find_scans(task.source, task.dataset, None)
    allow_missing = bool(getattr(task.config, "allow_missing", False))
    for reader in readers:
        reader.allow_missing = allow_missing
    found = [r for r in readers if r.name == task.scan]
    if not found and len(readers) == 1:
        check_scan_name(readers[0].name, readers[0].path)
        found = readers
    if not found:
        raise DatasetError(task.source, f"scan {task.scan!r} not found (found {[r.name for r in readers]})")
    reader = found[0]
    if task.config.intrinsics is not None:
        if not hasattr(reader, "set_intrinsics"):
            raise DatasetError(task.source, f"--intrinsics applies to TUM RGB-D sequences only, this is a "
                                            f"{reader.dataset} scan (its intrinsics come from its files)")
        reader.set_intrinsics(task.config.intrinsics)
    return reader


def expected_frames(task: ScanTask) -> int:
    """Frames ``convert_scan(task)`` will write: every ``config.every``-th of the scan's (the progress total;
    reads only the scan's index or header)."""
    return -(-len(open_reader(task)) // task.config.every)


def _frame_file(frame: Frame, reader: ScanReader) -> str:
    return frame.source or str(reader.path)


def _size_text(size: tuple[int, int] | None) -> str:
    return "unknown" if size is None else f"{size[0]}x{size[1]}"


def prepare_frames(reader: ScanReader, config: ConvertConfig,
                   validator: FrameValidator | None = None) -> Iterator[ShardFrame]:
    """The frames of a scan at the shard size, as the records :meth:`ShardWriter.add` writes.

    Each :class:`~cnmprep.formats.record.ShardFrame` has ``frame_id``, ``color`` (H, W, 3) uint8 RGB in the
    depth camera, ``depth`` (H, W) float32 metres (0 = invalid), ``K`` (3, 3) float64 depth intrinsics scaled
    exactly to (W, H), ``cam_to_world`` (4, 4) float64 (all NaN when the source pose is missing or non-finite),
    ``timestamp`` (float seconds, NaN if unknown) and ``color_lossless`` (True: the source colour is not JPEG).
    (W, H) is ``config.size`` or the native depth size. When the source colour is a JPEG that needs no
    resampling (same camera, already (W, H)) and the colour is stored as JPEG (``auto``, ``jpeg``), the record
    also has ``color_jpeg``: the source's bytes, which the shard stores untouched (``color`` is their decoding);
    likewise ``color_png`` for a PNG source stored as PNG (``auto``, ``png``).

    Every frame passes ``validator`` (a :class:`~cnmprep.datasets.base.FrameValidator` of ``config.checks()``
    when None): its counters say which poses were flagged invalid and why.

    Raises:
        DatasetError: naming the frame's file, when a frame's depth or colour size differs from the scan's
            first frame, or a frame has a malformed image or pose, impossible intrinsics or a duplicate id.
    """
    if not isinstance(config, ConvertConfig):
        raise InputError(f"config: expected a ConvertConfig, got {type(config).__name__}")
    for frame, _native_size in _prepare(reader, config, validator):
        yield frame


def _prepare(reader: ScanReader, config: ConvertConfig,
             validator: FrameValidator | None = None) -> Iterator[tuple[ShardFrame, tuple[int, int]]]:
    """:func:`prepare_frames` with each frame's native depth size (width, height)."""
    depth_size = color_size = None
    validator = validator or FrameValidator(config.checks())
    for frame in reader.checked_frames(every=config.every, validator=validator):
        where = _frame_file(frame, reader)
        depth, color = np.asarray(frame.depth), np.asarray(frame.color)
        if depth.ndim != 2:
            raise DatasetError(where, f"depth has shape {depth.shape}, expected (H, W)")
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise DatasetError(where, f"colour has shape {color.shape} {color.dtype}, expected (H, W, 3) uint8")
        pose = np.asarray(frame.cam_to_world, dtype=np.float64)
        if pose.shape != (4, 4):
            raise DatasetError(where, f"pose has shape {pose.shape}, expected 4x4")
        this_depth, this_color = (depth.shape[1], depth.shape[0]), (color.shape[1], color.shape[0])
        if depth_size is None:
            depth_size, color_size = this_depth, this_color
        if this_depth != depth_size:
            raise DatasetError(where, f"depth is {_size_text(this_depth)}, the scan's first frame "
                                      f"{_size_text(depth_size)}: frames of one scan must share a size")
        if this_color != color_size:
            raise DatasetError(where, f"colour is {_size_text(this_color)}, the scan's first frame "
                                      f"{_size_text(color_size)}: frames of one scan must share a size")
        target = config.size or depth_size
        K_depth = np.asarray(frame.K_depth, dtype=np.float64)
        K = scale_intrinsics(K_depth, depth_size, target)
        extrinsic = np.asarray(frame.color_to_depth, dtype=np.float64)
        same_camera = (np.allclose(extrinsic, np.eye(4), atol=1e-9)
                       and np.allclose(scale_intrinsics(frame.K_color, color_size, depth_size), K_depth,
                                       rtol=1e-6, atol=1e-6))
        source_jpeg = getattr(frame, "color_jpeg", None)
        source_png = getattr(frame, "color_png", None)
        unresampled = same_camera and this_color == target
        passthrough = (source_jpeg is not None and unresampled and config.color_encoding in ("auto", "jpeg")
                       and jpeg_size(source_jpeg) == target)
        png_through = (source_png is not None and unresampled and config.color_encoding in ("auto", "png")
                       and png_size(source_png) == target)
        if passthrough or png_through:
            color_out = color  # the decoding of the bytes stored: no resampling, no re-encoding
        elif same_camera:
            color_out = resize_color(color, target)
        else:
            color_out = resample_color_to_depth(color, frame.K_color, K, target, extrinsic)
        yield ShardFrame(
            frame_id=int(frame.frame_id),
            color=np.ascontiguousarray(color_out),
            depth=resize_depth(depth, target, config.depth_resize),
            K=K,
            cam_to_world=pose if np.all(np.isfinite(pose)) else np.full((4, 4), np.nan),
            timestamp=float(frame.timestamp),
            color_lossless=source_jpeg is None,
            color_jpeg=bytes(cast(bytes, source_jpeg)) if passthrough else None,
            color_png=bytes(cast(bytes, source_png)) if png_through else None,
        ), depth_size


def convert_scan(task: ScanTask) -> dict[str, Any]:
    """Convert one scan into ``<task.out_dir>/<task.scan>.h5`` (atomically: temporary name, then rename).

    Returns:
        ``{"scan", "status": "ok", "frames", "invalid_poses", "seconds", "file"}``.
    Raises:
        DatasetError: the source cannot be read, is empty, or is inconsistent; nothing is left under the
            shard's final name (a previous complete shard there is kept).
    """
    if not isinstance(task, ScanTask):
        raise InputError(f"task: expected a ScanTask, got {type(task).__name__}")
    start = time.perf_counter()
    reader = open_reader(task)
    config = task.config
    validator = FrameValidator(config.checks())
    frames = _prepare(reader, config, validator)
    first = next(frames, None)
    if first is None:
        raise DatasetError(task.source, "no frames to convert (empty sequence)")
    width, height = first[0].size
    remove_stale_temporaries(task.shard_path)
    shard_config = config.to_dict() | {"native_size": list(first[1]), "source_frames": len(reader)}
    invalid = 0
    writer = ShardWriter(task.shard_path, scan=task.scan, dataset=task.dataset, source=task.source,
                         width=width, height=height, config=shard_config, color_encoding=config.color_encoding,
                         jpeg_quality=config.jpeg_quality)

    with writer:
        for record, _native_size in itertools.chain([first], frames):
            writer.add(record)
            report_frames(1)
            invalid += int(not record.pose_valid)
    # frames the dataset's association left out (TUM RGB-D) are reported like flagged frames
    note = reader.unmatched_note() if hasattr(reader, "unmatched_note") else ""
    warning = "; ".join(w for w in (validator.summary(), note) if w)
    return {"scan": task.scan, "status": "ok", "frames": writer.num_frames, "invalid_poses": invalid,
            "seconds": time.perf_counter() - start, "file": str(task.shard_path), "warning": warning}
