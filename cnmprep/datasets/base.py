"""The one small interface every dataset reader implements (in the spirit of nerfstudio's dataparsers).

A reader is constructed on one scan (a folder or a ``.sens`` file) and streams :class:`Frame` objects in
source order with bounded memory. Readers never drop frames silently: a frame whose pose is missing or
non-finite is yielded with an all-NaN ``cam_to_world``; a file that cannot be decoded raises
:class:`~cnmprep.errors.DatasetError` naming the file.

Every frame a reader yields passes through one checker, :class:`FrameValidator`, when it is read with
:meth:`ScanReader.checked_frames` (what ``convert`` and ``build-cnm`` call), so a new reader gets the
checks without code of its own: finite positive focal lengths and a principal point inside the image for
both cameras, a pose that is finite, rigid and within :attr:`FrameChecks.max_translation` (otherwise it is
flagged invalid: all NaN, counted by reason), colour at least as large as depth (or resampled, when asked),
and unique frame ids. Readers list their files with :func:`collect_frame_files`, which refuses two files
giving one frame id, and load optional files with :meth:`ScanReader.load_or_flag`, which turns a missing
file into an error naming it or, with ``allow_missing``, into a flagged frame.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, TypeVar

import numpy as np

from cnmprep.errors import DatasetError, InputError
from cnmprep.geometry.camera import invalid_pose, pose_is_valid

__all__ = ["T", "collect_frame_files", "Frame", "FrameChecks", "FrameValidator", "intrinsics_problem",
           "LoadedFrameFiles", "pose_problem", "ScanReader"]

if TYPE_CHECKING:
    from cnmprep.datasets.imageio import FrameSizeGuard

T = TypeVar("T")


@dataclass
class Frame:
    """One RGB-D frame as read from a dataset, before any resizing.

    Attributes:
        frame_id: the frame's index in the source sequence (``frame-000150`` -> 150; ScanNet's N).
        color: (Hc, Wc, 3) uint8 RGB.
        depth: (Hd, Wd) float32 metres, 0 = invalid (the dataset's invalid codes already mapped to 0).
        K_color: (3, 3) float64 intrinsics of ``color`` (pixel centres at integers).
        K_depth: (3, 3) float64 intrinsics of ``depth``.
        cam_to_world: (4, 4) float64 camera-to-world pose of the depth camera; all NaN if invalid.
        timestamp: seconds, NaN if the dataset has none.
        source: path of the file(s) this frame came from, for messages.
        color_to_depth: (4, 4) float64 transform from the colour to the depth camera frame (identity
            for every supported dataset in practice).
        color_jpeg: the source's encoded JPEG bytes of ``color`` when the dataset stores colour as JPEG
            (``color`` is their decoding), else None. Lets the converter store them untouched when no
            resampling is needed (no decode/encode cycle, bit-exact).
        color_png: likewise the source's PNG bytes when the dataset stores colour as PNG (lossless), else None.
        flags: reasons the frame is flagged (e.g. a missing file read with ``allow_missing``); a flagged
            frame keeps its place in the sequence with an invalid pose.
    """

    frame_id: int
    color: np.ndarray
    depth: np.ndarray
    K_color: np.ndarray
    K_depth: np.ndarray
    cam_to_world: np.ndarray
    timestamp: float = float("nan")
    source: str = ""
    color_to_depth: np.ndarray = field(default_factory=lambda: np.eye(4))
    color_jpeg: bytes | None = None
    color_png: bytes | None = None
    flags: list[str] = field(default_factory=list)

    @property
    def pose_valid(self) -> bool:
        return bool(np.all(np.isfinite(self.cam_to_world)))


@dataclass
class LoadedFrameFiles:
    """What :meth:`ScanReader.load_frame_files` read: ``color`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32
    metres (0 = invalid), ``cam_to_world`` (4, 4) float64 (all NaN = invalid), the colour's source bytes
    (``color_jpeg`` / ``color_png``, else None) and the frame's ``flags``."""

    color: np.ndarray
    depth: np.ndarray
    cam_to_world: np.ndarray
    color_jpeg: bytes | None
    color_png: bytes | None
    flags: list[str]


class ScanReader(ABC):
    """Streams the frames of one scan.

    Subclasses set ``dataset`` (the name used by ``--dataset``) and implement :meth:`detect`,
    :meth:`discover`, :attr:`name`, :meth:`__len__` and :meth:`frames`.
    """

    dataset: ClassVar[str] = ""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.allow_missing = False  # set by the caller: a missing frame file flags the frame instead of failing

    @classmethod
    @abstractmethod
    def detect(cls, path: Path) -> bool:
        """True if ``path`` is one scan of this dataset (cheap: looks at names, not contents)."""

    @classmethod
    @abstractmethod
    def discover(cls, root: Path) -> list[Path]:
        """Every scan of this dataset under ``root`` (a dataset root), sorted; [] if none."""

    @property
    @abstractmethod
    def name(self) -> str:
        """Scan name used for the shard file, e.g. ``scene0707_00`` or ``redkitchen_seq-01``."""

    @abstractmethod
    def __len__(self) -> int:
        """Number of frames in the source (before ``--every`` subsampling)."""

    @abstractmethod
    def frames(self, every: int = 1) -> Iterator[Frame]:
        """Yield every ``every``-th frame (by position in the source) in source order."""

    def checked_frames(self, every: int = 1, checks: FrameChecks | None = None,
                       validator: FrameValidator | None = None) -> Iterator[Frame]:
        """:meth:`frames` through :class:`FrameValidator` (``validator``, or a new one with ``checks``)."""
        validator = validator or FrameValidator(checks)
        for frame in self.frames(every=every):
            yield validator.check(frame)

    def load_or_flag(self, load: Callable[[Path], T], path: Path, frame: int, what: str,
                     flags: list[str]) -> T | None:
        """``load(path)``; when ``path`` does not exist: DatasetError naming it, or, with ``allow_missing``,
        None and a reason appended to ``flags``."""
        if not path.exists():
            if not self.allow_missing:
                raise DatasetError(path, f"{what} is missing for frame {frame} (--allow-missing keeps the frame, "
                                         "flagged, with an invalid pose)")
            flags.append(f"{what} missing: {path.name}")
            return None
        return load(path)

    def load_frame_files(self, frame_id: int, color_path: Path, depth_path: Path, pose_path: Path,
                         guard: FrameSizeGuard, invalid_depth: tuple[int, ...] = (0,)) -> LoadedFrameFiles:
        """The three files of one frame in the per-frame-file layouts (ScanNet export, 7-Scenes, SimpleRecon).

        Colour is any JPEG/PNG (its source bytes kept, see :class:`Frame`), depth a uint16 PNG of millimetres
        (``invalid_depth`` values map to 0), the pose a 4x4 camera-to-world text matrix (non-finite = invalid).
        A missing file is a DatasetError naming it, or with ``allow_missing`` a flag and a stand-in (black
        colour, no depth, invalid pose; :meth:`load_or_flag`). Sizes are checked against the scan's first frame.
        """
        from cnmprep.datasets.imageio import (  # the image codecs import nothing of this module
            depth_from_mm,
            fill_missing,
            pose_or_invalid,
            read_color_source,
            read_matrix_txt,
            read_u16_png,
        )

        flags: list[str] = []
        raw_pose = self.load_or_flag(read_matrix_txt, pose_path, frame_id, "pose file", flags)
        pose = invalid_pose() if raw_pose is None else pose_or_invalid(raw_pose, pose_path)
        loaded = self.load_or_flag(read_color_source, color_path, frame_id, "colour image", flags)
        color, jpeg, png = (None, None, None) if loaded is None else loaded
        raw_depth = self.load_or_flag(read_u16_png, depth_path, frame_id, "depth image", flags)
        depth = None if raw_depth is None else depth_from_mm(raw_depth, invalid_depth)
        color, depth = fill_missing(color, depth, guard)
        guard.check(color, depth, color_path, depth_path)
        return LoadedFrameFiles(color=color, depth=depth, cam_to_world=pose, color_jpeg=jpeg, color_png=png,
                                flags=flags)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"


def collect_frame_files(kinds: Mapping[str, Iterable[tuple[int, Path]]]) -> dict[int, dict[str, Path]]:
    """``frame id -> {kind: path}`` of every frame any kind of file names, sorted by id.

    Args:
        kinds: for each kind of file (``"color"``, ``"depth"``, ``"pose"``), ``(frame id, path)`` pairs.
    Raises:
        DatasetError naming both files when two files of one kind give the same frame id (e.g.
        ``frame-0155.color.png`` beside ``frame-000155.color.png``).
    """
    out: dict[int, dict[str, Path]] = {}
    for kind, items in kinds.items():
        for fid, path in sorted(items, key=lambda item: (item[0], str(item[1]))):
            slot = out.setdefault(int(fid), {})
            if kind in slot:
                raise DatasetError(path, f"frame id {fid} is also given by {slot[kind].name}: duplicate frame ids")
            slot[kind] = path
    return dict(sorted(out.items()))


@dataclass(frozen=True)
class FrameChecks:
    """What :class:`FrameValidator` accepts.

    Attributes:
        max_translation: largest accepted distance of a camera from the world origin, metres; a pose
            farther away is flagged invalid ("translation").
        rotation_tolerance: largest accepted deviation of ``R R^T`` from the identity (and of ``det R`` from 1).
        small_color: ``"error"`` (a colour image smaller than its depth image is refused) or ``"resample"``
            (it is upsampled into the depth camera, on purpose).
    """

    max_translation: float = 1000.0
    rotation_tolerance: float = 1e-2
    small_color: str = "error"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.max_translation) and self.max_translation > 0):
            raise InputError(f"max_translation: expected a finite number > 0 (metres), got {self.max_translation!r}")
        if not (np.isfinite(self.rotation_tolerance) and 0 < self.rotation_tolerance < 1):
            raise InputError(f"rotation_tolerance: expected a number in (0, 1), got {self.rotation_tolerance!r}")
        if self.small_color not in ("error", "resample"):
            raise InputError(f"small_color: expected 'error' or 'resample', got {self.small_color!r}")


def intrinsics_problem(K: np.ndarray, size: tuple[int, int]) -> str | None:
    """Why (3, 3) intrinsics ``K`` cannot be those of a (width, height) image, or None: non-finite values,
    a focal length <= 0, a principal point outside the image, or a last row other than (0, 0, 1)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        return f"intrinsics have shape {K.shape}, expected (3, 3)"
    if not np.all(np.isfinite(K)):
        return "intrinsics are not finite (NaN or infinity)"
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        return f"focal lengths must be > 0, got fx {fx:g}, fy {fy:g}"
    width, height = size
    if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
        return f"principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} image"
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 0:
        return f"intrinsics are not an upper-triangular camera matrix (rows 2-3: {K[1].tolist()}, {K[2].tolist()})"
    return None


def pose_problem(cam_to_world: np.ndarray, checks: FrameChecks) -> str | None:
    """Why a (4, 4) camera-to-world pose is not usable, or None: ``"non-finite"`` (the dataset's invalid pose),
    ``"not rigid"`` (rotation not orthonormal or last row not (0, 0, 0, 1)), ``"translation"`` (farther than
    ``checks.max_translation`` from the origin)."""
    pose = np.asarray(cam_to_world, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return "non-finite"
    if not pose_is_valid(pose, atol=checks.rotation_tolerance):
        return "not rigid"
    if np.linalg.norm(pose[:3, 3]) > checks.max_translation:
        return "translation"
    return None


class FrameValidator:
    """The checks every frame of a scan passes (one instance per scan; see the module docstring).

    Geometry that no frame could be right with (intrinsics) and inconsistent files (duplicate frame ids,
    colour smaller than depth) raise :class:`~cnmprep.errors.DatasetError` naming the frame's file. A pose
    that fails :func:`pose_problem` is replaced by the all-NaN invalid pose and counted in
    :attr:`invalid_poses` under its reason; a frame with ``flags`` gets an invalid pose too and is counted in
    :attr:`flagged`.
    """

    def __init__(self, checks: FrameChecks | None = None) -> None:
        self.checks = checks or FrameChecks()
        self.invalid_poses: dict[str, int] = {}
        self.flagged: list[tuple[int, str]] = []
        self._seen: dict[int, str] = {}

    def check(self, frame: Frame) -> Frame:
        """The frame, with its pose replaced by the invalid pose when it is unusable; raises DatasetError."""
        where = frame.source or "<frame>"
        fid = int(frame.frame_id)
        if fid in self._seen:
            raise DatasetError(where, f"frame id {fid} is also the id of {self._seen[fid]}: duplicate frame ids")
        self._seen[fid] = where
        color, depth = np.asarray(frame.color), np.asarray(frame.depth)
        pose_shape = np.shape(frame.cam_to_world)
        if depth.ndim != 2:
            raise DatasetError(where, f"depth has shape {depth.shape}, expected (H, W)")
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise DatasetError(where, f"colour has shape {color.shape} {color.dtype}, expected (H, W, 3) uint8")
        if pose_shape != (4, 4):
            raise DatasetError(where, f"pose has shape {pose_shape}, expected 4x4")
        for name, K, img in (("colour", frame.K_color, color), ("depth", frame.K_depth, depth)):
            problem = intrinsics_problem(K, (img.shape[1], img.shape[0]))
            if problem is not None:
                raise DatasetError(where, f"frame {fid}: {name} camera: {problem}")
        if (color.shape[0] < depth.shape[0] or color.shape[1] < depth.shape[1]) and self.checks.small_color == "error":
            raise DatasetError(where, f"frame {fid}: colour {color.shape[1]}x{color.shape[0]} is smaller than depth "
                                      f"{depth.shape[1]}x{depth.shape[0]} (--small-color resample upsamples it)")
        reason = pose_problem(frame.cam_to_world, self.checks)
        if frame.flags:
            self.flagged.append((fid, "; ".join(frame.flags)))
            reason = reason or "flagged frame"
        if reason is not None:
            self.invalid_poses[reason] = self.invalid_poses.get(reason, 0) + 1
            frame.cam_to_world = invalid_pose()
        return frame

    def summary(self) -> str:
        """One line on what was flagged ("" when nothing was)."""
        parts = [f"{n} {reason}" for reason, n in sorted(self.invalid_poses.items()) if reason != "non-finite"]
        out = []
        if parts:
            out.append(f"poses flagged invalid: {', '.join(parts)} (bound {self.checks.max_translation:g} m)")
        if self.flagged:
            out.append(f"{len(self.flagged)} frames flagged, e.g. frame {self.flagged[0][0]}: {self.flagged[0][1]}")
        return "; ".join(out)
