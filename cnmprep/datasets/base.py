"""The one small interface every dataset reader implements (in the spirit of nerfstudio's dataparsers).

A reader is constructed on one scan (a folder or a ``.sens`` file) and streams :class:`Frame` objects in
source order with bounded memory. Readers never drop frames silently: a frame whose pose is missing or
non-finite is yielded with an all-NaN ``cam_to_world``; a file that cannot be decoded raises
:class:`~cnmprep.errors.DatasetError` naming the file.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np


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

    @property
    def pose_valid(self) -> bool:
        return bool(np.all(np.isfinite(self.cam_to_world)))


class ScanReader(ABC):
    """Streams the frames of one scan.

    Subclasses set ``dataset`` (the name used by ``--dataset``) and implement :meth:`detect`,
    :meth:`discover`, :attr:`name`, :meth:`__len__` and :meth:`frames`.
    """

    dataset: ClassVar[str] = ""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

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

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"
