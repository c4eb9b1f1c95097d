"""SimpleRecon's ScanNet layout: ``<root>/scans/<scan>/`` (train, val) or ``<root>/scans_test/<scan>/``.

Each scan folder holds ``sensor_data/frame-%06d.color.jpg`` (colour), ``frame-%06d.depth.png`` (uint16
millimetres, 0 = invalid), ``frame-%06d.pose.txt`` (4x4 camera-to-world text; ``nan``/``inf`` = lost
tracking), optional precached ``frame-%06d.color.512.png``, ``.color.640.png``, ``.depth.256.png`` (not read:
the full-resolution files are the data), ``<scan>.txt`` with ``key = value`` lines (``colorWidth``,
``colorHeight``, ``depthWidth``, ``depthHeight``, ``fx_color``, ``fy_color``, ``mx_color``, ``my_color``,
``fx_depth``, ``fy_depth``, ``mx_depth``, ``my_depth``, ``numColorFrames``, ``numDepthFrames``, ...),
``intrinsic/intrinsic_depth.txt`` and ``intrinsic_color.txt`` (4x4 homogeneous intrinsics as text; SimpleRecon's
loader reads the depth camera from the first) and ``valid_frames.txt`` (lines ``scan frame_id
dist_to_last_valid``). Tuple files ``<root>/tuples/<name>.txt``
hold one tuple per line: the scan, then the frame ids (``%06d``), reference first, sources ordered by pose
distance to the reference.

The colour camera of real ScanNet (1296 x 968) differs from the depth camera (640 x 480): frames carry both
intrinsics and the converter resamples colour into the depth camera, as for ``.sens`` files (the
``colorToDepthExtrinsics`` line is not applied, as neither the ``.sens`` export nor the peers apply it).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cnmprep.datasets.base import Frame, ScanReader
from cnmprep.datasets.imageio import FrameSizeGuard, read_text_file
from cnmprep.errors import DatasetError, InputError
from cnmprep.geometry.camera import intrinsics_matrix, scale_intrinsics
from cnmprep.names import scan_name_problem

__all__ = ["INTRINSIC_DIR", "INTRINSIC_FILES", "SENSOR_DIR", "SUBFOLDERS", "TUPLES_DIR", "VALID_FRAMES",
           "check_name", "frame_stem", "metadata_cameras", "read_metadata", "read_tuples", "read_valid_frames",
           "SimpleReconReader", "tuple_line"]

SUBFOLDERS = ("scans", "scans_test")
INTRINSIC_DIR = "intrinsic"
INTRINSIC_FILES = ("intrinsic_depth.txt", "intrinsic_color.txt")
SENSOR_DIR = "sensor_data"
VALID_FRAMES = "valid_frames.txt"
TUPLES_DIR = "tuples"
_FRAME_RE = re.compile(r"frame-(\d{6,})\.color\.jpg")
_SIZE_KEYS = ("colorWidth", "colorHeight", "depthWidth", "depthHeight")
_CAMERA_KEYS = ("fx", "fy", "mx", "my")


def check_name(name: str, what: str, source: str | Path | None = None) -> str:
    """``name`` if it passes the scan-name rule of :func:`cnmprep.names.scan_name_problem`, else DatasetError
    (with ``source``) or InputError naming ``what``: names from files are data, never paths."""
    problem = scan_name_problem(name)
    if problem is None:
        return name
    if source is not None:
        raise DatasetError(source, f"{what}: {problem}")
    raise InputError(f"{what}: {problem}")


def frame_stem(frame_id: int) -> str:
    """``frame-%06d`` of a frame id (SimpleRecon's and 7-Scenes' file stem)."""
    return f"frame-{int(frame_id):06d}"


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``key = value`` lines of a ScanNet ``<scan>.txt`` as strings (blank lines skipped).

    DatasetError naming the file for a missing file or a line without `` = ``.
    """
    path = Path(path)
    text = read_text_file(path, "scan metadata file")
    out = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = line.partition(" = ")
        if not sep or not key.strip():
            raise DatasetError(path, f"line {number}: expected 'key = value', got {line.strip()!r}")
        out[key.strip()] = value.strip()
    return out


def _number(meta: dict[str, str], key: str, path: Path, *, positive: bool = True) -> float:
    if key not in meta:
        raise DatasetError(path, f"has no {key!r} line")
    try:
        value = float(meta[key])
    except ValueError:
        value = float("nan")
    if not np.isfinite(value) or (positive and value <= 0) or abs(value) > 1e6:
        raise DatasetError(path, f"{key} = {meta[key]!r} is not a {'positive ' if positive else ''}finite number")
    return value


def metadata_cameras(meta: dict[str, str], path: Path) -> tuple[np.ndarray, tuple[int, int], np.ndarray,
                                                                tuple[int, int]]:
    """``(K_color, (w, h) colour, K_depth, (w, h) depth)`` of a ``<scan>.txt``; a missing depth camera is the
    colour camera scaled to the depth size (ScanNet's two cameras are the same up to scale for SimpleRecon)."""
    sizes = []
    for key in _SIZE_KEYS:
        value = _number(meta, key, path)
        if value != int(value) or value > 1e5:
            raise DatasetError(path, f"{key} = {meta[key]!r} is not an image size")
        sizes.append(int(value))
    color_size, depth_size = (sizes[0], sizes[1]), (sizes[2], sizes[3])
    K_color = intrinsics_matrix(*(_number(meta, f"{k}_color", path, positive=k.startswith("f")) for k in _CAMERA_KEYS))
    if all(f"{k}_depth" in meta for k in _CAMERA_KEYS):
        K_depth = intrinsics_matrix(*(_number(meta, f"{k}_depth", path, positive=k.startswith("f"))
                                      for k in _CAMERA_KEYS))
    else:
        K_depth = scale_intrinsics(K_color, color_size, depth_size)
    for K, (w, h), which in ((K_color, color_size, "color"), (K_depth, depth_size, "depth")):
        if not (0 <= K[0, 2] < w and 0 <= K[1, 2] < h):
            raise DatasetError(path, f"principal point ({K[0, 2]}, {K[1, 2]}) of the {which} camera lies outside "
                                     f"its {w}x{h} image")
    return K_color, color_size, K_depth, depth_size


