"""The shard format: one self-describing HDF5 file per scan, and the manifest of a shard folder.

This module is the only place that knows the layout; ``docs/format.md`` documents it for users of other
tools. Summary (format ``cnmprep-shard``, version 3; versions 1 and 2 are still read)::

    /                      attrs: format, format_version, scan, dataset, source, height, width,
                                  num_frames, color_encoding, depth_scale, depth_units, pose_convention,
                                  config (JSON of the settings that produced it), cnm_config (JSON, or ""),
                                  complete (True once the last frame is written), created_by,
                                  plane_scope ("frame" or "scan"; version 3)
    /frame_id              (N,) int64       frame index in the source sequence
    /timestamp             (N,) float64     seconds, NaN if unknown
    /K                     (N, 3, 3) float64 intrinsics at (width, height), pixel centres at integers
    /cam_to_world          (N, 4, 4) float64 camera-to-world, all NaN when invalid
    /pose_valid            (N,) bool
    /color                 (N,) vlen uint8  JPEG bytes (color_encoding "jpeg"), PNG bytes ("png", lossless)
                           or (N, H, W, 3) uint8 RGB (color_encoding "raw", lossless)
    /depth                 (N, H, W) uint16 depth / depth_scale (metres = value * depth_scale), 0 = invalid
    /normal                (N, H, W, 2) uint16 octahedral codes of the local unit normals (camera frame,
                           facing the camera), attrs encoding="octahedral", bits; (0, 0) = undefined
    /plane                 (N, H, W) uint8 plane instance id per pixel, 0 = not planar (uint16 in scan scope:
                           ids index /planes, the same physical plane has the same id in every frame)
    /plane_params          (N,) vlen float32, P*4 values (n_x, n_y, n_z, d) per plane id 1..P, n . X = d
    /plane_normals         (N,) vlen float32, P*3 values: the CNM normal of each plane id 1..P
                           ((0, 0, 0): the plane's pixels keep their local normals)
    /stats/<name>          (N,) float64 per-frame statistics (planar_coverage, num_planes, ...)
    /planes                (P, 4) float64 scan scope only: the scan's planes in the world frame, rows
                           (n_x, n_y, n_z, d) with n . X + d = 0, n unit; row i is plane id i + 1 (NaN rows:
                           per-frame planes of frames without a valid pose)
    /plane_area            (P,) float64 square metres of each plane the scan saw (NaN for per-frame rows)
    /plane_frames          (P,) vlen int64 ascending frame ids each plane is seen in

The CNM is not stored: :meth:`Shard.read` derives it (a plane's normal on its pixels, the local normal
elsewhere). Version 1 stored /normal and /cnm as (N, H, W, 3) float16 and /plane as int32; version 2 had
no plane table (plane ids were per frame).

Image arrays: one frame per chunk, gzip level 1 + shuffle (built into every HDF5 build); the small per-frame
arrays (frame_id, timestamp, K, cam_to_world, pose_valid) are contiguous and written when the shard is
committed. Files are written to a temporary name in the same folder (``.<name>.<host>.<pid>.tmp``),
fsync'ed, then renamed, so a final name always holds a complete shard.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, cast

import h5py
import numpy as np

from cnmprep import __version__
from cnmprep.datasets.imageio import (
    decode_color,
    decode_jpeg,
    encode_jpeg,
    encode_png,
    jpeg_size,
    png_size,
)
from cnmprep.errors import InputError, ShardError, check_array
from cnmprep.files import (
    atomic_replace,
    atomic_write_text,
    ensure_free_space,
    file_sha256,
    temporary_path,
)
from cnmprep.geometry.octahedral import decode_normals, encode_normals
from cnmprep.limits import MAX_IMAGE_SIDE
from cnmprep.names import check_scan_name, path_under, scan_name_problem

FORMAT_NAME = "cnmprep-shard"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
PLANE_SCOPES = ("frame", "scan")
NORMAL_BITS = 10  # octahedral bits per component of stored normals: max error 0.25 deg (mean 0.09)
MANIFEST_NAME = "manifest.json"
DEPTH_SCALE = 0.001  # metres per stored unit: lossless for millimetre sensors (all supported datasets)
CNM_FIELDS = ("normal", "plane", "cnm")
FIELDS = ("color", "depth", "normal", "cnm", "plane", "plane_params")
"""Names :meth:`Shard.read` accepts in ``fields`` (``plane`` also returns ``plane_params``)."""
MAX_TRANSLATION = 1000.0
"""Largest distance (metres) from the world origin of a pose flagged valid in a shard (the convert default)."""
POSE_CONVENTION = "cam_to_world 4x4; camera frame x right, y down, z forward (OpenCV); NaN = invalid"
# gzip level 1: about 12 % larger than level 4 on real depth, a quarter faster to write
_COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
COLOR_ENCODINGS = ("jpeg", "png", "raw")
#: ``color_encoding="auto"`` of a writer: the first frame decides. Frames whose source colour is JPEG are
#: stored as JPEG (the source's bytes untouched when they come as ``color_jpeg``); frames of a lossless source
#: (PNG, raw) are stored losslessly with this encoding (chosen by measurement: README, "Colour storage").
LOSSLESS_DEFAULT = "png"
WRITER_ENCODINGS = (*COLOR_ENCODINGS, "auto")
ENCODED_COLOR = ("jpeg", "png")  # stored as one vlen uint8 blob per frame
# octahedral codes: shuffle + gzip level 6, measured on real 7-Scenes normals at 10 bits (KiB per 640x480
# frame): 203 at level 1, 176 at level 6 (+9 ms a frame to write), 170 at level 9; the scale-offset filter
# that suited 12 bits packs 10-bit codes worse (244)
_NORMAL_COMPRESSION = {"compression": "gzip", "compression_opts": 6, "shuffle": True}
# plane ids (piecewise constant): gzip level 6 finds the long runs level 1 misses; real 7-Scenes scan-scope ids
# (uint16) measured 26.5 KiB a 640x480 frame at level 1, 16.1 at level 6
_PLANE_COMPRESSION = {"compression": "gzip", "compression_opts": 6, "shuffle": True}
class ShardWriter:
    """Writes one shard, frame by frame, under a temporary name; :meth:`commit` makes it final.

    Use as a context manager: leaving the block normally commits, an exception removes the temporary
    file, so nothing partial ever carries the final name.

    Args:
        path: final path ``<out_dir>/<scan>.h5``.
        scan, dataset, source: identification stored as attributes.
        width, height: frame size in pixels; every frame must have it.
        config: JSON-serialisable settings that produced the shard (stored as ``config``).
        color_encoding: ``"jpeg"`` (default; lossy unless the frames come as JPEG bytes, stored untouched),
            ``"png"`` (lossless PNG bytes), ``"raw"`` (lossless uint8 arrays, gzip) or ``"auto"`` (decided by
            the first frame: ``"jpeg"`` for a JPEG source, :data:`LOSSLESS_DEFAULT` for a lossless one; see
            ``color_lossless`` of :meth:`add_frame`).
        with_cnm: also store ``normal``, ``plane``, ``cnm``, ``plane_params`` (every frame must give them).
        cnm_config: JSON-serialisable CNM settings (stored as ``cnm_config``).
        normal_bits: octahedral bits per component of the stored local normals (2-16; 10: at most
            0.25 deg error, 12: 0.06 deg, 16: 0.004 deg).
        plane_scope: ``"frame"`` (plane ids per frame, uint8) or ``"scan"`` (uint16 ids indexing the scan's
            plane table, given by :meth:`set_plane_table` before the commit).
    """

    def __init__(self, path: str | Path, *, scan: str, dataset: str, width: int, height: int,
                 source: str = "", config: dict | None = None, color_encoding: str = "jpeg",
                 jpeg_quality: int = 95, with_cnm: bool = False, cnm_config: dict | None = None,
                 normal_bits: int = NORMAL_BITS, plane_scope: str = "frame") -> None:
        if plane_scope not in PLANE_SCOPES:
            raise InputError(f"plane_scope must be one of {PLANE_SCOPES}, got {plane_scope!r}")
        self.plane_scope = plane_scope
        self._max_plane_id = MAX_PLANE_ID if plane_scope == "frame" else MAX_SCAN_PLANE_ID
        self._plane_table: tuple[np.ndarray, np.ndarray, list[np.ndarray]] | None = None
        if color_encoding not in WRITER_ENCODINGS:
            raise InputError(f"color_encoding must be one of {WRITER_ENCODINGS}, got {color_encoding!r}")
        if width <= 0 or height <= 0:
            raise InputError(f"shard frame size must be positive, got {width}x{height}")
        check_scan_name(scan, path)
        self.path = Path(path)
        self.tmp_path = temporary_path(self.path)
        self.width, self.height = int(width), int(height)
        self.color_encoding = color_encoding
        self.jpeg_quality = jpeg_quality
        self.with_cnm = with_cnm
        if isinstance(normal_bits, bool) or not isinstance(normal_bits, int) or not 2 <= normal_bits <= 16:
            raise InputError(f"normal_bits: expected an integer in [2, 16], got {normal_bits!r}")
        self.normal_bits = normal_bits
        self.num_frames = 0
        self._stats: dict[str, list[float]] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # upper bound of one frame's bytes (uncompressed colour, depth, and the CNM arrays)
        self._frame_bytes = self.height * self.width * (3 + 2 + (2 * 12 + 4 if with_cnm else 0)) + 4096
        ensure_free_space(self.path.parent, self._frame_bytes, "a new shard")
        # no chunk cache: each frame's chunks (one frame per chunk) reach the disk when written, so that the
        # free-space check before each frame sees what the file really takes
        self._h5 = h5py.File(self.tmp_path, "w", rdcc_nbytes=0)
        a = self._h5.attrs
        a["format"] = FORMAT_NAME
        a["format_version"] = FORMAT_VERSION
        a["scan"], a["dataset"], a["source"] = scan, dataset, str(source)
        a["height"], a["width"] = self.height, self.width
        a["depth_scale"] = DEPTH_SCALE
        a["depth_units"] = "m"
        a["pose_convention"] = POSE_CONVENTION
        a["normal_convention"] = "unit normals in the camera frame facing the camera; 0 = undefined"
        a["config"] = json.dumps(config or {}, sort_keys=True, default=str)
        a["cnm_config"] = json.dumps(cnm_config, sort_keys=True, default=str) if with_cnm else ""
        a["created_by"] = f"cnmprep {__version__}"
        a["complete"] = False
        a["plane_scope"] = plane_scope
        h, w = self.height, self.width
        f = self._h5
        self._meta: dict[str, list] = {k: [] for k in ("frame_id", "timestamp", "K", "cam_to_world", "pose_valid")}
        f.create_dataset("depth", (0, h, w), dtype=np.uint16, maxshape=(None, h, w), chunks=(1, h, w),
                         **_COMPRESSION)
        f["depth"].attrs["units"] = "m"
        f["depth"].attrs["scale"] = DEPTH_SCALE
        if with_cnm:
            f.create_dataset("normal", (0, h, w, 2), dtype=np.uint16, maxshape=(None, h, w, 2),
                             chunks=(1, h, w, 2), **_NORMAL_COMPRESSION)
            f["normal"].attrs["encoding"] = "octahedral"
            f["normal"].attrs["bits"] = normal_bits
            f.create_dataset("plane", (0, h, w), dtype=np.uint8 if plane_scope == "frame" else np.uint16,
                             maxshape=(None, h, w), chunks=(1, h, w), **_PLANE_COMPRESSION)
            for name in ("plane_params", "plane_normals"):
                f.create_dataset(name, (0,), dtype=h5py.vlen_dtype(np.float32), maxshape=(None,), chunks=(64,))
        names = ("depth", *(("normal", "plane", "plane_params", "plane_normals") if with_cnm else ()))
        self._frame_datasets = {name: f[name] for name in names}
        # scan scope: the first pass's per-frame planes go to a scratch file beside the temporary shard, so that
        # the shard's plane datasets are written once, by rewrite_planes (HDF5 does not reclaim the space of
        # rewritten chunks and heap objects: measured 17 KiB a 640x480 frame of dead space otherwise)
        self._scratch: h5py.File | None = None
        self._rewritten: set[int] = set()
        if with_cnm and plane_scope == "scan":
            self._scratch = h5py.File(temporary_path(self.path, suffix=".planes"), "w", rdcc_nbytes=0)
            s = self._scratch
            s.create_dataset("plane", (0, h, w), dtype=np.uint16, maxshape=(None, h, w), chunks=(1, h, w),
                             compression="lzf")
            for name in ("plane_params", "plane_normals"):
                s.create_dataset(name, (0,), dtype=h5py.vlen_dtype(np.float32), maxshape=(None,), chunks=(64,))
        if color_encoding != "auto":
            self._create_color(color_encoding)

    @property
    def _first_pass(self) -> dict[str, h5py.Dataset]:
        """Where add_frame writes: the shard's datasets, the planes of a scan scope in the scratch file."""
        if self._scratch is None:
            return self._frame_datasets
        return {**self._frame_datasets, **{name: self._scratch[name] for name in self._scratch}}

    def _create_color(self, encoding: str) -> None:
        """Create ``/color`` for ``encoding`` and record it (at construction, or at the first frame for "auto")."""
        h, w = self.height, self.width
        if encoding in ENCODED_COLOR:
            ds = self._h5.create_dataset("color", (0,), dtype=h5py.vlen_dtype(np.uint8), maxshape=(None,),
                                         chunks=(16,))
        else:
            ds = self._h5.create_dataset("color", (0, h, w, 3), dtype=np.uint8, maxshape=(None, h, w, 3),
                                         chunks=(1, h, w, 3), **_COMPRESSION)
        self.color_encoding = encoding
        self._h5.attrs["color_encoding"] = encoding
        self._frame_datasets["color"] = ds

    def add_frame(self, *, frame_id: int, depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray,
                  color: np.ndarray | None = None, color_jpeg: bytes | None = None,
                  timestamp: float = float("nan"), normal: np.ndarray | None = None,
                  plane: np.ndarray | None = None, cnm: np.ndarray | None = None,
                  plane_params: np.ndarray | None = None, plane_normals: np.ndarray | None = None,
                  stats: dict[str, float] | None = None, color_lossless: bool | None = None,
                  color_png: bytes | None = None) -> None:
        """Append one frame.

        Args:
            frame_id: source frame index.
            depth: (H, W) float metres, 0 = invalid.
            K: (3, 3) intrinsics at the shard size.
            cam_to_world: (4, 4) pose, all NaN if invalid.
            color: (H, W, 3) uint8 RGB, and/or ``color_jpeg``: already-encoded JPEG bytes of that size. A "jpeg"
                shard stores ``color_jpeg`` as it is (bit-exact, no decode/encode cycle) when given; "png" and
                "raw" shards store ``color`` (``color_jpeg`` decoded when only it is given). When both are given
                they must be the same image (``color`` the decoding of ``color_jpeg``). ``color_png``: likewise
                the source's PNG bytes of ``color`` (which must be given too), stored as they are by a "png"
                shard.
            normal, cnm: (H, W, 3) float unit normals; plane: (H, W) int ids (0-254); plane_params: (P, 4)
                float (required when the writer was made ``with_cnm``). ``normal`` is stored octahedral
                (``normal_bits``); ``cnm`` as each plane's normal (:func:`plane_normal_table`), so it must
                be a CNM of ``normal`` and ``plane`` (:func:`cnmprep.geometry.cnm.combine_normals`).
            stats: per-frame scalar statistics; every frame must give the same keys.
            color_lossless: whether the frame's source colour is lossless (PNG, raw); used by a writer made
                with ``color_encoding="auto"`` at its first frame (None: lossless unless ``color_jpeg`` is given).
        """
        h, w = self.height, self.width
        check_array("depth", depth, shape=(h, w), dtype_kind="fiu")
        check_array("K", K, shape=(3, 3), dtype_kind="fiu")
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="fiu")
        if color is None and color_jpeg is None:
            raise InputError("give color (array), color_jpeg (bytes), or both (the same image)")
        if color_png is not None and color is None:
            raise InputError("color_png: give the decoded image as color too")
        if color is not None:
            check_array("color", color, shape=(h, w, 3), dtype_kind="u")
            if color.dtype != np.uint8:
                raise InputError(f"color: expected dtype uint8, got {color.dtype}")
        if self.with_cnm:
            if normal is None or plane is None or plane_params is None or (cnm is None) == (plane_normals is None):
                raise InputError("a CNM shard needs normal, plane, plane_params and one of cnm and plane_normals "
                                 "for every frame")
            check_array("normal", normal, shape=(h, w, 3), dtype_kind="f")
            check_array("plane", plane, shape=(h, w), dtype_kind="iu")
            if plane.size and (int(plane.min()) < 0 or int(plane.max()) > self._max_plane_id):
                raise InputError(f"plane: expected ids in [0, {self._max_plane_id}], got [{plane.min()}, "
                                 f"{plane.max()}]")
            if cnm is not None:
                check_array("cnm", cnm, shape=(h, w, 3), dtype_kind="f")
                rest = plane == 0
                if not np.array_equal(np.asarray(cnm)[rest], np.asarray(normal)[rest]):
                    raise InputError("cnm: differs from the local normal at non-planar pixels; a shard stores the "
                                     "CNM as its planes' normals over the local normals (combine_normals)")
                plane_normals = plane_normal_table(cnm, plane)
            table = np.asarray(plane_normals, dtype=np.float32)
            num = int(plane.max()) if plane.size else 0
            if table.ndim != 2 or table.shape[1] != 3 or table.shape[0] < num:
                raise InputError(f"plane_normals: expected (P, 3) rows for plane ids 1..{num}, got shape {table.shape}")
            if not np.all(np.isfinite(table)):
                raise InputError("plane_normals: expected finite values, got NaN or infinite ones")
            params = np.asarray(plane_params, dtype=np.float32)
            if params.size % 4:
                raise InputError(f"plane_params: expected (P, 4) values, got shape {params.shape}")
            params = params.reshape(-1, 4)
        stats = stats or {}
        if self.num_frames > 0 and sorted(stats) != list(self._stats):
            raise InputError(f"frame {frame_id}: stats keys {sorted(stats)} differ from {list(self._stats)}")
        if self.color_encoding == "auto":
            lossless = color_jpeg is None if color_lossless is None else bool(color_lossless)
            self._create_color(LOSSLESS_DEFAULT if lossless else "jpeg")
        data: bytes | np.ndarray
        if self.color_encoding == "jpeg":
            if color_jpeg is not None:
                size = jpeg_size(color_jpeg)
                if size != (w, h):
                    raise InputError(f"color_jpeg: expected a {w}x{h} JPEG, got "
                                     + ("no JPEG header" if size is None else f"{size[0]}x{size[1]}"))
            data = color_jpeg if color_jpeg is not None else encode_jpeg(cast(np.ndarray, color), self.jpeg_quality)
        elif self.color_encoding == "png" and color_png is not None:
            size = png_size(color_png)
            if size != (w, h):
                raise InputError(f"color_png: expected a {w}x{h} PNG, got "
                                 + ("no PNG header" if size is None else f"{size[0]}x{size[1]}"))
            data = color_png  # the source's PNG bytes, untouched
        elif self.color_encoding == "png":
            rgb = color if color is not None else decode_jpeg(cast(bytes, color_jpeg))
            if rgb.shape != (h, w, 3):
                raise InputError(f"color_jpeg: decodes to shape {rgb.shape}, expected {(h, w, 3)}")
            data = encode_png(np.ascontiguousarray(rgb))
        else:
            rgb = color if color is not None else decode_jpeg(cast(bytes, color_jpeg))
            if rgb.shape != (h, w, 3):
                raise InputError(f"color_jpeg: decodes to shape {rgb.shape}, expected {(h, w, 3)}")
            data = rgb
        i = self.num_frames
        ensure_free_space(self.tmp_path.parent, self._frame_bytes, f"frame {i}")
        stored_depth = quantize_depth(depth)
        pose = np.asarray(cam_to_world, dtype=np.float64)
        valid = bool(np.all(np.isfinite(pose)))
        # the small per-frame arrays are kept in memory and written by commit(); images go out now
        self._meta["frame_id"].append(int(frame_id))
        self._meta["timestamp"].append(float(timestamp))
        self._meta["K"].append(np.asarray(K, dtype=np.float64))
        self._meta["cam_to_world"].append(pose if valid else np.full((4, 4), np.nan))
        self._meta["pose_valid"].append(valid)
        for dataset in self._frame_datasets.values():
            dataset.resize(i + 1, axis=0)
        ds = self._first_pass  # the shard's datasets, or the scratch file's for the planes of a scan scope
        if self._scratch is not None:
            for name in ("plane", "plane_params", "plane_normals"):
                ds[name].resize(i + 1, axis=0)
        ds["color"][i] = np.frombuffer(data, dtype=np.uint8) if self.color_encoding in ENCODED_COLOR else data
        ds["depth"][i] = stored_depth
        if self.with_cnm:
            labels = cast(np.ndarray, plane).astype(ds["plane"].dtype)
            ds["normal"][i] = encode_normals(cast(np.ndarray, normal), self.normal_bits)
            ds["plane"][i] = labels
            ds["plane_params"][i] = params.ravel()
            ds["plane_normals"][i] = table.ravel()
        if i == 0:
            self._stats = {k: [] for k in sorted(stats)}
        for k in self._stats:
            self._stats[k].append(float(stats[k]))
        self.num_frames += 1

    def read_back(self, i: int) -> dict[str, np.ndarray]:
        """Frame ``i`` as written so far (for a second pass before the commit): ``frame_id`` int, ``K`` (3, 3),
        ``cam_to_world`` (4, 4) float64 (NaN when invalid), ``depth`` (H, W) float32 metres, ``normal`` (H, W, 3)
        float32 (decoded), ``plane`` (H, W) int32, ``plane_params`` (P, 4) float64."""
        if not self.with_cnm or not 0 <= i < self.num_frames:
            raise InputError(f"read_back: frame {i} of a CNM writer with {self.num_frames} frames")
        ds = self._first_pass
        return {"frame_id": self._meta["frame_id"][i], "K": self._meta["K"][i],
                "cam_to_world": self._meta["cam_to_world"][i], "depth": depth_to_metres(ds["depth"][i]),
                "normal": decode_normals(ds["normal"][i], self.normal_bits), "plane": ds["plane"][i].astype(np.int32),
                "plane_params": ds["plane_params"][i].reshape(-1, 4).astype(np.float64)}

    def rewrite_planes(self, i: int, *, plane: np.ndarray, plane_params: np.ndarray, plane_normals: np.ndarray,
                       stats: dict[str, float]) -> None:
        """Replace frame ``i``'s plane ids (H, W), plane_params (P, 4), plane_normals (P, 3) and the given
        stats (keys the frames already have), e.g. with the scan's plane ids after a first pass."""
        if not self.with_cnm or not 0 <= i < self.num_frames:
            raise InputError(f"rewrite_planes: frame {i} of a CNM writer with {self.num_frames} frames")
        check_array("plane", plane, shape=(self.height, self.width), dtype_kind="iu")
        if plane.size and (int(plane.min()) < 0 or int(plane.max()) > self._max_plane_id):
            raise InputError(f"plane: expected ids in [0, {self._max_plane_id}], got [{plane.min()}, {plane.max()}]")
        table = np.asarray(plane_normals, dtype=np.float32).reshape(-1, 3)
        params = np.asarray(plane_params, dtype=np.float32).reshape(-1, 4)
        num = int(plane.max()) if plane.size else 0
        if table.shape[0] < num or params.shape[0] < num or not np.all(np.isfinite(table)):
            raise InputError(f"plane_normals / plane_params: expected finite (P, 3) / (P, 4) rows for plane ids "
                             f"1..{num}, got {table.shape} / {params.shape}")
        unknown = sorted(set(stats) - set(self._stats))
        if unknown:
            raise InputError(f"stats: unknown keys {unknown}, the frames have {list(self._stats)}")
        ds = self._frame_datasets
        self._rewritten.add(i)
        ds["plane"][i] = plane.astype(ds["plane"].dtype)
        ds["plane_params"][i] = params.ravel()
        ds["plane_normals"][i] = table.ravel()
        for k, v in stats.items():
            self._stats[k][i] = float(v)

    def set_plane_table(self, planes: np.ndarray, area_m2: np.ndarray, frames: Sequence[np.ndarray]) -> None:
        """The scan's plane table, written at the commit (``plane_scope="scan"`` only): ``planes`` (P, 4) float64
        world rows ``n . X + d = 0`` (NaN rows allowed: per-frame planes without a world frame), ``area_m2``
        (P,) float64, ``frames``: P arrays of frame ids."""
        if self.plane_scope != "scan":
            raise InputError("set_plane_table: the writer was made with plane_scope='frame'")
        check_array("planes", planes, ndim=2, dtype_kind="f")
        num = planes.shape[0]
        if planes.shape[1] != 4 or num > self._max_plane_id:
            raise InputError(f"planes: expected (P, 4) with P <= {self._max_plane_id}, got {planes.shape}")
        check_array("area_m2", area_m2, shape=(num,), dtype_kind="f")
        if len(frames) != num:
            raise InputError(f"frames: expected {num} arrays of frame ids, got {len(frames)}")
        finite = np.all(np.isfinite(planes), axis=1)
        if not np.allclose(np.linalg.norm(planes[finite, :3], axis=1), 1.0, atol=1e-6):
            raise InputError("planes: expected unit normals in the finite rows")
        self._plane_table = (np.asarray(planes, np.float64), np.asarray(area_m2, np.float64),
                             [np.asarray(x, dtype=np.int64).ravel() for x in frames])

    def commit(self) -> Path:
        """Finish the file and rename it to its final name. Returns the final path."""
        if self.num_frames == 0:
            self.abort()
            raise ShardError(self.path, "no frames to write (empty sequence)")
        try:
            self._finish()
        except BaseException:
            self.abort()
            raise
        return self.path

    def _finish(self) -> None:
        ensure_free_space(self.tmp_path.parent, 512 * self.num_frames + 4096, "the shard's index")
        if self._scratch is not None:  # frames the second pass did not rewrite keep what add_frame gave
            ds = self._frame_datasets
            for i in sorted(set(range(self.num_frames)) - self._rewritten):
                for name in ("plane", "plane_params", "plane_normals"):
                    value = self._scratch[name][i]
                    ds[name][i] = value.astype(ds[name].dtype) if name == "plane" else value
        f = self._h5
        meta = self._meta
        f.create_dataset("frame_id", data=np.asarray(meta["frame_id"], dtype=np.int64))
        f.create_dataset("timestamp", data=np.asarray(meta["timestamp"], dtype=np.float64))
        f.create_dataset("K", data=np.stack(meta["K"]))
        f.create_dataset("cam_to_world", data=np.stack(meta["cam_to_world"]))
        f.create_dataset("pose_valid", data=np.asarray(meta["pose_valid"], dtype=bool))
        grp = self._h5.create_group("stats")
        for k, v in self._stats.items():
            grp.create_dataset(k, data=np.asarray(v, dtype=np.float64))
        if self.plane_scope == "scan":
            if self._plane_table is None:
                raise ShardError(self.path, "a scan-scope shard needs its plane table (set_plane_table)")
            planes, area, frames = self._plane_table
            f.create_dataset("planes", data=planes)
            f["planes"].attrs["convention"] = ("world frame rows (n_x, n_y, n_z, d), n . X + d = 0, n unit; "
                                               "row i = plane id i + 1; NaN rows: per-frame planes without a pose")
            f.create_dataset("plane_area", data=area)
            f["plane_area"].attrs["units"] = "m^2"
            ds = f.create_dataset("plane_frames", (len(frames),), dtype=h5py.vlen_dtype(np.int64))
            for row, ids in enumerate(frames):
                ds[row] = ids
        self._h5.attrs["num_frames"] = self.num_frames
        self._h5.attrs["complete"] = True
        self._h5.close()
        self._close_scratch()
        atomic_replace(self.tmp_path, self.path)

    def _close_scratch(self) -> None:
        if self._scratch is not None:
            name = self._scratch.filename
            try:
                if self._scratch.id.valid:
                    self._scratch.close()
            finally:
                Path(name).unlink(missing_ok=True)
                self._scratch = None

    def abort(self) -> None:
        """Close and delete the temporary file; the final name is left untouched (also when closing fails,
        e.g. on a full disk)."""
        try:
            if self._h5.id.valid:
                self._h5.close()
        except Exception:  # noqa: BLE001 - the file is being discarded; the caller reports the first error
            pass
        finally:
            self.tmp_path.unlink(missing_ok=True)
            try:
                self._close_scratch()
            except Exception:  # noqa: BLE001 - as above
                pass

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


