"""The loader's per-view preprocessing: the model's image normalisation, the release's intrinsics scaling and the
nearest-neighbour resize of the ground-truth maps (depth, normals, CNM) that keeps them aligned with the images and
the intrinsics."""

from __future__ import annotations

import functools

import cv2
import numpy as np
import torch

from cnmnet import model as _model
from cnmprep.errors import InputError
from cnmprep.resize import source_coordinates

__all__ = ["denormalize_image", "IMAGENET_MEAN", "IMAGENET_STD", "nearest_indices", "normalize_image",
           "resize_nearest", "resize_normals", "scale_intrinsics_release"]


IMAGENET_MEAN = np.array(_model.IMAGENET_MEAN, dtype=np.float32)  # the model's normalisation, as numpy arrays
IMAGENET_STD = np.array(_model.IMAGENET_STD, dtype=np.float32)


def scale_intrinsics_release(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """The release's intrinsics scaling: ``fx, cx`` times ``sx = W'/W``, ``fy, cy`` times ``sy = H'/H``.

    Args:
        K: (3, 3) intrinsics at ``src_size``; sizes are (width, height) in pixels.
    Returns:
        (3, 3) float64 intrinsics (no half-pixel correction, unlike
        :func:`cnmprep.geometry.camera.scale_intrinsics`).
    """
    (sw, sh), (dw, dh) = src_size, dst_size
    if min(sw, sh, dw, dh) <= 0:
        raise InputError(f"image sizes must be positive, got src {src_size} and dst {dst_size}")
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, :] *= dw / sw
    out[1, :] *= dh / sh
    return out


def normalize_image(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32, /255 then ImageNet mean/std normalised."""
    img = rgb.astype(np.float32) / 255.0
    return np.ascontiguousarray(((img - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))


def denormalize_image(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """(3, H, W) normalised float -> (H, W, 3) uint8 RGB (for previews)."""
    arr = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    rgb = arr.transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def nearest_indices(src_size: tuple[int, int], dst_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the source pixel under each resized pixel centre, sizes (width, height): the pixel-centre
    convention of :func:`cnmprep.geometry.camera.scale_intrinsics` and the mapping of
    :func:`cnmprep.resize.resize_depth` ``"nearest"`` (the source coordinate of pixel ``u'`` is
    ``(u' + 0.5) W / W' - 0.5``, rounded to the pixel whose area contains it)."""
    (sw, sh), (dw, dh) = src_size, dst_size
    cols = np.clip(np.floor(source_coordinates(dw, sw) + 0.5), 0, sw - 1).astype(np.intp)
    rows = np.clip(np.floor(source_coordinates(dh, sh) + 0.5), 0, sh - 1).astype(np.intp)
    return rows, cols


def resize_nearest(values: np.ndarray, size: tuple[int, int], preprocessing: str = "exact") -> np.ndarray:
    """An (H, W) or (H, W, C) map (GT depth, normals, CNM) resized to ``size`` = (width, height) by nearest
    neighbour, without mixing values.

    ``"exact"``: :func:`nearest_indices` (the pixel-centre convention the intrinsics are scaled with, so the
    targets line up with the images and ``K``); ``"release"``: ``cv2.INTER_NEAREST`` (source index
    ``floor(u' W / W')``), as the public code resized its depth and normals, matching its ``sx``/``sy``
    intrinsics scaling. The input itself when it already has that size."""
    h, w = values.shape[:2]
    if (w, h) == tuple(size):
        return values
    if preprocessing == "release":
        return cv2.resize(values, size, interpolation=cv2.INTER_NEAREST)
    remappable = values.dtype in (np.uint8, np.uint16, np.int16, np.float32, np.float64)
    if remappable and (values.ndim == 2 or values.shape[2] <= 4):  # remap at integer coordinates: those pixels
        map_x, map_y = _nearest_maps((w, h), tuple(size))
        return cv2.remap(np.ascontiguousarray(values), map_x, map_y, cv2.INTER_NEAREST)
    rows, cols = nearest_indices((w, h), size)
    return np.take(np.take(values, rows, axis=0), cols, axis=1)


@functools.lru_cache(maxsize=16)
def _nearest_maps(src_size: tuple[int, int], dst_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """float32 (H', W') source columns and rows of :func:`nearest_indices` for ``cv2.remap``."""
    rows, cols = nearest_indices(src_size, dst_size)
    (dw, dh) = dst_size
    map_x = np.ascontiguousarray(np.broadcast_to(cols[None, :].astype(np.float32), (dh, dw)))
    map_y = np.ascontiguousarray(np.broadcast_to(rows[:, None].astype(np.float32), (dh, dw)))
    map_x.setflags(write=False)
    map_y.setflags(write=False)
    return map_x, map_y


def resize_normals(normals: np.ndarray, size: tuple[int, int], preprocessing: str
                    ) -> tuple[np.ndarray, np.ndarray]:
    resized = resize_nearest(normals, size, preprocessing)
    valid = np.linalg.norm(resized, axis=-1) > 0.5
    return np.ascontiguousarray(resized.transpose(2, 0, 1), dtype=np.float32), valid
