"""Checks of a shard file's structure on opening: root attributes, datasets (names, shapes, dtypes), the
plane table of a scan-scope shard. Each raises :class:`~cnmprep.errors.ShardError` naming what is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from cnmprep.errors import ShardError
from cnmprep.formats.color import COLOR_ENCODINGS, ENCODED_COLOR
from cnmprep.limits import MAX_IMAGE_SIDE
from cnmprep.names import scan_name_problem

__all__ = ["check_attributes", "check_datasets", "check_plane_table"]


def _plain(value):
    """A numpy scalar as the Python value (for messages)."""
    return value.item() if isinstance(value, np.generic) else value


def check_attributes(path: Path, a) -> None:
    """ShardError naming the attribute when a root attribute is missing, of the wrong kind or absurd."""
    for name in ("scan", "dataset", "source", "height", "width", "color_encoding", "depth_scale", "config",
                 "cnm_config"):
        if name not in a:
            raise ShardError(path, f"attribute {name!r} is missing")
    problem = scan_name_problem(a["scan"] if isinstance(a["scan"], str) else str(a["scan"]))
    if problem is not None:
        raise ShardError(path, f"attribute 'scan': {problem}")
    for name in ("height", "width"):
        value = a[name]
        if not isinstance(value, int | np.integer) or not 0 < int(value) <= MAX_IMAGE_SIDE:
            raise ShardError(path, f"attribute {name!r} is {_plain(value)!r}, expected an int in 1..{MAX_IMAGE_SIDE}")
    scale = a["depth_scale"]
    if not isinstance(scale, float | int | np.floating | np.integer) or not (np.isfinite(scale) and 0 < scale <= 1):
        raise ShardError(path, f"attribute 'depth_scale' is {_plain(scale)!r}, expected a finite number in (0, 1] "
                               "metres")
    if a["color_encoding"] not in COLOR_ENCODINGS:
        raise ShardError(path, f"attribute 'color_encoding' is {_plain(a['color_encoding'])!r}, expected one of "
                               f"{COLOR_ENCODINGS}")
    for name in ("config", "cnm_config"):
        try:
            value = json.loads(a[name]) if a[name] else None
        except (TypeError, ValueError) as exc:
            raise ShardError(path, f"attribute {name!r} is not valid JSON ({exc})") from None
        if value is not None and not isinstance(value, dict):
            raise ShardError(path, f"attribute {name!r} is not a JSON object")


def check_datasets(path: Path, f: h5py.File, h: int, w: int, color_encoding: str, with_cnm: bool) -> None:
    """ShardError naming the dataset when a required one is missing or has the wrong shape or dtype."""
    if "frame_id" not in f:
        raise ShardError(path, "dataset /frame_id is missing")
    n = f["frame_id"].shape[0] if f["frame_id"].ndim == 1 else -1
    expect: dict[str, tuple[tuple, str]] = {
        "frame_id": ((n,), "iu"), "timestamp": ((n,), "f"), "K": ((n, 3, 3), "f"), "cam_to_world": ((n, 4, 4), "f"),
        "pose_valid": ((n,), "b"), "depth": ((n, h, w), "u"),
        "color": (((n,), "O") if color_encoding in ENCODED_COLOR else ((n, h, w, 3), "u")),
    }
    if with_cnm:  # the per-pixel layout of the CNM arrays is the storage's business: only (N, H, W) is checked
        expect |= {"normal": ((n, h, w), ""), "plane": ((n, h, w), "iu"), "plane_params": ((n,), "O")}
        if "cnm" in f:
            expect["cnm"] = ((n, h, w), "")
        else:  # version 2 derives the CNM from the planes' normals
            expect["plane_normals"] = ((n,), "O")
    for name, (shape, kinds) in expect.items():
        if name not in f:
            raise ShardError(path, f"dataset /{name} is missing")
        ds = f[name]
        if not isinstance(ds, h5py.Dataset):
            raise ShardError(path, f"/{name} is not a dataset")
        prefix_only = name in ("normal", "cnm")
        if (ds.shape[:len(shape)] != shape) if prefix_only else (ds.shape != shape):
            want = (*shape, "...") if prefix_only else shape
            raise ShardError(path, f"dataset /{name} has shape {ds.shape}, expected {want}")
        if kinds and ds.dtype.kind not in kinds:
            raise ShardError(path, f"dataset /{name} has dtype {ds.dtype}, expected kind {kinds!r}")
    if "stats" in f:
        for k in f["stats"]:
            if f["stats"][k].shape != (n,):
                raise ShardError(path, f"dataset /stats/{k} has shape {f['stats'][k].shape}, expected ({n},)")


def check_plane_table(path: Path, f: h5py.File) -> None:
    """ShardError naming the dataset when a scan-scope shard's plane table is missing or malformed."""
    for name in ("planes", "plane_area", "plane_frames"):
        if name not in f or not isinstance(f[name], h5py.Dataset):
            raise ShardError(path, f"dataset /{name} is missing (plane_scope 'scan')")
    num = f["planes"].shape[0] if f["planes"].ndim == 2 else -1
    if f["planes"].shape != (num, 4) or f["planes"].dtype.kind != "f":
        raise ShardError(path, f"dataset /planes has shape {f['planes'].shape} dtype {f['planes'].dtype}, "
                               "expected (P, 4) float")
    for name in ("plane_area", "plane_frames"):
        if f[name].shape != (num,):
            raise ShardError(path, f"dataset /{name} has shape {f[name].shape}, expected ({num},)")

