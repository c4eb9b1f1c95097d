"""The colour mappings of the QA report, defined once (documented in ``docs/qa.md``).

* Normals (camera frame, unit, facing the camera): ``RGB = round(127.5 (1 - n))`` per channel, so a wall
  facing the camera (0, 0, -1) is (128, 128, 255) light blue, a floor seen from above (0, -1, 0) is
  (128, 255, 128) green, a surface facing right (+1, 0, 0) (a left wall) is (0, 128, 128) teal and one facing
  left (-1, 0, 0) is (255, 128, 128) salmon. No unit normal maps to black or to the invalid pattern.
* Scalars (depth in metres, angles in degrees): OpenCV's TURBO colour map over [vmin, vmax], clipped.
* Plane ids: a fixed palette (golden-ratio hues), the same colour for the same id in every image; id 0 (not
  planar) keeps the underlying colour image.
* Invalid pixels (depth 0, undefined normals): a grey checkerboard of 8-pixel squares (values 48 and 96).
"""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from cnmprep.errors import InputError, check_array

INVALID_GREYS = (48, 96)
CHECKER_PX = 8


def invalid_pattern(height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 grey checkerboard marking invalid pixels."""
    if height <= 0 or width <= 0:
        raise InputError(f"pattern size must be positive, got {width}x{height}")
    v, u = np.mgrid[0:height, 0:width]
    dark = ((u // CHECKER_PX + v // CHECKER_PX) % 2) == 0
    grey = np.where(dark, INVALID_GREYS[0], INVALID_GREYS[1]).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def _apply_invalid(rgb: np.ndarray, valid: np.ndarray) -> np.ndarray:
    out = rgb.copy()
    if not valid.all():
        pattern = invalid_pattern(*valid.shape)
        out[~valid] = pattern[~valid]
    return out


def normals_to_rgb(normals: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Colour image of a normal map.

    Args:
        normals: (H, W, 3) float unit normals in the camera frame (x right, y down, z forward), facing
            the camera; (0, 0, 0) = undefined.
        valid: (H, W) bool, or None to treat zero-length normals as invalid.
    Returns:
        (H, W, 3) uint8 RGB, ``round(127.5 (1 - n))``; invalid pixels get :func:`invalid_pattern`.
    """
    check_array("normals", normals, ndim=3, dtype_kind="f")
    if normals.shape[2] != 3:
        raise InputError(f"normals: expected shape (H, W, 3), got {normals.shape}")
    n = np.nan_to_num(np.asarray(normals, dtype=np.float64))
    if valid is None:
        valid = np.linalg.norm(n, axis=-1) > 0.5
    elif valid.shape != normals.shape[:2]:
        raise InputError(f"valid: expected shape {normals.shape[:2]}, got {valid.shape}")
    rgb = np.floor(127.5 * (1.0 - np.clip(n, -1.0, 1.0)) + 0.5).astype(np.uint8)
    return _apply_invalid(rgb, np.asarray(valid, dtype=bool))


def scalar_to_rgb(values: np.ndarray, vmin: float, vmax: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float values -> (H, W, 3) uint8 RGB with the TURBO map over [vmin, vmax] (clipped).

    ``valid`` (H, W) bool marks the pixels to colour (default: finite values); others get the checkerboard.
    """
    check_array("values", values, ndim=2, dtype_kind="fiu")
    if not vmax > vmin:
        raise InputError(f"colour range needs vmax > vmin, got [{vmin}, {vmax}]")
    v = np.asarray(values, dtype=np.float64)
    if valid is None:
        valid = np.isfinite(v)
    t = np.clip((np.nan_to_num(v) - vmin) / (vmax - vmin), 0.0, 1.0)
    index = np.floor(t * 255 + 0.5).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(index, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    return _apply_invalid(rgb, np.asarray(valid, dtype=bool))


def plane_palette(num_ids: int) -> np.ndarray:
    """(num_ids + 1, 3) uint8 RGB colours of plane ids 0..num_ids; row 0 (not planar) is black."""
    if num_ids < 0:
        raise InputError(f"num_ids must be >= 0, got {num_ids}")
    colours = np.zeros((num_ids + 1, 3), np.uint8)
    for pid in range(1, num_ids + 1):
        hue = (pid * 0.618033988749895) % 1.0
        r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 0.95)
        colours[pid] = np.floor(np.array([r, g, b]) * 255 + 0.5).astype(np.uint8)
    return colours


def overlay_planes(color: np.ndarray, labels: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """Colour image with each plane id blended in its palette colour and plane borders drawn in white.

    Args:
        color: (H, W, 3) uint8 RGB. labels: (H, W) int plane ids, 0 = not planar.
        alpha: weight of the plane colour in planar pixels.
    """
    check_array("color", color, ndim=3, dtype_kind="u")
    check_array("labels", labels, shape=color.shape[:2], dtype_kind="iu")
    if not 0 <= alpha <= 1:
        raise InputError(f"alpha must be in [0, 1], got {alpha}")
    lab = np.asarray(labels, dtype=np.int64)
    if lab.min(initial=0) < 0:
        raise InputError(f"plane ids must be >= 0, got {lab.min()}")
    palette = plane_palette(int(lab.max(initial=0)))
    planar = lab > 0
    out = color.astype(np.float32)
    out[planar] = (1 - alpha) * out[planar] + alpha * palette[lab[planar]].astype(np.float32)
    border = np.zeros_like(planar)
    border[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    border[1:, :] |= lab[1:, :] != lab[:-1, :]
    out[border] = 255
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def nice_range(values: np.ndarray, low_pct: float = 1.0, high_pct: float = 99.0,
               step: float = 0.5) -> tuple[float, float]:
    """A rounded [vmin, vmax] covering the given percentiles of the finite, positive values (e.g. depth)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v) & (v > 0)]
    if v.size == 0:
        return 0.0, step
    lo = np.floor(np.percentile(v, low_pct) / step) * step
    hi = np.ceil(np.percentile(v, high_pct) / step) * step
    return float(lo), float(max(hi, lo + step))
