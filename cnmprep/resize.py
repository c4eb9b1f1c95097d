"""Resizing frames to the shard size, and resampling colour into the depth camera.

Pixel-centre convention of :mod:`cnmprep.geometry.camera`: a destination pixel ``u'`` of an image resized
from width ``W`` to ``W'`` looks at the source coordinate ``x = (u' + 0.5) W / W' - 0.5`` (the convention of
``cv2.resize``), so the intrinsics of the result are exactly ``scale_intrinsics(K, (W, H), (W', H'))``.

Depth is never interpolated across invalid pixels or across depth discontinuities: the default
``"nearest"`` method takes the source pixel containing the mapped centre (so every output value is a
measured value, and resizing to the native size is the identity); ``"edge_aware"`` interpolates bilinearly
where the four neighbours are valid and within a relative spread, and falls back to the nearest pixel
elsewhere.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.camera import scale_intrinsics

__all__ = ["DEPTH_METHODS", "EDGE_AWARE_MAX_SPREAD", "resample_color_to_depth", "resize_color", "resize_depth",
           "source_coordinates"]

DEPTH_METHODS = ("nearest", "edge_aware")
EDGE_AWARE_MAX_SPREAD = 0.05  # neighbours further apart than 5 % of the nearest one are a discontinuity


def _check_size(name: str, size: tuple[int, int]) -> tuple[int, int]:
    if (not isinstance(size, tuple | list) or len(size) != 2
            or not all(isinstance(s, int | np.integer) and s > 0 for s in size)):
        raise InputError(f"{name}: expected (width, height) of positive ints, got {size!r}")
    return int(size[0]), int(size[1])


def source_coordinates(dst_len: int, src_len: int) -> np.ndarray:
    """Source coordinate (float64, pixel centres at integers) of each of ``dst_len`` resized pixel centres."""
    return (np.arange(dst_len, dtype=np.float64) + 0.5) * (src_len / dst_len) - 0.5


def resize_color(color: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an RGB image to ``size`` = (width, height).

    Area interpolation when shrinking (no aliasing), bilinear when enlarging; pixel-centre convention.

    Args:
        color: (H, W, 3) uint8 RGB.
        size: (width, height) of the result.
    Returns:
        (height, width, 3) uint8 RGB; the input itself when it already has that size.
    """
    check_array("color", color, ndim=3, dtype_kind="u")
    if color.shape[2] != 3:
        raise InputError(f"color: expected 3 channels (H, W, 3), got shape {color.shape}")
    w, h = _check_size("size", size)
    if (color.shape[1], color.shape[0]) == (w, h):
        return color
    shrinking = w <= color.shape[1] and h <= color.shape[0]
    return cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def resize_depth(depth: np.ndarray, size: tuple[int, int], method: str = "nearest") -> np.ndarray:
    """Resize a depth map to ``size`` = (width, height) without mixing valid and invalid pixels.

    Args:
        depth: (H, W) float depth in metres, 0 (or non-finite) = invalid.
        size: (width, height) of the result.
        method: ``"nearest"`` (every output value is a source value) or ``"edge_aware"`` (bilinear where
            the four neighbours are valid and within :data:`EDGE_AWARE_MAX_SPREAD` of each other,
            nearest elsewhere).
    Returns:
        (height, width) float32 metres, 0 = invalid.
    """
    check_array("depth", depth, ndim=2, dtype_kind="fiu")
    if method not in DEPTH_METHODS:
        raise InputError(f"method: expected one of {DEPTH_METHODS}, got {method!r}")
    w, h = _check_size("size", size)
    src = np.asarray(depth, dtype=np.float32)
    src = np.where(np.isfinite(src) & (src > 0), src, np.float32(0))
    src_h, src_w = src.shape
    if (src_w, src_h) == (w, h):
        return src
    xs, ys = source_coordinates(w, src_w), source_coordinates(h, src_h)
    # nearest: the source pixel whose area contains the mapped centre ([i - 0.5, i + 0.5) belongs to pixel i)
    col = np.clip(np.floor(xs + 0.5), 0, src_w - 1).astype(np.intp)
    row = np.clip(np.floor(ys + 0.5), 0, src_h - 1).astype(np.intp)
    nearest = src[row[:, None], col[None, :]]
    if method == "nearest":
        return nearest
    x0 = np.clip(np.floor(xs), 0, src_w - 1).astype(np.intp)
    y0 = np.clip(np.floor(ys), 0, src_h - 1).astype(np.intp)
    x1, y1 = np.minimum(x0 + 1, src_w - 1), np.minimum(y0 + 1, src_h - 1)
    fx = np.clip(xs - x0, 0, 1).astype(np.float32)[None, :]
    fy = np.clip(ys - y0, 0, 1).astype(np.float32)[:, None]
    d00, d01 = src[y0[:, None], x0[None, :]], src[y0[:, None], x1[None, :]]
    d10, d11 = src[y1[:, None], x0[None, :]], src[y1[:, None], x1[None, :]]
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    smooth = (lo > 0) & (hi - lo <= EDGE_AWARE_MAX_SPREAD * lo)
    bilinear = (d00 * (1 - fx) + d01 * fx) * (1 - fy) + (d10 * (1 - fx) + d11 * fx) * fy
    return np.where(smooth, bilinear, nearest).astype(np.float32)


