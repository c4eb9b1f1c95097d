"""SUN3D: ``image/%07d-%012d.jpg``, ``depth/%07d-%012d.png``, ``extrinsics/<stamp>.txt``, ``intrinsics.txt``.

File names are ``<frame index>-<timestamp>`` (timestamps in microseconds). Depth is bit-rotated uint16:
metres = ``((v >> 3) | (v << 13)) & 0xFFFF / 1000``. The extrinsics file stacks one 3x4 camera-to-world
``[R|t]`` per image in image order; when several files exist the last in sorted order is the current
one. Image and depth counts differ: each image takes the depth with the nearest timestamp.
"""

from __future__ import annotations

import bisect
import os
import re
from collections.abc import Iterator
from pathlib import Path

from cnmprep.datasets.base import Frame, ScanReader, collect_frame_files
from cnmprep.datasets.imageio import (
    FrameSizeGuard,
    pose_or_invalid,
    read_color_source,
    read_matrix_txt,
    read_u16_png,
    sun3d_depth_decode,
)
from cnmprep.errors import DatasetError, InputError

__all__ = ["newest_extrinsics", "Sun3dReader"]

_NAME_RE = re.compile(r"(\d+)-(\d+)\.(jpg|png)")


def _indexed(folder: Path, suffix: str) -> list[tuple[int, int, Path]]:
    """Sorted ``(timestamp, index, path)`` of the ``<index>-<timestamp>.<suffix>`` files in ``folder``."""
    out = []
    if folder.is_dir():
        for entry in os.scandir(folder):
            m = _NAME_RE.fullmatch(entry.name)
            if m and m.group(3) == suffix:
                out.append((int(m.group(2)), int(m.group(1)), folder / entry.name))
    return sorted(out)


def newest_extrinsics(sequence: Path) -> Path:
    """The current extrinsics file of a sequence: the last ``extrinsics/*.txt`` in sorted order."""
    files = sorted((sequence / "extrinsics").glob("*.txt"))
    if not files:
        raise DatasetError(sequence / "extrinsics", "pose file is missing: no extrinsics/*.txt")
    return files[-1]


class Sun3dReader(ScanReader):
    """One SUN3D sequence folder; scan name = the folder name."""

    dataset = "sun3d"

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return (path.is_dir() and (path / "image").is_dir() and (path / "depth").is_dir()
                and ((path / "extrinsics").is_dir() or (path / "intrinsics.txt").is_file()))

    @classmethod
    def discover(cls, root: Path) -> list[Path]:
        found = []
        for folder, dirs, _ in os.walk(root):
            if cls.detect(Path(folder)):
                found.append(Path(folder))
                dirs[:] = []
            else:
                dirs[:] = sorted(d for d in dirs if d not in ("image", "depth", "extrinsics"))
        return sorted(found)

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(_indexed(self.path / "image", "jpg"))

    def frames(self, every: int = 1) -> Iterator[Frame]:
        if every < 1:
            raise InputError(f"every must be >= 1, got {every}")
        images = _indexed(self.path / "image", "jpg")
        depths = _indexed(self.path / "depth", "png")
        if not images:
            raise DatasetError(self.path / "image", "empty sequence: no image/%07d-%012d.jpg files")
        collect_frame_files({"image": [(index, p) for _, index, p in images]})  # refuses duplicate frame ids
        if not depths:
            raise DatasetError(self.path / "depth", "empty sequence: no depth/%07d-%012d.png files")
        K = read_matrix_txt(self.path / "intrinsics.txt", 3, 3)
        extrinsics_path = newest_extrinsics(self.path)
        extrinsics = read_matrix_txt(extrinsics_path, cols=4)
        if extrinsics.shape[0] % 3:
            raise DatasetError(extrinsics_path, f"pose must be 3x4 blocks, got {extrinsics.shape[0]} rows "
                               "(not a multiple of 3)")
        poses = extrinsics.reshape(-1, 3, 4)
        if len(poses) < len(images):
            raise DatasetError(extrinsics_path, f"has {len(poses)} poses for {len(images)} images")
        depth_times = [t for t, _, _ in depths]
        guard = FrameSizeGuard()
        for position, (stamp, frame_id, image_path) in enumerate(images):
            if position % every:
                continue
            k = bisect.bisect_left(depth_times, stamp)
            candidates = [j for j in (k - 1, k) if 0 <= j < len(depths)]
            nearest = min(candidates, key=lambda j: (abs(depth_times[j] - stamp), j))
            depth_path = depths[nearest][2]
            color, jpeg, png = read_color_source(image_path)
            depth = sun3d_depth_decode(read_u16_png(depth_path))
            guard.check(color, depth, image_path, depth_path)
            pose = pose_or_invalid(poses[position], f"{extrinsics_path} (pose {position})", allow_3x4=True)
            yield Frame(frame_id=frame_id, color=color, depth=depth, K_color=K.copy(), K_depth=K.copy(),
                        cam_to_world=pose, timestamp=stamp * 1e-6, source=str(image_path), color_jpeg=jpeg,
                        color_png=png)

