"""The predictions file of ``cnmnet infer`` (format ``cnmnet-predictions``, version 1): its layout and its one reader.

Layout, N windows in file order, maps at the network size::

    /                attrs: format, format_version, complete, checkpoint, windows, width, height,
                            preprocessing, refined (False when the checkpoint has no trained RefineNet),
                            depth_units "m"
    /depth           (N, H, W) float32  refined depth in metres (the DepthNet mean when not refined)
    /occlusion       (N, H, W) float32  occlusion probability P in [0, 1] (high = occluded); NaN if not refined
    /ref             (N,) int64         reference frame ids
    /scan            (N,) str           scan names
    /K               (N, 3, 3) float32  intrinsics of the network-size maps (pixel centres at integers)
    /cam_to_world    (N, 4, 4) float64  reference camera-to-world poses

The writer is ``cnmnet.infer.infer`` (temporary name, renamed when complete); readers are ``cnmnet
evaluate`` and the fusion of predicted depth (:mod:`cnmprep.fusion`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cnmprep.errors import DatasetError
from cnmprep.names import scan_name_problem

__all__ = ["PREDICTIONS_FORMAT", "PREDICTIONS_VERSION", "Predictions", "prediction_scans", "predictions_complete",
           "read_predictions"]

PREDICTIONS_FORMAT = "cnmnet-predictions"
PREDICTIONS_VERSION = 1


@dataclass(frozen=True)
class Predictions:
    """The arrays of a predictions file (see the module docstring for units and frames).

    Attributes:
        depth: (N, H, W) float32 metres.
        occlusion: (N, H, W) float32 probabilities in [0, 1], or None when the model was not refined (the
            file's map is all NaN).
        ref: (N,) int64 reference frame ids.
        scan: N scan names (checked: names, never paths).
        K: (N, 3, 3) float64 intrinsics of the maps.
        cam_to_world: (N, 4, 4) float64 reference poses.
        attrs: the file's attributes.
    """

    depth: np.ndarray
    occlusion: np.ndarray | None
    ref: np.ndarray
    scan: list[str]
    K: np.ndarray
    cam_to_world: np.ndarray
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ref)


def predictions_complete(path: str | Path) -> bool:
    """True when ``path`` is a readable predictions file whose writer finished (attribute ``complete``)."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == PREDICTIONS_FORMAT and bool(f.attrs.get("complete", False))
    except OSError:
        return False


def _decode(values: np.ndarray) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in values]


def _names(values: np.ndarray, path: Path) -> list[str]:
    names = _decode(values)
    for name in names:
        problem = scan_name_problem(name)
        if problem:
            raise DatasetError(path, f"/scan holds {name!r}: {problem}")
    return names


def read_predictions(path: str | Path) -> Predictions:
    """Read a complete predictions file; raises :class:`DatasetError` naming the file when it is missing, not
    a complete ``cnmnet-predictions`` file, lacks a dataset, or its datasets disagree in shape."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "prediction file not found")
    if not predictions_complete(path):
        raise DatasetError(path, f"not a complete {PREDICTIONS_FORMAT} file (written by `cnmnet infer`?)")
    try:
        with h5py.File(path, "r") as f:
            for name in ("depth", "occlusion", "ref", "scan", "K", "cam_to_world"):
                if name not in f:
                    raise DatasetError(path, f"dataset /{name} missing")
            depth = f["depth"][:].astype(np.float32)
            occlusion = f["occlusion"][:].astype(np.float32)
            ref = f["ref"][:].astype(np.int64)
            scan = _names(f["scan"][:], path)
            K = f["K"][:].astype(np.float64)
            cam_to_world = f["cam_to_world"][:].astype(np.float64)
            attrs = dict(f.attrs)
    except OSError as exc:
        raise DatasetError(path, f"cannot read HDF5: {exc}") from exc
    n = len(ref)
    if depth.ndim != 3 or depth.shape[0] != n or len(scan) != n:
        raise DatasetError(path, f"/depth {depth.shape}, /ref ({n},), /scan ({len(scan)},) disagree")
    if occlusion.shape != depth.shape:
        raise DatasetError(path, f"/occlusion has shape {occlusion.shape}, /depth {depth.shape}")
    if K.shape != (n, 3, 3) or cam_to_world.shape != (n, 4, 4):
        raise DatasetError(path, f"/K {K.shape} and /cam_to_world {cam_to_world.shape}: expected ({n}, 3, 3) "
                                 f"and ({n}, 4, 4)")
    return Predictions(depth=depth, occlusion=None if np.all(np.isnan(occlusion)) else occlusion, ref=ref,
                       scan=scan, K=K, cam_to_world=cam_to_world, attrs=attrs)


def prediction_scans(path: str | Path) -> list[str]:
    """Sorted scan names of a predictions file ([] when it cannot be read: :func:`read_predictions` says why)."""
    try:
        with h5py.File(path, "r") as f:
            return sorted(set(_decode(f["scan"][:]))) if "scan" in f else []
    except OSError:
        return []
