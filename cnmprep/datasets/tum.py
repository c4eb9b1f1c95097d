"""TUM RGB-D: ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt`` beside ``rgb/`` and ``depth/``.

``rgb.txt`` and ``depth.txt`` hold lines ``timestamp filename`` (``#`` comments); ``groundtruth.txt`` lines
``timestamp tx ty tz qx qy qz qw``: the optical centre's pose in the world (camera-to-world), quaternion in
x y z w order. The three streams have their own clocks: colour and depth are associated by nearest
timestamp with at most ``max_difference`` seconds between them (0.02 s, as TUM's ``associate.py``: the
closest pairs first, each image used once), and each associated frame takes the pose with the nearest
timestamp within the same tolerance. Depth is uint16 with metres = value / 5000, 0 = invalid.

Intrinsics are not in the files: they follow the sensor, named in the sequence
(``rgbd_dataset_freiburg1_*``, ``freiburg2``, ``freiburg3``, or ``fr1``...), or are given explicitly
(``cnmprep convert --intrinsics``). The values are TUM's calibration at 640 x 480 (fr1/fr2 have a small
lens distortion, which is ignored as by most multi-view stereo pipelines), scaled exactly to another image
size.

Never silently dropped: a colour image without a depth partner (or the reverse) is counted in
:attr:`TumReader.unmatched`; a frame without a pose within the tolerance, or with an absurd one (a
non-unit quaternion, a translation beyond :data:`MAX_TRANSLATION_M`), is yielded with the all-NaN invalid
pose and counted too.
"""

from __future__ import annotations

import bisect
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cnmprep.datasets.base import Frame, ScanReader
from cnmprep.datasets.imageio import FrameSizeGuard, fill_missing, read_color_source, read_text_file, read_u16_png
from cnmprep.errors import DatasetError, InputError
from cnmprep.geometry.camera import intrinsics_matrix, invalid_pose, quaternion_to_rotation, scale_intrinsics

__all__ = ["DEPTH_FACTOR", "LIST_FILES", "MAX_DIFFERENCE_S", "MAX_TRANSLATION_M", "TUM_INTRINSICS", "TUM_SIZE",
           "associate", "read_groundtruth", "read_stamped_list", "sensor_of", "tum_pose", "TumReader"]

DEPTH_FACTOR = 5000.0  # stored value per metre
MAX_DIFFERENCE_S = 0.02  # TUM's associate.py default
MAX_TRANSLATION_M = 1e4  # a camera farther than 10 km from the origin is a corrupt line, not a pose
TUM_SIZE = (640, 480)
#: (fx, fy, cx, cy) at 640 x 480 of the three Kinect sensors of the benchmark.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
_SENSOR_RE = re.compile(r"(?:freiburg|fr)([123])(?![0-9])")
LIST_FILES = ("rgb.txt", "depth.txt")


def sensor_of(name: str) -> str | None:
    """``"freiburg1"``/``2``/``3`` named in a sequence name (``rgbd_dataset_freiburg1_xyz``, ``fr3_office``),
    or None."""
    m = _SENSOR_RE.search(name.lower())
    return f"freiburg{m.group(1)}" if m else None


