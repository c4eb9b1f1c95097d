"""Microsoft 7-Scenes: ``<scene>/seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}``.

Depth is uint16 millimetres with 0 and 65535 invalid; poses are 4x4 camera-to-world text (tab separated,
exponent notation, CRLF line ends). There is no intrinsics file: the dataset's default depth camera
(585, 585, 320, 240 at 640 x 480) is used for both images, scaled exactly to the image size if it differs.
``<scene>/TrainSplit.txt`` and ``TestSplit.txt`` list sequences as ``sequence1`` (= ``seq-01``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path

from cnmprep.datasets.base import Frame, ScanReader, collect_frame_files
from cnmprep.datasets.imageio import FrameSizeGuard, read_text_file
from cnmprep.errors import DatasetError, InputError
from cnmprep.geometry.camera import intrinsics_matrix, scale_intrinsics

__all__ = ["DEFAULT_K", "DEFAULT_SIZE", "INVALID_DEPTH", "sevenscenes_split", "SevenScenesReader"]

DEFAULT_K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)
DEFAULT_SIZE = (640, 480)
INVALID_DEPTH = (0, 65535)
_SEQ_RE = re.compile(r"seq-(\d+)")
_FRAME_RE = re.compile(r"frame-(\d+)\.color\.png")
_FILE_RE = re.compile(r"frame-(\d+)\.(color\.png|depth\.png|pose\.txt)")
_KINDS = {"color.png": "color", "depth.png": "depth", "pose.txt": "pose"}
_SPLIT_RE = re.compile(r"sequence(\d+)")


def _frame_files(folder: Path) -> dict[int, dict[str, Path]]:
    """``frame id -> {"color", "depth", "pose": path}`` of every frame any of its three files names."""
    kinds: dict[str, list[tuple[int, Path]]] = {"color": [], "depth": [], "pose": []}
    for entry in os.scandir(folder):
        m = _FILE_RE.fullmatch(entry.name)
        if m:
            kinds[_KINDS[m.group(2)]].append((int(m.group(1)), folder / entry.name))
    return collect_frame_files(kinds)


def _has_frames(folder: Path) -> bool:
    return next(folder.glob("frame-*.color.png"), None) is not None


def sevenscenes_split(scene_dir: str | Path) -> dict[str, list[str]]:
    """Scan names of a scene's TrainSplit.txt / TestSplit.txt.

    Args:
        scene_dir: a scene folder, e.g. ``.../redkitchen`` holding ``TrainSplit.txt`` and ``TestSplit.txt``.
    Returns:
        ``{"train": [...], "test": [...]}`` of scan names ``<scene>_seq-XX`` (``sequence1`` -> ``redkitchen_seq-01``),
        in file order. A missing split file raises DatasetError.
    """
    scene_dir = Path(scene_dir)
    out: dict[str, list[str]] = {}
    for key, filename in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
        path = scene_dir / filename
        text = read_text_file(path, "7-Scenes split file")
        names = []
        for number, line in enumerate(text.splitlines(), start=1):
            entry = line.strip()
            if not entry:
                continue
            m = _SPLIT_RE.fullmatch(entry)
            if not m:
                raise DatasetError(path, f"line {number}: expected 'sequenceN', got {entry!r}")
            names.append(f"{scene_dir.name}_seq-{int(m.group(1)):02d}")
        out[key] = names
    return out


class SevenScenesReader(ScanReader):
    """One 7-Scenes sequence folder ``<scene>/seq-XX``; scan name ``<scene>_seq-XX``."""

    dataset = "7scenes"

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self._files: dict[int, dict[str, Path]] | None = None

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and (_SEQ_RE.fullmatch(path.name) is not None or _has_frames(path))

    @classmethod
    def discover(cls, root: Path) -> list[Path]:
        found: list[Path] = []
        for folder, dirs, _ in os.walk(root):
            sequences = [d for d in dirs if _SEQ_RE.fullmatch(d)]
            found.extend(Path(folder) / d for d in sequences)
            dirs[:] = sorted(d for d in dirs if d not in sequences)  # never descend into a sequence's frames
        return sorted(found)

    @property
    def name(self) -> str:
        return f"{self.path.parent.name}_{self.path.name}"

    def _frame_files(self) -> dict[int, dict[str, Path]]:
        if self._files is None:
            self._files = _frame_files(self.path)
        return self._files

    def __len__(self) -> int:
        return len(self._frame_files())

    def frames(self, every: int = 1) -> Iterator[Frame]:
        if every < 1:
            raise InputError(f"every must be >= 1, got {every}")
        files = self._frame_files()
        if not any("color" in found for found in files.values()):
            raise DatasetError(self.path, "empty sequence: no frame-XXXXXX.color.png files")
        guard = FrameSizeGuard()
        K = None
        for position, (frame_id, found) in enumerate(files.items()):
            if position % every:
                continue
            stem = self.path / f"frame-{frame_id:06d}"
            color_path = found.get("color", Path(f"{stem}.color.png"))
            depth_path = found.get("depth", Path(f"{stem}.depth.png"))
            pose_path = found.get("pose", Path(f"{stem}.pose.txt"))
            f = self.load_frame_files(frame_id, color_path, depth_path, pose_path, guard, INVALID_DEPTH)
            color, depth = f.color, f.depth
            if K is None:
                K = scale_intrinsics(DEFAULT_K, DEFAULT_SIZE, (depth.shape[1], depth.shape[0]))
            yield Frame(frame_id=frame_id, color=color, depth=depth, K_color=K.copy(), K_depth=K.copy(),
                        cam_to_world=f.cam_to_world, source=str(color_path), color_jpeg=f.color_jpeg,
                        color_png=f.color_png, flags=f.flags)