MAX_PLANE_ID = 254  # plane ids are stored as uint8 (the segmenters return at most 254 planes)
MAX_SCAN_PLANE_ID = 65535  # scan-scope plane ids are stored as uint16


def plane_normal_table(cnm: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(P, 3) float32: the CNM normal shared by all pixels of each plane id 1..P (P = largest id), or
    (0, 0, 0) for a plane whose pixels do not share one (they keep their local normals in the CNM).

    Args:
        cnm: (H, W, 3) float CNM. labels: (H, W) int plane ids, 0 = not planar.
    """
    num = int(labels.max()) if labels.size else 0
    table = np.zeros((num, 3), dtype=np.float32)
    if num == 0:
        return table
    flat = labels.reshape(-1).astype(np.intp)
    values = np.asarray(cnm, dtype=np.float32).reshape(-1, 3)
    representative = np.full(num + 1, -1, dtype=np.intp)
    representative[flat] = np.arange(flat.size)  # some pixel of each id (any: all are checked below)
    present = representative[1:] >= 0
    table[present] = values[representative[1:][present]]
    lut = np.zeros((num + 1, 3), dtype=np.float32)
    lut[1:] = table
    labelled = flat > 0
    differs = np.any(values[labelled] != lut[flat[labelled]], axis=1)
    table[np.bincount(flat[labelled][differs], minlength=num + 1)[1:] > 0] = 0
    return table


def cnm_from_planes(normal: np.ndarray, labels: np.ndarray, plane_normals: np.ndarray) -> np.ndarray:
    """The CNM from local normals (H, W, 3) float32, plane ids (H, W) and each plane's CNM normal (P, 3):
    a plane's normal on its pixels where it is non-zero, the local normal elsewhere. (H, W, 3) float32."""
    num = plane_normals.shape[0]
    if num == 0:
        return normal.copy()
    lut = np.zeros((max(int(labels.max()) if labels.size else 0, num) + 1, 3), dtype=np.float32)
    lut[1:num + 1] = plane_normals
    take = np.take(np.any(lut != 0, axis=1), labels)
    out = normal.copy()
    np.copyto(out, np.take(lut, labels, axis=0), where=take[..., None])
    return out


def quantize_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> uint16 units of :data:`DEPTH_SCALE` (rounded); non-finite, < half a unit or
    too far -> 0."""
    scaled = np.asarray(depth, dtype=np.float32) * np.float32(1.0 / DEPTH_SCALE)
    scaled += np.float32(0.5)  # round half up by truncation below (all kept values are positive)
    scaled[~((scaled >= 1.0) & (scaled < 65536.0))] = 0  # NaN fails every comparison
    return scaled.astype(np.uint16)


def depth_to_metres(stored: np.ndarray, depth_scale: float = DEPTH_SCALE) -> np.ndarray:
    """Stored uint16 depth -> float32 metres, 0 = invalid.

    Computed as ``float32(v) / float32(1 / depth_scale)`` (a division by 1000 for millimetres): the float32
    nearest to the exact value, and the formula of the dataset readers
    (``cnmprep.datasets.imageio.depth_from_mm``), so millimetre depth read from a raw dataset comes back
    from a shard bit-exact.
    """
    units_per_metre = 1.0 / depth_scale
    if abs(units_per_metre - round(units_per_metre)) < 1e-9:
        units_per_metre = float(round(units_per_metre))
    return np.asarray(stored).astype(np.float32) / np.float32(units_per_metre)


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
                _check_attributes(self.path, a)
                self.scan = str(a["scan"])
                self.dataset = str(a["dataset"])
                self.source = str(a["source"])
                self.height, self.width = int(a["height"]), int(a["width"])
                self.color_encoding = str(a["color_encoding"])
                self.depth_scale = float(a["depth_scale"])
                self.config = json.loads(a["config"])
                self.cnm_config = json.loads(a["cnm_config"]) if a["cnm_config"] else None
                _check_datasets(self.path, f, self.height, self.width, self.color_encoding,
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
                    _check_plane_table(self.path, f)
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


def _plain(value):
    """A numpy scalar as the Python value (for messages)."""
    return value.item() if isinstance(value, np.generic) else value


def _check_attributes(path: Path, a) -> None:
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


def _check_datasets(path: Path, f: h5py.File, h: int, w: int, color_encoding: str, with_cnm: bool) -> None:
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


def _check_plane_table(path: Path, f: h5py.File) -> None:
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


def shard_translation_bound(config: dict) -> float:
    """The pose bound a shard was converted with (``max_translation`` of its config), at least
    :data:`MAX_TRANSLATION`."""
    value = config.get("max_translation") if isinstance(config, dict) else None
    return max(MAX_TRANSLATION, float(value)) if isinstance(value, int | float) and np.isfinite(value) else \
        MAX_TRANSLATION


def shard_value_problems(shard: Shard, max_translation: float = MAX_TRANSLATION) -> list[str]:
    """Problems of an open shard's per-frame metadata ([] if none): intrinsics that are not finite, have a
    focal length <= 0 or a principal point outside the image; poses flagged valid that are not finite, not
    rigid or farther than ``max_translation`` metres from the origin; ``pose_valid`` disagreeing with the
    poses; duplicate frame ids."""
    problems = []
    K, T, valid, n = shard.K, shard.cam_to_world, shard.pose_valid, len(shard)
    finite_K = np.all(np.isfinite(K), axis=(1, 2))
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    with np.errstate(invalid="ignore"):
        good_K = (finite_K & (fx > 0) & (fy > 0) & (cx >= -0.5) & (cx <= shard.width - 0.5) & (cy >= -0.5)
                  & (cy <= shard.height - 0.5))
    if not good_K.all():
        i = int(np.flatnonzero(~good_K)[0])
        problems.append(f"dataset /K: {int((~good_K).sum())} of {n} frames have impossible intrinsics, e.g. frame "
                        f"{i}: fx {fx[i]:g}, fy {fy[i]:g}, cx {cx[i]:g}, cy {cy[i]:g} for {shard.width}x{shard.height}")
    finite_T = np.all(np.isfinite(T), axis=(1, 2))
    R = np.where(finite_T[:, None, None], T, np.eye(4))[:, :3, :3]
    with np.errstate(invalid="ignore", over="ignore"):
        ortho = np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if n else np.zeros(0)
        rigid = finite_T & (ortho < 1e-2) & (np.abs(np.linalg.det(R) - 1) < 1e-2) if n else np.zeros(0, bool)
        last_row = np.all(np.abs(np.where(finite_T[:, None], T[:, 3], 0) - [0, 0, 0, 1]) < 1e-2, axis=1)
        near = np.linalg.norm(np.where(finite_T[:, None], T[:, :3, 3], 0), axis=1) <= max_translation
    good_T = rigid & last_row & near
    bad = valid.astype(bool) & ~good_T
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        why = ("not finite" if not finite_T[i] else "not rigid" if not (rigid[i] and last_row[i])
               else f"translation {np.linalg.norm(T[i, :3, 3]):.3g} m above {max_translation:g} m")
        problems.append(f"dataset /cam_to_world: {int(bad.sum())} poses flagged valid are unusable, e.g. frame {i}: "
                        f"{why}")
    if len(np.unique(shard.frame_ids)) != n:
        problems.append("dataset /frame_id: frame ids are not unique")
    return problems


def has_manifest(shard_path: str | Path) -> bool:
    """True if the folder of ``shard_path`` holds a ``manifest.json``."""
    return (Path(shard_path).parent / MANIFEST_NAME).is_file()


def manifest_sha256_problem(shard_path: str | Path) -> str | None:
    """Compare a shard's sha256 with the entry of ``manifest.json`` in its folder; the problem, or None.

    A folder without a manifest gives None (nothing to compare with: see :func:`has_manifest`); a manifest
    that does not list the shard, or cannot be read, is a problem."""
    shard_path = Path(shard_path)
    if not has_manifest(shard_path):
        return None
    try:
        manifest = load_manifest(shard_path.parent)
    except ShardError as exc:
        return str(exc)
    entries = [e for e in manifest["shards"].values() if e.get("file") == shard_path.name]
    if not entries:
        return f"{shard_path}: not listed in the manifest.json beside it, so its checksum cannot be verified"
    actual = file_sha256(shard_path)
    if actual != entries[0].get("sha256"):
        return (f"{shard_path}: sha256 {actual[:12]}... does not match the manifest's "
                f"{str(entries[0].get('sha256'))[:12]}... (the file changed after it was written)")
    return None


def verify_shard(path: str | Path, expected_sha256: str | None = None, deep: bool = True) -> list[str]:
    """Problems found in a shard ([] if none): format, completeness, consistent lengths and shapes,
    checksum against ``expected_sha256``, and (``deep``) that every colour image decodes and every
    normal is unit or zero."""
    path = Path(path)
    try:
        shard = open_shard(path, check_values=False)
    except ShardError as exc:
        return [str(exc)]
    problems: list[str] = [f"{path}: {p}" for p in shard_value_problems(shard, shard_translation_bound(shard.config))]
    n, h, w = len(shard), shard.height, shard.width
    with h5py.File(path, "r") as f:
        if int(f.attrs.get("num_frames", -1)) != n:
            problems.append(f"{path}: num_frames attribute {f.attrs.get('num_frames')} != {n} frames")
        expect = {"depth": (n, h, w), "K": (n, 3, 3), "cam_to_world": (n, 4, 4), "pose_valid": (n,),
                  "timestamp": (n,), "color": (n,) if shard.color_encoding in ENCODED_COLOR else (n, h, w, 3)}
        if shard.has_cnm and shard.format_version == 1:
            expect |= {"normal": (n, h, w, 3), "cnm": (n, h, w, 3), "plane": (n, h, w), "plane_params": (n,)}
        elif shard.has_cnm:
            expect |= {"normal": (n, h, w, 2), "plane": (n, h, w), "plane_params": (n,), "plane_normals": (n,)}
        for name, shape in expect.items():
            if name not in f:
                problems.append(f"{path}: dataset /{name} missing")
            elif f[name].shape != shape:
                problems.append(f"{path}: /{name} has shape {f[name].shape}, expected {shape}")
        for k, v in shard.stats.items():
            if v.shape != (n,):
                problems.append(f"{path}: /stats/{k} has shape {v.shape}, expected ({n},)")
        bad_valid = shard.pose_valid != np.all(np.isfinite(shard.cam_to_world), axis=(1, 2))
        if bad_valid.any():
            problems.append(f"{path}: pose_valid disagrees with the poses at {int(bad_valid.sum())} frames")
    if deep and not problems:
        for i in range(n):
            try:
                fr = shard.read(i)
            except Exception as exc:  # noqa: BLE001 - any failure to read is a verification problem
                problems.append(f"{path}: frame {i} unreadable: {exc}")
                break
            if fr["color"].shape != (h, w, 3):
                problems.append(f"{path}: frame {i} colour decodes to {fr['color'].shape}, expected {(h, w, 3)}")
                break
            if shard.planes is not None and int(fr["plane"].max(initial=0)) > len(shard.planes):
                problems.append(f"{path}: frame {i} has plane id {int(fr['plane'].max())}, the plane table has "
                                f"{len(shard.planes)} rows")
                break
            if shard.has_cnm:
                for name in ("normal", "cnm"):
                    norm = np.linalg.norm(fr[name], axis=-1)
                    if np.any((norm > 1e-3) & (np.abs(norm - 1) > 1e-2)):
                        problems.append(f"{path}: frame {i} /{name} has non-unit normals")
                        break
    shard.close()
    if expected_sha256 is not None and not problems:
        actual = file_sha256(path)
        if actual != expected_sha256:
            problems.append(f"{path}: sha256 {actual[:12]}... does not match the manifest's {expected_sha256[:12]}...")
    return problems


def load_manifest(out_dir: str | Path) -> dict[str, Any]:
    """The manifest of a shard folder: ``{"format": ..., "shards": {scan: entry}}``; empty if absent."""
    path = Path(out_dir) / MANIFEST_NAME
    if not path.exists():
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "shards": {}}
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ShardError(path, f"manifest is not valid JSON: {str(exc)[:200]}") from None
    if not isinstance(data, dict) or not isinstance(data.get("shards"), dict):
        raise ShardError(path, "manifest has no 'shards' table")
    for scan, entry in data["shards"].items():
        problem = scan_name_problem(scan)
        if problem is not None:
            raise ShardError(path, f"entry {scan!r}: {problem}")
        if not isinstance(entry, dict) or entry.get("file", f"{scan}.h5") != f"{scan}.h5":
            file = entry.get("file") if isinstance(entry, dict) else entry
            raise ShardError(path, f"entry {scan!r}: file {file!r} is not the shard {scan}.h5 of this folder")
    if not isinstance(data.get("failures", {}), dict):
        raise ShardError(path, "manifest 'failures' is not a table")
    return data


def manifest_entry(shard_path: str | Path, source: str, settings: dict) -> dict[str, Any]:
    """The manifest entry of a finished shard: file name, frames, bytes, sha256, source, settings."""
    shard_path = Path(shard_path)
    shard = open_shard(shard_path)
    entry = {
        "file": shard_path.name,
        "scan": shard.scan,
        "dataset": shard.dataset,
        "frames": len(shard),
        "invalid_poses": int((~shard.pose_valid).sum()),
        "bytes": shard_path.stat().st_size,
        "mtime_ns": shard_path.stat().st_mtime_ns,
        "sha256": file_sha256(shard_path),
        "source": source,
        "settings": settings,
        "has_cnm": shard.has_cnm,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    shard.close()
    return entry


def write_manifest(out_dir: str | Path, entries: dict[str, dict], failures: dict[str, str] | None = None) -> Path:
    """Merge ``entries`` (scan -> entry) into the folder's manifest and write it atomically.

    Only the driver of a run calls this (never a worker task), so no two processes write it at once.
    ``failures`` (scan -> error line) of the latest run are recorded too; a later success clears them.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = load_manifest(out_dir)
    data["shards"].update(entries)
    fails = data.get("failures", {})
    for scan in entries:
        fails.pop(scan, None)
    fails.update(failures or {})
    data["failures"] = fails
    data["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    path = out_dir / MANIFEST_NAME
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True))
    return path


