"""Decoding helpers shared by the readers: images, depth encodings, text matrices, colour resampling.

Every reader function raises :class:`~cnmprep.errors.DatasetError` naming the file when it cannot decode it.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from cnmprep.errors import DatasetError, InputError, ShardError, check_array
from cnmprep.geometry.camera import invalid_pose, pose_is_valid
from cnmprep.limits import MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE

__all__ = ["PNG_COMPRESSION", "check_image_dimensions", "decode_color", "decode_color_bytes", "decode_jpeg",
           "depth_from_mm", "depth_to_mm", "encode_jpeg", "encode_png", "encoded_image_size", "fill_missing",
           "FrameSizeGuard", "is_jpeg", "is_png", "jpeg_size", "png_size", "pose_or_invalid", "read_color",
           "read_color_source", "read_matrix_txt", "read_text_file", "read_u16_png", "sun3d_depth_decode",
           "sun3d_depth_encode", "write_color", "write_u16_png"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_LIBJPEG_WARNINGS = ("Corrupt JPEG", "Premature end of JPEG", "JPEG datastream", "Invalid JPEG", "Bogus ",
                     "Unsupported JPEG", "Warning:")


def check_image_dimensions(width: int, height: int, source: str | Path, what: str = "image") -> None:
    """DatasetError naming ``source`` when a (width, height) image is empty or above the decoding limits
    (:data:`MAX_IMAGE_SIDE`, :data:`MAX_IMAGE_PIXELS`), before any memory is allocated for it."""
    if width <= 0 or height <= 0:
        raise DatasetError(source, f"{what} header gives an empty size {width}x{height}")
    if width > MAX_IMAGE_SIDE or height > MAX_IMAGE_SIDE or width * height > MAX_IMAGE_PIXELS:
        raise DatasetError(source, f"{what} is {width}x{height} pixels, above the limit ({MAX_IMAGE_SIDE} per side, "
                                   f"{MAX_IMAGE_PIXELS} in all): refusing to decode it")


def encoded_image_size(data: bytes | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's frame header, without decoding; None if neither."""
    return png_size(data) or jpeg_size(data)


def _imdecode_checked(buf: np.ndarray, flags: int, source: str | Path, what: str) -> np.ndarray | None:
    """``cv2.imdecode`` after a header size check; libjpeg's warnings (printed on stderr, e.g. "Corrupt JPEG
    data: premature end of data segment", which still yields an image) become a DatasetError naming
    ``source``. Captures file descriptor 2 around the call (a process-wide redirection of a few microseconds)."""
    size = encoded_image_size(buf)
    if size is not None:
        check_image_dimensions(size[0], size[1], source, what)
    if bytes(buf[:2]) != b"\xff\xd8":
        return cv2.imdecode(buf, flags)
    sys.stderr.flush()
    capture = _capture_file()
    saved = os.dup(2)
    try:
        os.dup2(capture.fileno(), 2)
        img = cv2.imdecode(buf, flags)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    text = ""
    if os.lseek(capture.fileno(), 0, os.SEEK_END) > 0:  # libjpeg wrote something (rare): read and reset
        os.lseek(capture.fileno(), 0, os.SEEK_SET)
        text = os.read(capture.fileno(), 1 << 16).decode("utf-8", errors="replace").strip()
        os.ftruncate(capture.fileno(), 0)
        os.lseek(capture.fileno(), 0, os.SEEK_SET)
    if text:
        if any(w in text for w in _LIBJPEG_WARNINGS):
            raise DatasetError(source, f"{what} is a corrupt JPEG (libjpeg: {text.splitlines()[0]})")
        sys.stderr.write(text + "\n")
    return img


_CAPTURE: tuple[int, object] | None = None


def _capture_file():
    """This process's file that receives stderr while a JPEG decodes (made once per process)."""
    global _CAPTURE
    if _CAPTURE is None or _CAPTURE[0] != os.getpid():
        _CAPTURE = (os.getpid(), tempfile.TemporaryFile())
    return _CAPTURE[1]


