"""Frame preparation, the first stage of the segmenters: input checks, back-projection, the per-pixel noise
threshold, and the grids the later stages work on (subsampled frames, the labelling grid and its fit sample).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.config import REFERENCE_PIXELS, PlaneConfig

LABEL_PIXELS = 19200  # labelling runs on a sub-grid of about this many pixels (every 4th pixel at 640x480);
# full-resolution pixels are decided at region boundaries, and the curvature test samples a plane's inliers on
# a grid twice as dense as the labels (see label_step); plane fits, merging and residuals use every pixel of it


@dataclass
class Frame:
    """Prepared inputs shared by the methods (internal).

    ``xyz`` (3, H, W) float32 camera-frame point coordinates in metres (planar layout, so per-pixel
    arithmetic is elementwise); ``nrm`` (3, H, W) float32 normals (0 where not usable); ``usable`` (H, W)
    bool (valid depth and defined normal); ``depth_valid`` (H, W) bool; ``thresh`` (H, W) float32 inlier
    distance in metres (0 where depth is invalid); ``area_scale`` = H*W / (640*480).
    """

    xyz: np.ndarray
    nrm: np.ndarray
    usable: np.ndarray
    depth_valid: np.ndarray
    thresh: np.ndarray
    area_scale: float
    _subsampled: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.usable.shape

    @property
    def length_scale(self) -> float:
        return float(np.sqrt(self.area_scale))

    def subsampled(self, step: int) -> Frame:
        """The frame on every ``step``-th pixel in both directions (contiguous copies, made once per step
        and shared: treat as read-only; sizes in pixels that derive from ``area_scale`` scale with it)."""
        if step not in self._subsampled:
            usable = np.ascontiguousarray(self.usable[::step, ::step])
            self._subsampled[step] = Frame(xyz=np.ascontiguousarray(self.xyz[:, ::step, ::step]),
                                           nrm=np.ascontiguousarray(self.nrm[:, ::step, ::step]), usable=usable,
                                           depth_valid=np.ascontiguousarray(self.depth_valid[::step, ::step]),
                                           thresh=np.ascontiguousarray(self.thresh[::step, ::step]),
                                           area_scale=usable.size / REFERENCE_PIXELS)
        return self._subsampled[step]

    def grid(self, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every ``step``-th pixel in both directions: points (N, 3), normals (N, 3), thresholds (N,) and
        usable (N,), N = ceil(H / step) * ceil(W / step), row-major (copies: free to modify)."""
        points = np.stack([c[::step, ::step].ravel() for c in self.xyz], axis=1)
        normals = np.stack([c[::step, ::step].ravel() for c in self.nrm], axis=1)
        return (points, normals, self.thresh[::step, ::step].ravel().copy(),
                self.usable[::step, ::step].ravel().copy())


def check_inputs(depth: np.ndarray, K: np.ndarray, normals: np.ndarray, valid: np.ndarray) -> None:
    """Raise :class:`InputError` unless the inputs of ``segment_planes`` have the documented shapes."""
    check_array("depth", depth, ndim=2, dtype_kind="fiu")
    h, w = depth.shape
    if h < 2 or w < 2:
        raise InputError(f"depth: expected an image of at least 2x2 pixels, got shape {depth.shape}")
    check_array("K", K, shape=(3, 3), dtype_kind="fiu")
    k = np.asarray(K, dtype=np.float64)
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputError(f"K: expected finite intrinsics with positive focal lengths, got {k.tolist()}")
    check_array("normals", normals, shape=(h, w, 3), dtype_kind="f")
    check_array("valid", valid, shape=(h, w), dtype_kind="b")


def prepare_frame(depth: np.ndarray, K: np.ndarray, normals: np.ndarray, valid: np.ndarray,
                  config: PlaneConfig) -> Frame:
    """Back-project the depth and compute the per-pixel noise threshold (inputs already checked)."""
    h, w = depth.shape
    z = np.asarray(depth, dtype=np.float32)
    depth_valid = np.isfinite(z) & (z > 0)
    z = np.where(depth_valid, z, np.float32(0))
    k = np.asarray(K, dtype=np.float64)
    u = ((np.arange(w, dtype=np.float64) - k[0, 2]) / k[0, 0]).astype(np.float32)
    v = ((np.arange(h, dtype=np.float64) - k[1, 2]) / k[1, 1]).astype(np.float32)
    xyz = np.empty((3, h, w), dtype=np.float32)
    np.multiply(z, u[None, :], out=xyz[0])
    np.multiply(z, v[:, None], out=xyz[1])
    xyz[2] = z
    nrm = np.empty((3, h, w), dtype=np.float32)
    cv2.split(np.ascontiguousarray(normals, dtype=np.float32), list(nrm))  # (H, W, 3) -> planar, fast
    usable = depth_valid & np.asarray(valid, dtype=bool)
    usable &= np.isfinite(nrm[0] + nrm[1] + nrm[2])  # NaN or inf in any channel
    unusable = ~usable
    for channel in nrm:
        np.copyto(channel, 0, where=unusable)
    thresh = np.float32(config.inlier_sigmas) * depth_sigma(z, config.noise_coeff)  # float32: a Python float is weak
    thresh += np.float32(config.inlier_floor_m)
    thresh[~depth_valid] = 0
    return Frame(xyz=xyz, nrm=nrm, usable=usable, depth_valid=depth_valid, thresh=thresh,
                 area_scale=h * w / REFERENCE_PIXELS)


def label_step(frame: Frame) -> tuple[int, int]:
    """``(labelling step, curvature-sample step)`` in full-resolution pixels for this frame: the largest
    step keeping at least :data:`LABEL_PIXELS` labelling pixels (4 at 640x480, 2 at 320x240, 1 at
    160x120), and half of it (at least 1)."""
    step = max(1, int(np.sqrt(frame.usable.size / LABEL_PIXELS)))
    return step, max(1, step // 2)


@dataclass
class FitSample:
    """Every pixel of the labelling grid (internal): points (3, N) float64 and weights (N,) float64
    (1 / sigma_eff^2, sigma_eff = threshold / inlier_sigmas)."""

    points: np.ndarray
    weights: np.ndarray

    @classmethod
    def of(cls, frame: Frame, config: PlaneConfig) -> FitSample:
        sigma_eff = np.maximum(frame.thresh.astype(np.float64).ravel() / config.inlier_sigmas, 1e-6)
        return cls(points=frame.xyz.reshape(3, -1).astype(np.float64), weights=1.0 / sigma_eff ** 2)