def shard_is_done(out_dir: str | Path, scan: str, manifest: dict | None = None, *,
                  checksum: bool | None = None) -> bool:
    """True if ``<out_dir>/<scan>.h5`` is a complete shard that matches the manifest's entry.

    Always checked: the entry exists, the file has its size, and the file opens as a complete shard of
    consistent shape (``verify_shard(deep=False)``). The sha256 is recomputed when ``checksum`` is True,
    or (``checksum=None``, the default) only when the file's modification time differs from the one the
    manifest recorded, so re-running over thousands of unchanged shards does not re-read them all
    (``cnmprep verify`` always recomputes it).
    """
    out_dir = Path(out_dir)
    manifest = manifest if manifest is not None else load_manifest(out_dir)
    entry = manifest["shards"].get(scan)
    path = path_under(out_dir, f"{check_scan_name(scan, out_dir / MANIFEST_NAME)}.h5")
    if entry is None or not path.is_file():
        return False
    stat = path.stat()
    if stat.st_size != entry.get("bytes"):
        return False
    if checksum is None:
        checksum = stat.st_mtime_ns != entry.get("mtime_ns")
    return not verify_shard(path, expected_sha256=entry.get("sha256") if checksum else None, deep=False)


def list_shards(paths: Iterable[str | Path]) -> list[Path]:
    """Shard files named by ``paths``: ``.h5`` files as given, folders expanded to their ``*.h5`` (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(q for q in p.glob("*.h5") if not q.name.startswith(".")))
        elif p.suffix == ".h5":
            out.append(p)
        else:
            raise ShardError(p, "not a shard (.h5) file or a folder of shards")
    return out