def decode_color_bytes(data: bytes | np.ndarray, source: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from encoded JPEG/PNG bytes; DatasetError naming ``source`` if they do not decode,
    decode with a libjpeg warning, or are larger than the decoding limits."""
    buf = np.frombuffer(data, dtype=np.uint8)
    img = _imdecode_checked(buf, cv2.IMREAD_COLOR, source, "colour image") if buf.size else None
    if img is None:
        raise DatasetError(source, "colour image does not decode (corrupt or not a JPEG/PNG)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_bytes(path: Path, what: str) -> bytes:
    """The bytes of ``path``; DatasetError "<what> is missing" naming it if it does not exist."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(path, f"{what} is missing") from None


def read_color(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a JPEG/PNG file."""
    path = Path(path)
    return decode_color_bytes(_read_bytes(path, "colour image"), path)


def is_jpeg(data: bytes) -> bool:
    """True if ``data`` starts with the JPEG start-of-image marker (FF D8 FF)."""
    return data[:3] == b"\xff\xd8\xff"


def is_png(data: bytes) -> bool:
    """True if ``data`` starts with the PNG signature."""
    return data[:8] == b"\x89PNG\r\n\x1a\n"


def read_color_source(path: str | Path) -> tuple[np.ndarray, bytes | None, bytes | None]:
    """(H, W, 3) uint8 RGB of a JPEG/PNG file, and the file's bytes: ``(rgb, jpeg, None)`` for a JPEG,
    ``(rgb, None, png)`` for a PNG.

    The bytes are what :attr:`cnmprep.datasets.base.Frame.color_jpeg` / ``color_png`` carry, so that a
    converter can store the source's own file untouched (``rgb`` is their decoding).
    """
    path = Path(path)
    data = _read_bytes(path, "colour image")
    rgb = decode_color_bytes(data, path)
    return rgb, (data if is_jpeg(data) else None), (data if is_png(data) else None)


def read_u16_png(path: str | Path) -> np.ndarray:
    """(H, W) uint16 raw values of a single-channel 16-bit PNG (a depth image)."""
    path = Path(path)
    buf = np.frombuffer(_read_bytes(path, "depth image"), dtype=np.uint8)
    img = _imdecode_checked(buf, cv2.IMREAD_UNCHANGED, path, "depth image") if buf.size else None
    if img is None:
        raise DatasetError(path, "depth image does not decode (corrupt or not a PNG)")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise DatasetError(path, f"depth image must be single-channel uint16, got {img.dtype} with shape {img.shape}")
    return img


def write_u16_png(path: str | Path, values: np.ndarray) -> None:
    """Write an (H, W) uint16 array as a 16-bit PNG."""
    check_array("values", values, ndim=2)
    if values.dtype != np.uint16:
        raise InputError(f"values: expected dtype uint16, got {values.dtype}")
    if not cv2.imwrite(str(path), values):
        raise InputError(f"could not write PNG {path}")


def write_color(path: str | Path, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an (H, W, 3) uint8 RGB image; the suffix of ``path`` picks JPEG or PNG."""
    check_array("rgb", rgb, shape=(None, None, 3))
    if rgb.dtype != np.uint8:
        raise InputError(f"rgb: expected dtype uint8, got {rgb.dtype}")
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if str(path).lower().endswith((".jpg", ".jpeg")) else []
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params):
        raise InputError(f"could not write image {path}")


def depth_from_mm(raw: np.ndarray, invalid_values: tuple[int, ...] = (0,)) -> np.ndarray:
    """(H, W) float32 metres (``mm / 1000`` correctly rounded to float32) from uint16 millimetres;
    ``invalid_values`` map to 0."""
    depth = raw.astype(np.float32) / np.float32(1000.0)
    for code in invalid_values:
        depth[raw == code] = 0.0
    return depth


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres (rounded) from float metres; 0 stays 0, values above 65.534 m saturate to 0."""
    check_array("depth", depth, ndim=2, dtype_kind="f")
    mm = np.rint(np.asarray(depth, np.float64) * 1000.0)
    mm[(mm < 0) | (mm > 65534) | ~np.isfinite(mm)] = 0
    return mm.astype(np.uint16)


def sun3d_depth_decode(raw: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres from SUN3D's bit-rotated uint16 depth: ``((v >> 3) | (v << 13)) & 0xFFFF / 1000``."""
    check_array("raw", raw, ndim=2)
    if raw.dtype != np.uint16:
        raise InputError(f"raw: expected dtype uint16, got {raw.dtype}")
    mm = (raw >> np.uint16(3)) | (raw << np.uint16(13))
    return mm.astype(np.float32) / np.float32(1000.0)


def sun3d_depth_encode(mm: np.ndarray) -> np.ndarray:
    """(H, W) uint16 SUN3D bit-rotated encoding of uint16 millimetres (inverse of :func:`sun3d_depth_decode`)."""
    check_array("mm", mm, ndim=2)
    if mm.dtype != np.uint16:
        raise InputError(f"mm: expected dtype uint16, got {mm.dtype}")
    return (mm << np.uint16(3)) | (mm >> np.uint16(13))


def read_text_file(path: str | Path, what: str) -> str:
    """The text of a small metadata file (a pose, list, split or metadata file of a dataset layout).

    Raises DatasetError naming ``path``: ``"<what> is missing"``, or ``"cannot read <what>: <cause>"`` for an
    unreadable or non-UTF-8 file.
    """
    path = Path(path)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise DatasetError(path, f"{what} is missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read {what}: {exc}") from None


def read_matrix_txt(path: str | Path, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    """(rows, cols) float64 matrix of a whitespace-separated text file (tabs, CRLF and ``-inf``/``nan`` accepted).

    ``rows``/``cols`` None accept any count; a shape mismatch or a non-number raises DatasetError.
    """
    path = Path(path)
    text = read_text_file(path, "file")
    lines = [line.split() for line in text.splitlines() if line.strip()]
    try:
        values = [[float(x) for x in line] for line in lines]
    except ValueError as exc:
        raise DatasetError(path, f"contains a value that is not a number ({exc})") from None
    widths = {len(line) for line in values}
    if not values or len(widths) != 1:
        raise DatasetError(path, f"expected a matrix of numbers, got rows of lengths {sorted(widths) or [0]}")
    matrix = np.array(values, dtype=np.float64)
    if (rows is not None and matrix.shape[0] != rows) or (cols is not None and matrix.shape[1] != cols):
        want = f"{rows if rows is not None else '*'}x{cols if cols is not None else '*'}"
        raise DatasetError(path, f"expected a {want} matrix, got {matrix.shape[0]}x{matrix.shape[1]}")
    return matrix


def pose_or_invalid(matrix: np.ndarray, source: str | Path, allow_3x4: bool = False) -> np.ndarray:
    """(4, 4) float64 camera-to-world from a parsed pose; with ``allow_3x4`` a (3, 4) ``[R|t]`` gets the row
    (0, 0, 0, 1). A non-finite (-inf/NaN) or non-rigid matrix becomes the all-NaN invalid pose. Any other
    shape raises DatasetError naming ``source``."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if allow_3x4 and matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
    if matrix.shape != (4, 4):
        raise DatasetError(source, f"pose must be a 4x4 matrix, got shape {matrix.shape[0]}x{matrix.shape[1]}"
                           if matrix.ndim == 2 else f"pose must be a 4x4 matrix, got shape {matrix.shape}")
    if not pose_is_valid(matrix):
        return invalid_pose()
    return matrix


def fill_missing(color: np.ndarray | None, depth: np.ndarray | None,
                 guard: FrameSizeGuard) -> tuple[np.ndarray, np.ndarray]:
    """Stand-ins for the images of a flagged frame whose file is missing (``allow_missing``): black colour
    and all-invalid depth at the scan's sizes (those of its first frame, else of the other image)."""
    if color is None:
        shape = guard.color_shape or ((*depth.shape, 3) if depth is not None else None)
        if shape is None:
            raise DatasetError(None, "a frame has neither a colour nor a depth image")
        color = np.zeros(shape, np.uint8)
    if depth is None:
        depth = np.zeros(guard.depth_shape or color.shape[:2], np.float32)
    return color, depth


class FrameSizeGuard:
    """Checks that every frame of a scan has the colour and depth sizes of its first frame."""

    def __init__(self) -> None:
        self.color_shape: tuple[int, ...] | None = None
        self.depth_shape: tuple[int, ...] | None = None

    def check(self, color: np.ndarray, depth: np.ndarray, color_source: str | Path, depth_source: str | Path) -> None:
        """Raise DatasetError naming the offending file if a size differs from the first frame's."""
        if self.color_shape is None or self.depth_shape is None:
            self.color_shape, self.depth_shape = color.shape, depth.shape
            return
        if color.shape != self.color_shape:
            raise DatasetError(color_source, f"colour image is {color.shape[1]}x{color.shape[0]}, but the scan's first "
                               f"frame is {self.color_shape[1]}x{self.color_shape[0]}")
        if depth.shape != self.depth_shape:
            raise DatasetError(depth_source, f"depth image is {depth.shape[1]}x{depth.shape[0]}, but the scan's first "
                               f"frame is {self.depth_shape[1]}x{self.depth_shape[0]}")


PNG_COMPRESSION = 3  # zlib level of stored PNGs (lossless at every level; 3 trades size for speed)


def encode_jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB image."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise InputError("JPEG encoding failed")
    return buf.tobytes()


def encode_png(rgb: np.ndarray, level: int = PNG_COMPRESSION) -> bytes:
    """Lossless PNG bytes of an (H, W, 3) uint8 RGB image (zlib ``level`` 0-9)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise InputError("PNG encoding failed")
    return buf.tobytes()


def decode_color(data: bytes | np.ndarray, source: str = "<bytes>") -> np.ndarray:
    """(H, W, 3) uint8 RGB from stored JPEG or PNG bytes; raises :class:`ShardError` naming ``source`` if corrupt."""
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise ShardError(source, "colour image does not decode as JPEG or PNG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_jpeg(data: bytes | np.ndarray, source: str = "<bytes>") -> np.ndarray:
    """(H, W, 3) uint8 RGB from JPEG bytes; raises :class:`ShardError` naming ``source`` if corrupt."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ShardError(source, "colour image does not decode as JPEG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_size(data: bytes | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header without decoding it; None if no header is found."""
    buf = bytes(data) if not isinstance(data, bytes) else data
    if buf[:2] != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(buf):
        if buf[pos] != 0xFF:
            return None
        marker = buf[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        length = int.from_bytes(buf[pos + 2:pos + 4], "big")
        if marker in _SOF_MARKERS:
            if pos + 9 > len(buf):
                return None
            height = int.from_bytes(buf[pos + 5:pos + 7], "big")
            width = int.from_bytes(buf[pos + 7:pos + 9], "big")
            return width, height
        pos += 2 + length
    return None


def png_size(data: bytes | np.ndarray) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk without decoding it; None if ``data`` is not a PNG."""
    buf = bytes(data[:24]) if not isinstance(data, bytes) else data[:24]
    if len(buf) < 24 or buf[:8] != _PNG_SIGNATURE or buf[12:16] != b"IHDR":
        return None
    return int.from_bytes(buf[16:20], "big"), int.from_bytes(buf[20:24], "big")
