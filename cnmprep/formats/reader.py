"""Reading a shard: :class:`Shard` (metadata at opening, frames lazily), :func:`open_shard`, and the checks of
its per-frame metadata (:func:`shard_value_problems`)."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from cnmprep.datasets.imageio import decode_color
from cnmprep.errors import InputError, ShardError
from cnmprep.formats.chunks import StoredChunk
from cnmprep.formats.color import ENCODED_COLOR
from cnmprep.formats.schema import (
    CNM_FIELDS,
    FIELDS,
    FORMAT_NAME,
    MAX_TRANSLATION,
    PLANE_SCOPES,
    READABLE_VERSIONS,
    cnm_from_planes,
    depth_to_metres,
    intrinsics_usable,
    pose_problems,
    shard_translation_bound,
)
from cnmprep.formats.structure import check_attributes, check_datasets, check_plane_table
from cnmprep.geometry.octahedral import decode_normals

__all__ = ["Shard", "open_shard", "shard_value_problems"]


class Shard:
    """Read access to one shard. Metadata is read at construction; frame data lazily.

    The HDF5 file is opened on first frame access and re-opened after a fork or in a spawned process,
    so one ``Shard`` can be handed to PyTorch DataLoader workers (it pickles without its file handle).

    Attributes:
        path, scan, dataset, source, height, width, color_encoding.
        plane_scope: ``"frame"`` or ``"scan"``. planes: (P, 4) float64 world rows ``n . X + d = 0`` of the scan's
            planes (plane id i + 1 is row i), plane_area: (P,) float64 m^2, plane_frames: P arrays of frame ids
            (all None in frame scope).
        frame_ids: (N,) int64. timestamps: (N,) float64 seconds.
        K: (N, 3, 3) float64. cam_to_world: (N, 4, 4) float64 (NaN rows when invalid). pose_valid: (N,) bool.
        config: dict of the settings that produced the shard. cnm_config: dict, or None without CNM.
        stats: dict name -> (N,) float64.
    """

    def __init__(self, path: str | Path, check_values: bool = True) -> None:
        self.path = Path(path)
        self._h5: h5py.File | None = None
        self._pid: int | None = None
        if not self.path.is_file():
            raise ShardError(self.path, "shard file not found")
        try:
            with h5py.File(self.path, "r") as f:
                a = f.attrs
                if a.get("format") != FORMAT_NAME:
                    raise ShardError(self.path, f"not a {FORMAT_NAME} file (format={a.get('format')!r})")
                version = int(a.get("format_version", -1))
                if version not in READABLE_VERSIONS:
                    raise ShardError(self.path, f"format_version {version}, this cnmprep reads {READABLE_VERSIONS}")
                self.format_version = version
                if not bool(a.get("complete", False)):
                    raise ShardError(self.path, "shard is incomplete (its writer did not finish)")
                check_attributes(self.path, a)
                self.scan = str(a["scan"])
                self.dataset = str(a["dataset"])
                self.source = str(a["source"])
                self.height, self.width = int(a["height"]), int(a["width"])
                self.color_encoding = str(a["color_encoding"])
                self.depth_scale = float(a["depth_scale"])
                self.config = json.loads(a["config"])
                self.cnm_config = json.loads(a["cnm_config"]) if a["cnm_config"] else None
                check_datasets(self.path, f, self.height, self.width, self.color_encoding,
                                self.cnm_config is not None)
                self.frame_ids = f["frame_id"][:]
                self.timestamps = f["timestamp"][:]
                self.K = f["K"][:]
                self.cam_to_world = f["cam_to_world"][:]
                self.pose_valid = f["pose_valid"][:]
                self.stats = {k: f["stats"][k][:] for k in f["stats"]} if "stats" in f else {}
                self.normal_bits = int(f["normal"].attrs.get("bits", 0)) if "normal" in f else 0
                self.plane_scope = str(a.get("plane_scope", "frame"))
                if self.plane_scope not in PLANE_SCOPES:
                    raise ShardError(self.path, f"attribute 'plane_scope' is {self.plane_scope!r}, expected one of "
                                                f"{PLANE_SCOPES}")
                self.planes = self.plane_area = self.plane_frames = None
                if self.plane_scope == "scan":
                    check_plane_table(self.path, f)
                    self.planes = f["planes"][:]
                    self.plane_area = f["plane_area"][:]
                    self.plane_frames = [np.asarray(x, dtype=np.int64) for x in f["plane_frames"][:]]
        except ShardError:
            raise
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise ShardError(self.path, f"cannot read shard: {str(exc).splitlines()[0]}") from exc
        self.has_cnm = self.cnm_config is not None
        self._index = {int(fid): i for i, fid in enumerate(self.frame_ids)}
        if check_values:
            problems = shard_value_problems(self, shard_translation_bound(self.config))
            if problems:
                raise ShardError(self.path, problems[0] + (f" (and {len(problems) - 1} more problems; see "
                                                           "`cnmprep verify`)" if len(problems) > 1 else ""))

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _file(self) -> h5py.File:
        if self._h5 is None or self._pid != os.getpid():
            self._h5 = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._h5

    def index_of(self, frame_id: int) -> int:
        """Position of a source frame id; raises KeyError if the shard does not hold it."""
        return self._index[int(frame_id)]

    def color_jpeg(self, i: int) -> bytes:
        """The stored JPEG bytes of frame ``i`` (colour encoding "jpeg" only)."""
        if self.color_encoding != "jpeg":
            raise ShardError(self.path, "colour is stored raw, not as JPEG")
        return self._file()["color"][i].tobytes()

    def color_bytes(self, i: int) -> bytes:
        """The stored encoded colour bytes of frame ``i`` (JPEG or PNG: colour encodings "jpeg" and "png")."""
        if self.color_encoding not in ENCODED_COLOR:
            raise ShardError(self.path, "colour is stored raw, not as encoded bytes")
        return self._file()["color"][i].tobytes()

    def depth_chunk(self, i: int) -> StoredChunk | None:
        """Frame ``i``'s depth as stored: the compressed chunk and its values (uint16, metres / depth_scale), for a
        writer that stores them as they are (:class:`~cnmprep.formats.record.ShardFrame` ``stored_depth``); None
        when this shard stores depth in a layout whose chunks are not one frame's (:meth:`StoredChunk.reusable`):
        then read the depth with :meth:`read`."""
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < len(self):
            raise InputError(f"{self.path}: frame position must be an int in [0, {len(self)}), got {i!r}")
        try:
            dataset = self._file()["depth"]
            if not StoredChunk.reusable(dataset):
                return None
            return StoredChunk.read(dataset, int(i))
        except (OSError, KeyError, ValueError, TypeError, InputError) as exc:
            raise ShardError(self.path, f"frame {i}: cannot read the depth chunk: {str(exc).splitlines()[0]}") from exc

    def read(self, i: int, fields: Sequence[str] | None = None) -> dict[str, Any]:
        """Frame ``i`` (position, not frame id) as a dict.

        Keys: ``frame_id`` int, ``color`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32 metres (0 = invalid),
        ``K`` (3, 3) float64, ``pose`` (4, 4) float64 camera-to-world (all NaN if invalid), ``pose_valid``,
        ``timestamp``; with CNM also ``normal`` and ``cnm`` (H, W, 3) float32, ``plane`` (H, W) int32,
        ``plane_params`` (P, 4) float32 and ``stats`` dict. ``fields`` restricts the array fields read.
        """
        n = len(self)
        if isinstance(i, bool) or not isinstance(i, int | np.integer):
            raise InputError(f"{self.path}: frame position must be an int, got {type(i).__name__}")
        if not -n <= i < n:
            raise IndexError(f"{self.path}: frame position {i} out of range for {n} frames")
        i = int(i) % n
        if fields is not None:
            if isinstance(fields, str):
                raise InputError(f"fields: expected a list of field names, got the string {fields!r}")
            unknown = [name for name in fields if name not in FIELDS]
            if unknown:
                raise InputError(f"{self.path}: unknown field(s) {unknown}; expected some of {list(FIELDS)}")
        try:
            return self._read(i, fields)
        except (ShardError, InputError):
            raise
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise ShardError(self.path, f"frame {i}: cannot read: {str(exc).splitlines()[0]}") from exc

    def _read(self, i: int, fields: Sequence[str] | None) -> dict[str, Any]:
        f = self._file()
        out: dict[str, Any] = {
            "frame_id": int(self.frame_ids[i]),
            "K": self.K[i].copy(),
            "pose": self.cam_to_world[i].copy(),
            "pose_valid": bool(self.pose_valid[i]),
            "timestamp": float(self.timestamps[i]),
        }
        wanted = set(fields) if fields is not None else {"color", "depth", *(CNM_FIELDS if self.has_cnm else ())}
        if "plane_params" in wanted:
            wanted.add("plane")
        if "color" in wanted:
            if self.color_encoding in ENCODED_COLOR:
                out["color"] = decode_color(f["color"][i], f"{self.path}[{i}]")
            else:
                out["color"] = f["color"][i]
        if "depth" in wanted:
            out["depth"] = depth_to_metres(f["depth"][i], self.depth_scale)
        if self.has_cnm:
            if self.format_version == 1:
                if "normal" in wanted:
                    out["normal"] = f["normal"][i].astype(np.float32)
                if "cnm" in wanted:
                    out["cnm"] = f["cnm"][i].astype(np.float32)
                if "plane" in wanted:
                    out["plane"] = f["plane"][i]
                    out["plane_params"] = f["plane_params"][i].reshape(-1, 4)
            else:
                if wanted & {"normal", "cnm"}:
                    normal = decode_normals(f["normal"][i], self.normal_bits)
                    if "normal" in wanted:
                        out["normal"] = normal
                labels = f["plane"][i] if wanted & {"plane", "cnm"} else np.zeros((0, 0), np.uint8)
                if "cnm" in wanted:
                    out["cnm"] = cnm_from_planes(normal, labels, f["plane_normals"][i].reshape(-1, 3))
                if "plane" in wanted:
                    out["plane"] = labels.astype(np.int32)
                    out["plane_params"] = f["plane_params"][i].reshape(-1, 4)
            out["stats"] = {k: float(v[i]) for k, v in self.stats.items()}
        elif wanted & set(CNM_FIELDS):
            raise ShardError(self.path, "shard has no CNM fields (run `cnmprep build-cnm` on it)")
        return out

    def __getitem__(self, i: int | slice) -> dict[str, Any] | list[dict[str, Any]]:
        """``shard[i]``: :meth:`read` of position ``i``; ``shard[a:b:c]``: the list of those frames."""
        if isinstance(i, slice):
            return [self.read(j) for j in range(*i.indices(len(self)))]
        return self.read(i)

    def __iter__(self):
        for i in range(len(self)):
            yield self.read(i)

    def close(self) -> None:
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5 = None

    def __enter__(self) -> Shard:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_h5"] = None
        state["_pid"] = None
        return state

    def __repr__(self) -> str:
        return f"Shard({str(self.path)!r}, scan={self.scan!r}, frames={len(self)}, cnm={self.has_cnm})"


def open_shard(path: str | Path, check_values: bool = True) -> Shard:
    """Open a shard for reading (see :class:`Shard`). Raises :class:`ShardError` if it is not a complete shard,
    lacks a dataset, has one of the wrong shape or dtype, or (``check_values``) has impossible intrinsics or
    poses (:func:`shard_value_problems`)."""
    return Shard(path, check_values=check_values)


def shard_value_problems(shard: Shard, max_translation: float = MAX_TRANSLATION) -> list[str]:
    """Problems of an open shard's per-frame metadata ([] if none): intrinsics that are not finite, have a
    focal length <= 0 or a principal point outside the image; poses flagged valid that are not finite, not
    rigid or farther than ``max_translation`` metres from the origin; duplicate frame ids. (A finite pose
    flagged invalid is what a convert with a pose filter writes; :func:`~cnmprep.formats.verify.verify_shard`
    reports ``pose_valid`` disagreeing with the poses.)"""
    problems = []
    K, T, valid, n = shard.K, shard.cam_to_world, shard.pose_valid, len(shard)
    good_K = intrinsics_usable(K, shard.width, shard.height)
    if not good_K.all():
        i = int(np.flatnonzero(~good_K)[0])
        fx, fy, cx, cy = K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2]
        problems.append(f"dataset /K: {int((~good_K).sum())} of {n} frames have impossible intrinsics, e.g. frame "
                        f"{i}: fx {fx:g}, fy {fy:g}, cx {cx:g}, cy {cy:g} for {shard.width}x{shard.height}")
    why_not = pose_problems(T, max_translation)
    bad = valid.astype(bool) & (why_not != "")
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        problems.append(f"dataset /cam_to_world: {int(bad.sum())} poses flagged valid are unusable, e.g. frame {i}: "
                        f"{why_not[i]}")
    if len(np.unique(shard.frame_ids)) != n:
        problems.append("dataset /frame_id: frame ids are not unique")
    if n and int(np.min(shard.frame_ids)) < 0:
        problems.append(f"dataset /frame_id: frame ids are indices >= 0, got {int(np.min(shard.frame_ids))}")
    return problems