def read_stamped_list(path: Path) -> list[tuple[float, str]]:
    """``(timestamp, file name)`` of a TUM ``rgb.txt``/``depth.txt``, in file order (comments and blank lines
    skipped). DatasetError naming the file and line for a malformed line or a non-finite timestamp."""
    text = read_text_file(path, "TUM list file")
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) != 2:
            raise DatasetError(path, f"line {number}: expected 'timestamp filename', got {line.strip()!r}")
        try:
            stamp = float(words[0])
        except ValueError:
            stamp = float("nan")
        if not np.isfinite(stamp):
            raise DatasetError(path, f"line {number}: timestamp {words[0]!r} is not a finite number")
        name = words[1]
        if name.startswith("/") or ".." in Path(name).parts:
            raise DatasetError(path, f"line {number}: file name {name!r} must be relative, inside the sequence")
        out.append((stamp, name))
    return out


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N,) float64 timestamps and (N, 7) float64 ``tx ty tz qx qy qz qw`` of a TUM ``groundtruth.txt``, sorted
    by time. Non-finite values are kept (the frames that take them get an invalid pose); a line without
    eight numbers raises DatasetError naming the file and line."""
    text = read_text_file(path, "pose file")
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        try:
            values = [float(w) for w in words]
        except ValueError:
            raise DatasetError(path, f"line {number}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', "
                                     f"got {line.strip()!r}") from None
        if len(values) != 8:
            raise DatasetError(path, f"line {number}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', "
                                     f"got {len(values)}")
        if not np.isfinite(values[0]):
            raise DatasetError(path, f"line {number}: timestamp {words[0]!r} is not a finite number")
        rows.append(values)
    if not rows:
        raise DatasetError(path, "holds no poses")
    table = np.array(rows, dtype=np.float64)
    table = table[np.argsort(table[:, 0], kind="stable")]
    return table[:, 0], table[:, 1:]


def associate(a: list[float], b: list[float], max_difference: float) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of indices into the timestamp lists ``a`` and ``b`` with ``|a[i] - b[j]| <= max_difference``,
    closest pairs first, each index used at most once (TUM's ``associate.py`` rule); sorted by ``i``."""
    if max_difference < 0 or not np.isfinite(max_difference):
        raise InputError(f"max_difference: expected a finite value >= 0, got {max_difference}")
    order = sorted(range(len(b)), key=lambda j: b[j])
    b_sorted = [b[j] for j in order]
    candidates: list[tuple[float, int, int]] = []
    for i, t in enumerate(a):
        lo = bisect.bisect_left(b_sorted, t - max_difference)
        hi = bisect.bisect_right(b_sorted, t + max_difference)
        candidates.extend((abs(t - b_sorted[k]), i, order[k]) for k in range(lo, hi))
    candidates.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def tum_pose(values: np.ndarray) -> np.ndarray | None:
    """(4, 4) camera-to-world of ``tx ty tz qx qy qz qw``, or None when the values are not finite, the
    quaternion is not unit (within 1e-2) or the translation is absurd (beyond :data:`MAX_TRANSLATION_M`)."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (7,) or not np.all(np.isfinite(values)) or np.abs(values[:3]).max() > MAX_TRANSLATION_M:
        return None
    try:
        R = quaternion_to_rotation(values[3:])
    except InputError:
        return None
    pose = np.eye(4)
    pose[:3, :3] = R
    pose[:3, 3] = values[:3]
    return pose


class TumReader(ScanReader):
    """One TUM RGB-D sequence folder (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``); scan name = the folder name.

    Args:
        path: the sequence folder.
        intrinsics: ``(fx, fy, cx, cy)`` at the image size, overriding the sensor's (see :meth:`set_intrinsics`).
        max_difference: association tolerance in seconds (colour-depth and frame-pose).

    After :meth:`frames` has run to the end, :attr:`unmatched` holds ``{"rgb", "depth", "pose", "bad_pose"}``:
    colour images without a depth partner, depth images without a colour partner, frames without a pose
    within the tolerance and frames whose pose line is absurd (both yielded with the invalid pose).
    """

    dataset = "tum"

    def __init__(self, path: str | Path, intrinsics: tuple[float, float, float, float] | None = None,
                 max_difference: float = MAX_DIFFERENCE_S) -> None:
        super().__init__(path)
        if not (np.isfinite(max_difference) and max_difference >= 0):
            raise InputError(f"max_difference: expected a finite value >= 0, got {max_difference}")
        self.max_difference = float(max_difference)
        self._intrinsics: tuple[float, ...] | None = None
        if intrinsics is not None:
            self.set_intrinsics(intrinsics)
        self._pairs: list[tuple[int, int]] | None = None
        self.unmatched: dict[str, int] = {"rgb": 0, "depth": 0, "pose": 0, "bad_pose": 0}

    def set_intrinsics(self, intrinsics: tuple[float, float, float, float]) -> None:
        """Use ``(fx, fy, cx, cy)`` in pixels at the sequence's image size instead of the sensor's."""
        values = tuple(float(v) for v in intrinsics)
        if len(values) != 4 or not all(np.isfinite(values)) or min(values[:2]) <= 0 or min(values[2:]) < 0:
            raise InputError(f"intrinsics: expected (fx, fy, cx, cy) finite, fx, fy > 0, cx, cy >= 0, got {intrinsics}")
        self._intrinsics = values

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and all((path / f).is_file() for f in LIST_FILES)

    @classmethod
    def discover(cls, root: Path) -> list[Path]:
        root = Path(root)
        found = [p.parent for p in root.rglob("rgb.txt") if cls.detect(p.parent)]
        return sorted(set(found))

    @property
    def name(self) -> str:
        return self.path.name

    def _lists(self) -> tuple[list[tuple[float, str]], list[tuple[float, str]]]:
        rgb = sorted(read_stamped_list(self.path / "rgb.txt"))
        depth = sorted(read_stamped_list(self.path / "depth.txt"))
        return rgb, depth

    def associations(self) -> list[tuple[int, int]]:
        """``(rgb position, depth position)`` of every associated frame (positions in the time-sorted lists)."""
        if self._pairs is None:
            rgb, depth = self._lists()
            self._pairs = associate([t for t, _ in rgb], [t for t, _ in depth], self.max_difference)
        return self._pairs

    def __len__(self) -> int:
        return len(self.associations())

    def camera_matrix(self, size: tuple[int, int]) -> np.ndarray:
        """(3, 3) intrinsics at ``size`` (width, height): the given ones, else the sensor's scaled from 640 x 480.

        Raises DatasetError when the sequence name tells no sensor and none were given.
        """
        if self._intrinsics is not None:
            return intrinsics_matrix(*self._intrinsics)
        sensor = sensor_of(self.name)
        if sensor is None:
            raise DatasetError(self.path, "TUM sequence name tells no sensor (freiburg1/2/3, fr1/2/3): give the "
                                          "camera with --intrinsics FX,FY,CX,CY")
        return scale_intrinsics(intrinsics_matrix(*TUM_INTRINSICS[sensor]), TUM_SIZE, size)

    def frames(self, every: int = 1) -> Iterator[Frame]:
        if every < 1:
            raise InputError(f"every must be >= 1, got {every}")
        rgb, depth = self._lists()
        if not rgb:
            raise DatasetError(self.path / "rgb.txt", "empty sequence: lists no colour images")
        pairs = self.associations()
        if not pairs:
            raise DatasetError(self.path, f"no colour image has a depth image within {self.max_difference} s")
        gt_times, gt_values = read_groundtruth(self.path / "groundtruth.txt")
        self.unmatched = {"rgb": len(rgb) - len(pairs), "depth": len(depth) - len(pairs), "pose": 0, "bad_pose": 0}
        guard = FrameSizeGuard()
        K = None
        for position, (i, j) in enumerate(pairs):
            if position % every:
                continue
            stamp, rgb_name = rgb[i]
            color_path, depth_path = self.path / rgb_name, self.path / depth[j][1]
            flags: list[str] = []
            loaded = self.load_or_flag(read_color_source, color_path, i, "colour image", flags)
            color, jpeg, png = (None, None, None) if loaded is None else loaded
            raw = self.load_or_flag(read_u16_png, depth_path, i, "depth image", flags)
            color, depth_m = fill_missing(color, None if raw is None else raw.astype(np.float32)
                                          / np.float32(DEPTH_FACTOR), guard)
            guard.check(color, depth_m, color_path, depth_path)
            if K is None:
                K = self.camera_matrix((depth_m.shape[1], depth_m.shape[0]))
                w, h = depth_m.shape[1], depth_m.shape[0]
                if not (0 <= K[0, 2] < w and 0 <= K[1, 2] < h and K[0, 0] < 100 * w and K[1, 1] < 100 * h):
                    raise DatasetError(self.path, f"intrinsics fx={K[0, 0]}, fy={K[1, 1]}, cx={K[0, 2]}, "
                                                  f"cy={K[1, 2]} do not fit the {w}x{h} images")
            k = int(np.searchsorted(gt_times, stamp))
            near = [m for m in (k - 1, k) if 0 <= m < len(gt_times)]
            best = min(near, key=lambda m: abs(gt_times[m] - stamp))
            pose = None
            if abs(gt_times[best] - stamp) <= self.max_difference:
                pose = tum_pose(gt_values[best])
                if pose is None:
                    self.unmatched["bad_pose"] += 1
            else:
                self.unmatched["pose"] += 1
            yield Frame(frame_id=i, color=color, depth=depth_m, K_color=K.copy(), K_depth=K.copy(),
                        cam_to_world=invalid_pose() if pose is None else pose, timestamp=stamp,
                        source=str(color_path), color_jpeg=jpeg, color_png=png, flags=flags)

    def unmatched_note(self) -> str:
        """One line on what the association left out (for the convert summary), or ``""`` if nothing."""
        u = self.unmatched
        if not any(u.values()):
            return ""
        return (f"unmatched within {self.max_difference} s: {u['rgb']} colour without depth, {u['depth']} depth "
                f"without colour, {u['pose']} frames without a pose, {u['bad_pose']} with an absurd pose "
                "(kept flagged invalid)")
