"""ScanNet: the raw ``.sens`` (version 4) stream and the SensReader export layout.

``.sens`` layout (little-endian)::

    uint32 version (4) | uint64 name length, name bytes
    float32[16] intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth (row-major 4x4)
    int32 color compression (-1 unknown, 0 raw, 1 png, 2 jpeg) | int32 depth compression (0 raw_ushort,
    1 zlib_ushort, 2 occi_ushort) | uint32 color width, height, depth width, height | float32 depth shift
    uint64 frame count
    per frame: float32[16] camera_to_world | uint64 timestamp_color, timestamp_depth, color bytes, depth bytes
               | colour bytes | depth bytes
    (IMU data may follow the frames; it is not read.)

The file is read frame by frame from a file object, so memory stays flat in the file size (scans are
1-3 GB). Lost tracking is recorded as a pose full of ``-inf``; such frames come out with an all-NaN pose.
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from cnmprep.datasets.base import Frame, ScanReader, collect_frame_files
from cnmprep.datasets.imageio import (
    FrameSizeGuard,
    check_image_dimensions,
    decode_color_bytes,
    is_jpeg,
    is_png,
    pose_or_invalid,
    read_matrix_txt,
)
from cnmprep.errors import DatasetError, InputError, check_array
from cnmprep.geometry.camera import pose_is_valid

__all__ = ["COLOR_COMPRESSION", "DEPTH_COMPRESSION", "EXPORT_DIRS", "SENS_VERSION", "iter_sens", "read_sens_header",
           "ScanNetReader", "SensHeader", "write_sens"]

SENS_VERSION = 4
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_MATRICES = struct.Struct("<64f")
_CODES = struct.Struct("<iiIIIIfQ")
_FRAME_HEADER = struct.Struct("<16fQQQQ")
_MAX_NAME_BYTES = 1 << 16
EXPORT_DIRS = ("color", "depth", "pose")


@dataclass(frozen=True)
class SensHeader:
    """Header of a ``.sens`` file. Matrices (4, 4) float64 (stored float32); sizes in pixels.

    ``frames_offset`` is the byte offset of the first frame record.
    """

    version: int
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: int
    depth_compression: int
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float
    num_frames: int
    frames_offset: int


def _read_exact(fh: BinaryIO, size: int, path: Path, what: str) -> bytes:
    data = fh.read(size)
    if len(data) != size:
        raise DatasetError(path, f"truncated .sens file: {what} needs {size} bytes, only {len(data)} left")
    return data


def read_sens_header(fh: BinaryIO, path: str | Path) -> SensHeader:
    """Parse the header of a ``.sens`` file from the start of ``fh``; DatasetError naming ``path`` if bad."""
    path = Path(path)
    (version,) = struct.unpack("<I", _read_exact(fh, 4, path, "the version"))
    if version != SENS_VERSION:
        raise DatasetError(path, f"unsupported .sens version {version} (expected {SENS_VERSION})")
    (name_len,) = struct.unpack("<Q", _read_exact(fh, 8, path, "the sensor name length"))
    if name_len > _MAX_NAME_BYTES:
        raise DatasetError(path, f"corrupt .sens header: sensor name length {name_len} bytes")
    name = _read_exact(fh, name_len, path, "the sensor name").decode("utf-8", errors="replace")
    mats = np.array(_MATRICES.unpack(_read_exact(fh, _MATRICES.size, path, "the calibration matrices")),
                    dtype=np.float32).astype(np.float64).reshape(4, 4, 4)
    codes = _CODES.unpack(_read_exact(fh, _CODES.size, path, "the image formats and frame count"))
    color_comp, depth_comp, cw, ch, dw, dh, shift, count = codes
    if color_comp not in COLOR_COMPRESSION or depth_comp not in DEPTH_COMPRESSION:
        raise DatasetError(path, f"corrupt .sens header: compression codes colour {color_comp}, depth {depth_comp}")
    if min(cw, ch, dw, dh) == 0 or not np.isfinite(shift) or shift <= 0:
        raise DatasetError(path, f"corrupt .sens header: colour {cw}x{ch}, depth {dw}x{dh}, depth shift {shift}")
    check_image_dimensions(cw, ch, path, "the header's colour image")
    check_image_dimensions(dw, dh, path, "the header's depth image")
    return SensHeader(version=version, sensor_name=name, intrinsic_color=mats[0], extrinsic_color=mats[1],
                      intrinsic_depth=mats[2], extrinsic_depth=mats[3], color_compression=color_comp,
                      depth_compression=depth_comp, color_width=cw, color_height=ch, depth_width=dw,
                      depth_height=dh, depth_shift=float(shift), num_frames=count, frames_offset=fh.tell())


def _decode_sens_depth(data: bytes, header: SensHeader, path: Path, index: int) -> np.ndarray:
    expected = header.depth_width * header.depth_height * 2
    if header.depth_compression == 1:
        # streamed with a cap: a stream that inflates past the frame's size (a zlib bomb) stops there
        inflater = zlib.decompressobj()
        try:
            data = inflater.decompress(data, expected + 1)
        except zlib.error as exc:
            raise DatasetError(path, f"frame {index}: corrupt zlib depth stream ({exc})") from None
        if len(data) > expected or inflater.unconsumed_tail:
            raise DatasetError(path, f"frame {index}: depth stream inflates to more than the {expected} bytes of a "
                                     f"{header.depth_width}x{header.depth_height} uint16 image")
    elif header.depth_compression != 0:
        name = DEPTH_COMPRESSION[header.depth_compression]
        raise DatasetError(path, f"depth compression {name!r} is not supported (expected zlib_ushort or raw_ushort)")
    if len(data) != expected:
        raise DatasetError(path, f"frame {index}: depth has {len(data)} bytes, expected {expected} "
                           f"({header.depth_width}x{header.depth_height} uint16)")
    raw = np.frombuffer(data, dtype="<u2").reshape(header.depth_height, header.depth_width)
    depth = raw.astype(np.float32) / np.float32(header.depth_shift)
    return depth


def _decode_sens_color(data: bytes, header: SensHeader, path: Path, index: int) -> np.ndarray:
    if header.color_compression == 0:
        expected = header.color_width * header.color_height * 3
        if len(data) != expected:
            raise DatasetError(path, f"frame {index}: raw colour has {len(data)} bytes, expected {expected}")
        return np.frombuffer(data, dtype=np.uint8).reshape(header.color_height, header.color_width, 3).copy()
    color = decode_color_bytes(data, f"{path} (frame {index})")
    if color.shape[:2] != (header.color_height, header.color_width):
        raise DatasetError(path, f"frame {index}: colour is {color.shape[1]}x{color.shape[0]}, header says "
                           f"{header.color_width}x{header.color_height}")
    return color


def _max_record_bytes(header: SensHeader) -> int:
    """Largest colour or depth record a frame of this header may have: its raw size plus slack (compressed
    data can exceed raw by a little), at least 1 MiB."""
    raw = max(header.color_width * header.color_height * 3, header.depth_width * header.depth_height * 2)
    return max(1 << 20, 2 * raw + 4096)


def _color_to_depth(extrinsic_color: np.ndarray, extrinsic_depth: np.ndarray) -> np.ndarray:
    """Colour-to-depth camera transform ``inv(E_depth) E_color`` of the calibration's extrinsics (both map
    their camera into a common rig frame); identity when they are degenerate (zeros or non-finite)."""
    if not (pose_is_valid(extrinsic_color) and pose_is_valid(extrinsic_depth)):
        return np.eye(4)
    return np.linalg.inv(extrinsic_depth) @ extrinsic_color


def iter_sens(path: str | Path, every: int = 1) -> Iterator[tuple[SensHeader, Frame]]:
    """Stream ``(header, frame)`` for every ``every``-th frame of a ``.sens`` file, one frame in memory at a time.

    Skipped frames are seeked over without reading their images. DatasetError names the file and frame
    on any truncation or corruption.
    """
    path = Path(path)
    if every < 1:
        raise InputError(f"every must be >= 1, got {every}")
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise DatasetError(path, ".sens file is missing") from None
    with fh:
        file_size = os.fstat(fh.fileno()).st_size
        header = read_sens_header(fh, path)
        K_color = header.intrinsic_color[:3, :3].copy()
        K_depth = header.intrinsic_depth[:3, :3].copy()
        color_to_depth = _color_to_depth(header.extrinsic_color, header.extrinsic_depth)
        for index in range(header.num_frames):
            record = _read_exact(fh, _FRAME_HEADER.size, path, f"frame {index} header")
            values = _FRAME_HEADER.unpack(record)
            pose_raw = np.array(values[:16], dtype=np.float32).astype(np.float64).reshape(4, 4)
            ts_color, ts_depth, color_bytes, depth_bytes = values[16:]
            remaining = file_size - fh.tell()
            limit = _max_record_bytes(header)
            if color_bytes > limit or depth_bytes > limit:
                raise DatasetError(path, f"frame {index}: image records of {color_bytes} and {depth_bytes} bytes, "
                                         f"above the {limit} bytes a {header.color_width}x{header.color_height} frame "
                                         "can need (corrupt frame header)")
            if color_bytes + depth_bytes > remaining:
                raise DatasetError(path, f"truncated .sens file: frame {index} needs {color_bytes + depth_bytes} "
                                   f"image bytes, only {remaining} left")
            if index % every:
                fh.seek(color_bytes + depth_bytes, os.SEEK_CUR)
                continue
            color_data = fh.read(color_bytes)
            color = _decode_sens_color(color_data, header, path, index)
            depth = _decode_sens_depth(fh.read(depth_bytes), header, path, index)
            jpeg = color_data if header.color_compression == 2 and is_jpeg(color_data) else None
            png = color_data if header.color_compression == 1 and is_png(color_data) else None
            frame = Frame(frame_id=index, color=color, depth=depth, K_color=K_color, K_depth=K_depth,
                          cam_to_world=pose_or_invalid(pose_raw, f"{path} (frame {index})"),
                          timestamp=ts_depth * 1e-6, source=f"{path}#{index}", color_to_depth=color_to_depth,
                          color_jpeg=jpeg, color_png=png)
            yield header, frame


def write_sens(path: str | Path, frames: Iterable[tuple[np.ndarray, bytes, np.ndarray, int, int]], *,
               K_color: np.ndarray, K_depth: np.ndarray, color_size: tuple[int, int],
               depth_size: tuple[int, int], sensor_name: str = "StructureSensor", depth_shift: float = 1000.0,
               zlib_level: int = 1) -> int:
    """Write a ``.sens`` v4 file (JPEG colour, zlib_ushort depth), streaming the frames.

    Args:
        path: output file.
        frames: iterable of ``(cam_to_world (4, 4) float (non-finite -> written as -inf), colour JPEG bytes,
            depth (Hd, Wd) uint16 in units of 1/depth_shift m, timestamp_color, timestamp_depth (microseconds))``.
        K_color, K_depth: (3, 3) intrinsics; color_size, depth_size: (width, height).
    Returns:
        Number of frames written (the header's frame count is patched at the end).
    """
    check_array("K_color", K_color, shape=(3, 3), dtype_kind="fiu")
    check_array("K_depth", K_depth, shape=(3, 3), dtype_kind="fiu")
    (cw, ch), (dw, dh) = color_size, depth_size
    mats = []
    for K in (K_color, np.eye(4), K_depth, np.eye(4)):
        m = np.eye(4)
        m[: K.shape[0], : K.shape[1]] = K
        mats.append(m)
    name = sensor_name.encode()
    with open(path, "wb") as fh:
        fh.write(struct.pack("<IQ", SENS_VERSION, len(name)) + name)
        fh.write(_MATRICES.pack(*np.concatenate([m.ravel() for m in mats]).astype(np.float32)))
        fh.write(struct.pack("<iiIIIIf", 2, 1, cw, ch, dw, dh, depth_shift))
        count_offset = fh.tell()
        fh.write(struct.pack("<Q", 0))
        count = 0
        for pose, color_jpeg, depth_raw, ts_color, ts_depth in frames:
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise InputError(f"pose of frame {count}: expected shape (4, 4), got {pose.shape}")
            if not np.all(np.isfinite(pose)):
                pose = np.full((4, 4), -np.inf)
            if depth_raw.dtype != np.uint16 or depth_raw.shape != (dh, dw):
                raise InputError(f"depth of frame {count}: expected ({dh}, {dw}) uint16, got {depth_raw.shape} "
                                 f"{depth_raw.dtype}")
            depth_bytes = zlib.compress(depth_raw.astype("<u2").tobytes(), zlib_level)
            fh.write(_FRAME_HEADER.pack(*pose.astype(np.float32).ravel(), int(ts_color), int(ts_depth),
                                        len(color_jpeg), len(depth_bytes)))
            fh.write(color_jpeg)
            fh.write(depth_bytes)
            count += 1
        fh.seek(count_offset)
        fh.write(struct.pack("<Q", count))
    return count


def _numeric_stem(path: Path) -> int | None:
    return int(path.stem) if re.fullmatch(r"\d+", path.stem) else None


def _sens_in_folder(folder: Path) -> Path | None:
    named = folder / f"{folder.name}.sens"
    if named.is_file():
        return named
    found = sorted(folder.glob("*.sens"))
    return found[0] if len(found) == 1 else None


def _is_export(folder: Path) -> bool:
    return all((folder / d).is_dir() for d in EXPORT_DIRS)


class ScanNetReader(ScanReader):
    """One ScanNet scan: a ``.sens`` file (or a folder holding ``<scan>.sens``), or an export folder with
    ``color/N.jpg``, ``depth/N.png`` (uint16 mm), ``pose/N.txt`` and ``intrinsic/``.

    A folder holding both reads its ``.sens``. Frames keep the colour camera's size and ``K_color``;
    ``K_depth`` is the depth camera's; frame ids are the frame's index in the ``.sens`` (the export's N).
    """

    dataset = "scannet"

    def __init__(self, path: str | Path) -> None:
        super().__init__(path)
        self.sens_path = _sens_in_folder(self.path) if self.path.is_dir() else self.path
        self._export_files: dict[int, dict[str, Path]] | None = None
        self._num_frames: int | None = None

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        if path.suffix == ".sens":
            return path.is_file()
        return path.is_dir() and (_sens_in_folder(path) is not None or _is_export(path))

    @classmethod
    def discover(cls, root: Path) -> list[Path]:
        found: list[Path] = []
        for folder, dirs, files in os.walk(root):
            here = Path(folder)
            sens = sorted(f for f in files if f.endswith(".sens"))
            if sens:
                found.extend(here / f for f in sens)
            elif _is_export(here):
                found.append(here)
            dirs[:] = sorted(d for d in dirs if d not in (*EXPORT_DIRS, "intrinsic"))
        return sorted(found)

    @property
    def name(self) -> str:
        return self.sens_path.stem if self.sens_path is not None else self.path.name

    def __len__(self) -> int:
        if self._num_frames is None:
            if self.sens_path is not None:
                try:
                    with open(self.sens_path, "rb") as fh:
                        self._num_frames = read_sens_header(fh, self.sens_path).num_frames
                except FileNotFoundError:
                    raise DatasetError(self.sens_path, ".sens file is missing") from None
            else:
                self._num_frames = len(self._export_frame_files())
        return self._num_frames

    def frames(self, every: int = 1) -> Iterator[Frame]:
        if every < 1:
            raise InputError(f"every must be >= 1, got {every}")
        if self.sens_path is not None:
            yielded = False
            guard = FrameSizeGuard()
            for _, frame in iter_sens(self.sens_path, every):
                guard.check(frame.color, frame.depth, self.sens_path, self.sens_path)
                yielded = True
                yield frame
            if not yielded:
                raise DatasetError(self.sens_path, "empty sequence: the .sens file holds no frames")
            return
        yield from self._export_frames(every)

    # ------------------------------------------------------------------------------------------ export
    def _export_frame_files(self) -> dict[int, dict[str, Path]]:
        if self._export_files is None:
            kinds = {}
            for kind, sub, suffix in (("color", "color", ".jpg"), ("depth", "depth", ".png"), ("pose", "pose", ".txt")):
                folder = self.path / sub
                kinds[kind] = [(n, p) for p in folder.glob(f"*{suffix}") if (n := _numeric_stem(p)) is not None]
            self._export_files = collect_frame_files(kinds)
        return self._export_files

    def _export_frames(self, every: int) -> Iterator[Frame]:
        files = self._export_frame_files()
        if not any("color" in found for found in files.values()):
            raise DatasetError(self.path / "color", "empty sequence: no color/N.jpg frames")
        intrinsic = self.path / "intrinsic"
        K_color = read_matrix_txt(intrinsic / "intrinsic_color.txt", 4, 4)[:3, :3]
        K_depth = read_matrix_txt(intrinsic / "intrinsic_depth.txt", 4, 4)[:3, :3]
        color_to_depth = np.eye(4)
        ext_c, ext_d = intrinsic / "extrinsic_color.txt", intrinsic / "extrinsic_depth.txt"
        if ext_c.is_file() and ext_d.is_file():
            color_to_depth = _color_to_depth(read_matrix_txt(ext_c, 4, 4), read_matrix_txt(ext_d, 4, 4))
        guard = FrameSizeGuard()
        for position, (frame_id, found) in enumerate(files.items()):
            if position % every:
                continue
            color_path = found.get("color", self.path / "color" / f"{frame_id}.jpg")
            depth_path = found.get("depth", self.path / "depth" / f"{frame_id}.png")
            pose_path = found.get("pose", self.path / "pose" / f"{frame_id}.txt")
            f = self.load_frame_files(frame_id, color_path, depth_path, pose_path, guard)
            yield Frame(frame_id=frame_id, color=f.color, depth=f.depth, K_color=K_color.copy(),
                        K_depth=K_depth.copy(), cam_to_world=f.cam_to_world, source=str(color_path),
                        color_to_depth=color_to_depth, color_jpeg=f.color_jpeg, color_png=f.color_png, flags=f.flags)
