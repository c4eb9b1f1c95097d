"""Surface normals from a depth map: masked least-squares plane fits over image windows, in torch.

One implementation serves the ground truth (no gradients, adaptive window) and the training loss (with
gradients, fixed window); :func:`normals_from_depth` dispatches on one frozen :class:`NormalConfig`.
Window sums are never taken from an unfolded copy of the neighbourhoods. The package, by concept:

* :mod:`~cnmprep.geometry.normals.config`: :class:`NormalConfig` and the window sizes;
* :mod:`~cnmprep.geometry.normals.inverse_depth`: the default fit, a regression of ``1/z`` on the pixel
  offsets (maximum likelihood under the noise model of :mod:`cnmprep.geometry.noise`), fixed windows, by
  separable window sums (OpenCV on CPU without gradients, shifted torch slices otherwise);
* :mod:`~cnmprep.geometry.normals.adaptive`: the per-pixel window choice for sensor depth, over the window
  sums and fits of :mod:`~cnmprep.geometry.normals.window_fits` (integral images, cell windows, numpy views
  of CPU tensors);
* :mod:`~cnmprep.geometry.normals.camera_space`: the camera-space fits ``release``, ``ray`` and ``pca``
  from float64 integral images of the point moments;
* :mod:`~cnmprep.geometry.normals.gate`: the depth-edge gate;
* :mod:`~cnmprep.geometry.normals.reference`: the release's unfold formulation (benchmark baseline);
* :mod:`~cnmprep.geometry.normals.primitives`: input checks, rays, 3x3 algebra shared by the above.

Normals are oriented to face the camera (``n . X < 0`` for the pixel's own point).

Conventions (:mod:`cnmprep.geometry.camera`): camera x right, y down, z forward; pixel centres at integer
coordinates; depth in metres with 0 = invalid; undefined normals are (0, 0, 0) with ``valid = False``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cnmprep.errors import InputError
from cnmprep.geometry.noise import KINECT_SIGMA0
from cnmprep.geometry.normals.adaptive import adaptive_normals
from cnmprep.geometry.normals.camera_space import _fixed_normals
from cnmprep.geometry.normals.config import ADAPTIVE_WINDOWS, FIT_MODES, NormalConfig
from cnmprep.geometry.normals.inverse_depth import _inverse_depth_normals
from cnmprep.geometry.normals.primitives import _check_inputs
from cnmprep.geometry.normals.reference import normals_unfold_reference

__all__ = ["ADAPTIVE_WINDOWS", "FIT_MODES", "KINECT_SIGMA0", "NormalConfig", "estimate_normals",
           "normals_from_depth", "normals_unfold_reference", "resolve_device"]


def _config(config: NormalConfig | None, window: int | None, options: dict[str, Any]) -> NormalConfig:
    if config is not None and not isinstance(config, NormalConfig):
        raise InputError(f"config: expected a NormalConfig, got {type(config).__name__}")
    unknown = sorted(set(options) - {f.name for f in dataclasses.fields(NormalConfig)})
    if unknown:
        raise InputError(f"unknown normal option(s) {unknown}; expected fields of NormalConfig")
    if window is not None:
        options = {**options, "window": window}
    base = config if config is not None else NormalConfig()
    return dataclasses.replace(base, **options) if options else base


def normals_from_depth(depth: Tensor, K: Tensor, window: int | None = None, *, config: NormalConfig | None = None,
                       **options: Any) -> tuple[Tensor, Tensor]:
    """Unit surface normals of a depth map by least-squares plane fits over windows.

    Args:
        depth: (B, H, W) or (H, W) floating-point depth in metres (z along the optical axis); values
            outside (``min_depth``, ``max_depth``) or non-finite are invalid and ignored.
        K: (B, 3, 3) or (3, 3) intrinsics in pixels (pixel centres at integer coordinates).
        window: odd window size in pixels of the fixed-window fit (default: the config's, 9).
        config: the settings (default ``NormalConfig()``); ``options`` override its fields by name
            (``adaptive=True``, ``fit="release"``, ``edge_threshold=0.01``, ...), see :class:`NormalConfig`.

    Returns:
        normals: (B, 3, H, W) (or (3, H, W)) unit normals in the camera frame facing the camera
            (``n . X < 0``), dtype of ``depth`` (float32 for float32 input); (0, 0, 0) where undefined.
        valid: (B, H, W) (or (H, W)) bool: the pixel's depth is valid and its fit well defined.

    Differentiable with respect to ``depth`` where valid (fixed window). Runs on the device of ``depth``
    (CPU or CUDA). The inverse-depth fit computes in the dtype of ``depth``; the camera-space fits
    accumulate in float64; the adaptive estimator forms its window sums in float64.
    """
    cfg = _config(config, window, options)
    depth, K, batched = _check_inputs(depth, K, cfg.window)
    if cfg.adaptive:
        with torch.no_grad():
            normals, valid = adaptive_normals(depth, K, cfg)
    elif cfg.fit == "inverse_depth":
        normals, valid = _inverse_depth_normals(depth, K, cfg.window, cfg.min_depth, cfg.max_depth,
                                                cfg.edge_threshold, cfg.noise_sigma0, cfg.min_points)
    else:
        normals, valid = _fixed_normals(depth, K, cfg.window, cfg.min_depth, cfg.max_depth, cfg.edge_threshold,
                                        cfg.noise_sigma0, cfg.fit, cfg.min_points)
    normals = normals.to(depth.dtype)
    if not batched:
        return normals[0], valid[0]
    return normals, valid


DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str) -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; ``"cpu"``; ``"cuda"`` (InputError without CUDA)."""
    if device not in DEVICES:
        raise InputError(f"device: expected one of {DEVICES}, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("device: 'cuda' requested but torch sees no CUDA device (use 'auto' or 'cpu')")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def estimate_normals(depth: np.ndarray, K: np.ndarray, *, device: str | torch.device = "cpu",
                     **options: Any) -> tuple[np.ndarray, np.ndarray]:
    """numpy convenience for the data pipeline: :func:`normals_from_depth` without gradients.

    Args:
        depth: (H, W) float depth in metres, 0 = invalid.
        K: (3, 3) intrinsics in pixels.
        device: where to compute: ``"cpu"``, ``"cuda"``, ``"auto"`` or a torch.device.
        options: as :func:`normals_from_depth` (``window=9``, ``adaptive=True``, ``config=...``).
    Returns:
        normals (H, W, 3) float32 unit, camera frame, facing the camera, 0 where undefined; valid (H, W) bool.
    """
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise InputError(f"depth: expected an (H, W) numpy array, got {getattr(depth, 'shape', type(depth).__name__)}")
    if depth.dtype.kind != "f":
        raise InputError(f"depth: expected a floating-point array in metres, got dtype {depth.dtype}")
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise InputError(f"K: expected shape (3, 3), got {K.shape}")
    target = device if isinstance(device, torch.device) else resolve_device(device)
    with torch.no_grad():
        normals, valid = normals_from_depth(
            torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)).to(target),
            torch.from_numpy(K.astype(np.float64)).to(target), **options)
    return normals.permute(1, 2, 0).contiguous().cpu().numpy().astype(np.float32), valid.cpu().numpy()