def resample_color_to_depth(color: np.ndarray, K_color: np.ndarray, K_target: np.ndarray,
                            size: tuple[int, int], color_to_depth: np.ndarray | None = None) -> np.ndarray:
    """Resample a colour image into the (depth) camera ``K_target`` of size ``size`` = (width, height).

    A target pixel ``p`` takes the colour at ``K_color R K_target^-1 p`` (homography of the rotation
    ``R`` from the target to the colour camera frame; the translation between the two cameras is
    ignored, as it is below a centimetre and zero in the ScanNet calibration files). When the colour
    image is much larger than the target, it is first shrunk with area interpolation so the final
    bilinear warp does not alias.

    Args:
        color: (Hc, Wc, 3) uint8 RGB with intrinsics ``K_color`` (3, 3).
        K_target: (3, 3) intrinsics of the result, pixel centres at integers.
        size: (width, height) of the result.
        color_to_depth: (4, 4) transform of colour-camera points into the target camera frame;
            None = identity.
    Returns:
        (height, width, 3) uint8 RGB; pixels that map outside the colour image are black.
    """
    check_array("color", color, shape=(None, None, 3), dtype_kind="u")
    check_array("K_color", K_color, shape=(3, 3), dtype_kind="fiu")
    check_array("K_target", K_target, shape=(3, 3), dtype_kind="fiu")
    w, h = _check_size("size", size)
    K_c = np.asarray(K_color, dtype=np.float64)
    K_t = np.asarray(K_target, dtype=np.float64)
    rotation = np.eye(3)
    if color_to_depth is not None:
        check_array("color_to_depth", color_to_depth, shape=(4, 4), dtype_kind="f")
        rotation = np.asarray(color_to_depth, dtype=np.float64)[:3, :3].T  # target frame -> colour frame
    if (np.allclose(K_c, K_t) and np.allclose(rotation, np.eye(3))
            and (color.shape[1], color.shape[0]) == (w, h)):
        return color
    # pre-shrink so one colour pixel covers no less than about one target pixel
    shrink = min(1.0, K_t[0, 0] / K_c[0, 0], K_t[1, 1] / K_c[1, 1])
    if shrink < 0.75:
        src_size = (color.shape[1], color.shape[0])
        small = (max(1, round(src_size[0] * shrink)), max(1, round(src_size[1] * shrink)))
        K_c = scale_intrinsics(K_c, src_size, small)
        color = cv2.resize(color, small, interpolation=cv2.INTER_AREA)
    target_to_color = K_c @ rotation @ np.linalg.inv(K_t)
    return cv2.warpPerspective(color, target_to_color, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