def read_valid_frames(path: str | Path) -> list[tuple[str, int, int]]:
    """``(scan, frame id, dist_to_last_valid)`` of every line of a ``valid_frames.txt``."""
    path = Path(path)
    text = read_text_file(path, "valid frames file")
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split()
        if not words:
            continue
        if len(words) != 3 or not words[1].isdigit() or not words[2].isdigit():
            raise DatasetError(path, f"line {number}: expected 'scan frame_id dist_to_last_valid', got {line!r}")
        out.append((check_name(words[0], "scan name", path), int(words[1]), int(words[2])))
    return out


def read_tuples(path: str | Path) -> list[tuple[str, list[int]]]:
    """The tuples of a SimpleRecon tuple file: ``(scan, [reference id, source ids...])`` per line.

    Ids are read from their ``%06d`` text; a line with fewer than two ids, a non-numeric id or a scan name
    that is not a plain name raises DatasetError naming the file and line.
    """
    path = Path(path)
    text = read_text_file(path, "tuple file")
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split(" ")
        if not line.strip():
            continue
        if len(words) < 3 or not all(w.isdigit() for w in words[1:]):
            raise DatasetError(path, f"line {number}: expected 'scan ref_id source_id...' (single spaces, "
                                     f"numeric ids), got {line!r}")
        out.append((check_name(words[0], "scan name", path), [int(w) for w in words[1:]]))
    return out


def tuple_line(scan: str, frame_ids: list[int]) -> str:
    """One tuple file line (no newline): the scan, then ``%06d`` frame ids, reference first, single spaces."""
    return " ".join([check_name(scan, "scan name"), *(f"{int(i):06d}" for i in frame_ids)])


class SimpleReconReader(ScanReader):
    """One scan folder of SimpleRecon's ScanNet layout; scan name = the folder name (``scene0707_00``)."""

    dataset = "simplerecon"

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self._ids: list[int] | None = None

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and (path / SENSOR_DIR).is_dir() and (path / f"{path.name}.txt").is_file()

    @classmethod
    def discover(cls, root: Path) -> list[Path]:
        found = []
        for folder, dirs, _ in os.walk(root):
            here = Path(folder)
            if cls.detect(here):
                found.append(here)
                dirs[:] = []
            else:
                dirs[:] = sorted(d for d in dirs if d != SENSOR_DIR and not d.startswith("."))
        return sorted(found)

    @property
    def name(self) -> str:
        return self.path.name

    def frame_ids(self) -> list[int]:
        """Sorted ids of the ``sensor_data/frame-%06d.color.jpg`` files."""
        if self._ids is None:
            ids = []
            for entry in os.scandir(self.path / SENSOR_DIR):
                m = _FRAME_RE.fullmatch(entry.name)
                if m:
                    ids.append(int(m.group(1)))
            self._ids = sorted(ids)
        return self._ids

    def __len__(self) -> int:
        return len(self.frame_ids())

    def frames(self, every: int = 1) -> Iterator[Frame]:
        if every < 1:
            raise InputError(f"every must be >= 1, got {every}")
        check_name(self.name, "scan name", self.path)
        meta_path = self.path / f"{self.name}.txt"
        K_color, color_size, K_depth, depth_size = metadata_cameras(read_metadata(meta_path), meta_path)
        ids = self.frame_ids()
        if not ids:
            raise DatasetError(self.path / SENSOR_DIR, "empty sequence: no frame-%06d.color.jpg files")
        sensor = self.path / SENSOR_DIR
        guard = FrameSizeGuard()
        for position, frame_id in enumerate(ids):
            if position % every:
                continue
            stem = sensor / frame_stem(frame_id)
            color_path, depth_path, pose_path = (Path(f"{stem}.color.jpg"), Path(f"{stem}.depth.png"),
                                                 Path(f"{stem}.pose.txt"))
            f = self.load_frame_files(frame_id, color_path, depth_path, pose_path, guard)
            color, depth = f.color, f.depth
            if (color.shape[1], color.shape[0]) != color_size:
                raise DatasetError(color_path, f"colour image is {color.shape[1]}x{color.shape[0]}, {meta_path.name} "
                                               f"says {color_size[0]}x{color_size[1]}")
            if (depth.shape[1], depth.shape[0]) != depth_size:
                raise DatasetError(depth_path, f"depth image is {depth.shape[1]}x{depth.shape[0]}, {meta_path.name} "
                                               f"says {depth_size[0]}x{depth_size[1]}")
            yield Frame(frame_id=frame_id, color=color, depth=depth, K_color=K_color.copy(), K_depth=K_depth.copy(),
                        cam_to_world=f.cam_to_world, source=str(color_path), color_jpeg=f.color_jpeg,
                        color_png=f.color_png, flags=f.flags)
