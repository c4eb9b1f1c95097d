"""Writing a shard: :class:`ShardWriter`, frame by frame under a temporary name, committed atomically
(layout: :mod:`cnmprep.formats.schema`)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import cast

import h5py
import numpy as np

from cnmprep import __version__
from cnmprep.errors import InputError, ShardError, check_array
from cnmprep.files import atomic_replace, ensure_free_space, temporary_path
from cnmprep.formats.chunks import chunk_layout
from cnmprep.formats.color import ENCODED_COLOR, LOSSLESS_DEFAULT, WRITER_ENCODINGS, encode_color
from cnmprep.formats.compress import write_frame
from cnmprep.formats.first_pass import SECOND_PASS_MEMORY, FirstPass
from cnmprep.formats.record import ShardFrame, cnm_tables, plane_rows
from cnmprep.formats.schema import (
    DEPTH_SCALE,
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_PLANE_ID,
    MAX_SCAN_PLANE_ID,
    NORMAL_BITS,
    PLANE_SCOPES,
    POSE_CONVENTION,
    depth_to_metres,
    intrinsics_usable,
    pose_problems,
    quantize_depth,
    shard_translation_bound,
)
from cnmprep.geometry.octahedral import decode_normals, encode_normals
from cnmprep.names import check_scan_name

__all__ = ["ShardWriter"]

# gzip level 1: about 12 % larger than level 4 on real depth, a quarter faster to write
_COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
# octahedral codes: shuffle + gzip level 6, measured on real 7-Scenes normals at 10 bits (KiB per 640x480
# frame): 203 at level 1, 176 at level 6 (+9 ms a frame to write), 170 at level 9; the scale-offset filter
# that suited 12 bits packs 10-bit codes worse (244); written through libdeflate (formats/compress.py; docs/format.md)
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
        second_pass_memory: scan scope: bytes of memory that may hold the frames as stored (depth, normal
            codes, first-pass planes) for :meth:`read_back`, so that the second pass does not read them back from
            the file (None: :data:`SECOND_PASS_MEMORY`; 0: always from the file). What :meth:`read_back` returns
            is the same either way.
    """

    def __init__(self, path: str | Path, *, scan: str, dataset: str, width: int, height: int,
                 source: str = "", config: dict | None = None, color_encoding: str = "jpeg",
                 jpeg_quality: int = 95, with_cnm: bool = False, cnm_config: dict | None = None,
                 normal_bits: int = NORMAL_BITS, plane_scope: str = "frame",
                 second_pass_memory: int | None = None) -> None:
        if plane_scope not in PLANE_SCOPES:
            raise InputError(f"plane_scope must be one of {PLANE_SCOPES}, got {plane_scope!r}")
        self.plane_scope = plane_scope
        self._max_translation = shard_translation_bound(config or {})
        self._frame_ids: set[int] = set()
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
        if second_pass_memory is None:
            second_pass_memory = SECOND_PASS_MEMORY
        if isinstance(second_pass_memory, bool) or not isinstance(second_pass_memory, int) or second_pass_memory < 0:
            raise InputError(f"second_pass_memory: expected an integer >= 0 (bytes), got {second_pass_memory!r}")
        self.num_frames = 0
        self._stats: dict[str, list[float]] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # upper bound of one frame's bytes (uncompressed colour, depth, and the CNM arrays)
        self._frame_bytes = self.height * self.width * (3 + 2 + (2 * 12 + 4 if with_cnm else 0)) + 4096
        ensure_free_space(self.path.parent, self._frame_bytes, "a new shard")
        self._first: FirstPass | None = None
        # no chunk cache: each frame's chunks (one frame per chunk) reach the disk when written, so that the
        # free-space check before each frame sees what the file really takes
        self._h5 = h5py.File(self.tmp_path, "w", rdcc_nbytes=0)
        try:  # nothing left behind if the layout cannot be written (e.g. a full disk)
            self._h5.attrs.update({
                "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "scan": scan, "dataset": dataset,
                "source": str(source), "height": self.height, "width": self.width, "depth_scale": DEPTH_SCALE,
                "depth_units": "m", "pose_convention": POSE_CONVENTION,
                "normal_convention": "unit normals in the camera frame facing the camera; 0 = undefined",
                "config": json.dumps(config or {}, sort_keys=True, default=str),
                "cnm_config": json.dumps(cnm_config or {}, sort_keys=True, default=str) if with_cnm else "",
                "created_by": f"cnmprep {__version__}", "complete": False, "plane_scope": plane_scope})
            h, w = self.height, self.width
            f = self._h5
            self._meta: dict[str, list] = {k: [] for k in ("frame_id", "timestamp", "K", "cam_to_world", "pose_valid")}
            f.create_dataset("depth", (0, h, w), dtype=np.uint16, maxshape=(None, h, w), chunks=(1, h, w),
                             **_COMPRESSION)
            self._depth_layout = chunk_layout(f["depth"])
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
            # scan scope: the first pass's frames, kept for the second pass (in memory or a scratch file), so
            # that the shard's plane datasets are written once, by rewrite_planes
            self._first = (FirstPass(temporary_path(self.path, suffix=".planes"), h, w, second_pass_memory)
                           if with_cnm and plane_scope == "scan" else None)
            if color_encoding != "auto":
                self._create_color(color_encoding)
        except BaseException:
            self.abort()
            raise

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
        """:meth:`add` of the :class:`~cnmprep.formats.record.ShardFrame` of these fields (documented there)."""
        check_array("depth", depth, shape=(self.height, self.width))  # the shard's size first, then the record's
        self.add(ShardFrame(frame_id=frame_id, depth=depth, K=K, cam_to_world=cam_to_world, color=color,
                            color_jpeg=color_jpeg, color_png=color_png, timestamp=timestamp,
                            color_lossless=color_lossless),
                 normal=normal, plane=plane, cnm=cnm, plane_params=plane_params, plane_normals=plane_normals,
                 stats=stats)

    def add(self, frame: ShardFrame, *, normal: np.ndarray | None = None, plane: np.ndarray | None = None,
            cnm: np.ndarray | None = None, plane_params: np.ndarray | None = None,
            plane_normals: np.ndarray | None = None, stats: dict[str, float] | None = None) -> None:
        """Append one frame: ``frame`` (of the shard's size) and, for a writer made ``with_cnm``, its CNM fields.

        Args:
            frame: the frame's depth, intrinsics, pose and colour (:class:`~cnmprep.formats.record.ShardFrame`).
            normal, cnm: (H, W, 3) float unit normals; plane: (H, W) int ids (0-254); plane_params: (P, 4)
                float (required when the writer was made ``with_cnm``). ``normal`` is stored octahedral
                (``normal_bits``); ``cnm`` as each plane's normal (:func:`plane_normal_table`), so it must
                be a CNM of ``normal`` and ``plane`` (:func:`cnmprep.geometry.cnm.combine_normals`); or
                ``plane_normals`` (P, 3) float: that table itself.
            stats: per-frame scalar statistics; every frame must give the same keys.
        """
        if not isinstance(frame, ShardFrame):
            raise InputError(f"frame: expected a ShardFrame, got {type(frame).__name__}")
        h, w = self.height, self.width
        check_array("depth", frame.depth, shape=(h, w))
        frame_id, depth, K, cam_to_world = frame.frame_id, frame.depth, frame.K, frame.cam_to_world
        color, color_jpeg, color_png = frame.color, frame.color_jpeg, frame.color_png
        # the reader's rules (shard_value_problems), so that nothing written fails to open
        if not intrinsics_usable(K, w, h)[0]:
            raise InputError(f"frame {frame_id}: K: expected finite intrinsics with positive focal lengths and the "
                             f"principal point inside the {w}x{h} image, got {np.asarray(K).tolist()}")
        why = pose_problems(cam_to_world, self._max_translation)[0] if frame.pose_valid else ""
        if why:
            raise InputError(f"frame {frame_id}: cam_to_world: expected a rigid pose (or all NaN when invalid), {why}")
        if int(frame_id) in self._frame_ids:
            raise InputError(f"frame {frame_id}: frame id already written to this shard (ids must be unique)")
        if self.with_cnm:
            table, params = cnm_tables(h, w, self._max_plane_id, normal=normal, plane=plane, cnm=cnm,
                                       plane_params=plane_params, plane_normals=plane_normals)
        stats = stats or {}
        if self.num_frames > 0 and sorted(stats) != list(self._stats):
            raise InputError(f"frame {frame_id}: stats keys {sorted(stats)} differ from {list(self._stats)}")
        if self.color_encoding == "auto":
            lossless = color_jpeg is None if frame.color_lossless is None else bool(frame.color_lossless)
            self._create_color(LOSSLESS_DEFAULT if lossless else "jpeg")
        data = encode_color(self.color_encoding, w, h, color=color, color_jpeg=color_jpeg, color_png=color_png,
                            jpeg_quality=self.jpeg_quality)
        i = self.num_frames
        ensure_free_space(self.tmp_path.parent, self._frame_bytes, f"frame {i}")
        stored_depth = quantize_depth(depth)
        pose = np.asarray(cam_to_world, dtype=np.float64)
        valid = bool(np.all(np.isfinite(pose)))
        # the small per-frame arrays are kept in memory and written by commit(); images go out now
        self._meta["frame_id"].append(int(frame_id))
        self._frame_ids.add(int(frame_id))
        self._meta["timestamp"].append(float(frame.timestamp))
        self._meta["K"].append(np.asarray(K, dtype=np.float64))
        self._meta["cam_to_world"].append(pose if valid else np.full((4, 4), np.nan))
        self._meta["pose_valid"].append(valid)
        for dataset in self._frame_datasets.values():
            dataset.resize(i + 1, axis=0)
        ds = self._frame_datasets
        ds["color"][i] = np.frombuffer(data, dtype=np.uint8) if self.color_encoding in ENCODED_COLOR else data
        chunk = frame.stored_depth
        if (chunk is not None and chunk.layout == self._depth_layout and chunk.filter_mask == 0
                and np.array_equal(chunk.values, stored_depth)):  # the same bytes as compressing it here would give
            ds["depth"].id.write_direct_chunk((i, 0, 0), chunk.data, 0)
        else:
            ds["depth"][i] = stored_depth
        if self.with_cnm:
            labels = cast(np.ndarray, plane).astype(ds["plane"].dtype)
            codes = encode_normals(cast(np.ndarray, normal), self.normal_bits)
            write_frame(ds["normal"], i, codes)
            if self._first is not None:  # scan scope: the planes the second pass replaces stay out of the shard
                self._first.add(i, {"depth": stored_depth, "normal": codes, "plane": labels,
                                    "plane_params": params.ravel(), "plane_normals": table.ravel()})
            else:
                write_frame(ds["plane"], i, labels)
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
        float32 (decoded), ``valid`` (H, W) bool (where that normal is defined, not 0), ``plane`` (H, W) int32,
        ``plane_params`` (P, 4) float64 (the first pass's planes, also after :meth:`rewrite_planes`)."""
        if not self.with_cnm or not 0 <= i < self.num_frames:
            raise InputError(f"read_back: frame {i} of a CNM writer with {self.num_frames} frames")
        first, ds = self._first, self._frame_datasets

        def stored(name: str) -> np.ndarray:
            return ds[name][i] if first is None else first.get(i, name, ds)

        codes = stored("normal")
        return {"frame_id": self._meta["frame_id"][i], "K": self._meta["K"][i],
                "cam_to_world": self._meta["cam_to_world"][i], "depth": depth_to_metres(stored("depth")),
                "normal": decode_normals(codes, self.normal_bits), "valid": codes[..., 0] != 0,
                "plane": stored("plane").astype(np.int32),
                "plane_params": stored("plane_params").reshape(-1, 4).astype(np.float64)}

    def rewrite_planes(self, i: int, *, plane: np.ndarray, plane_params: np.ndarray, plane_normals: np.ndarray,
                       stats: dict[str, float]) -> None:
        """Replace frame ``i``'s plane ids (H, W), plane_params (P, 4), plane_normals (P, 3) and the given
        stats (keys the frames already have), e.g. with the scan's plane ids after a first pass."""
        if not self.with_cnm or not 0 <= i < self.num_frames:
            raise InputError(f"rewrite_planes: frame {i} of a CNM writer with {self.num_frames} frames")
        check_array("plane", plane, shape=(self.height, self.width), dtype_kind="iu")
        if plane.size and (int(plane.min()) < 0 or int(plane.max()) > self._max_plane_id):
            raise InputError(f"plane: expected ids in [0, {self._max_plane_id}], got [{plane.min()}, {plane.max()}]")
        table, params = plane_rows(plane, plane_params, np.asarray(plane_normals).reshape(-1, 3))
        unknown = sorted(set(stats) - set(self._stats))
        if unknown:
            raise InputError(f"stats: unknown keys {unknown}, the frames have {list(self._stats)}")
        ds = self._frame_datasets
        if self._first is not None:
            self._first.mark_rewritten(i)
        write_frame(ds["plane"], i, plane.astype(ds["plane"].dtype))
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
        if self._first is not None:  # frames the second pass did not rewrite keep what add_frame gave
            ds = self._frame_datasets
            for i, plane, params, table in self._first.not_rewritten(self.num_frames):
                write_frame(ds["plane"], i, plane.astype(ds["plane"].dtype))
                ds["plane_params"][i] = params
                ds["plane_normals"][i] = table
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
        if self._first is not None:
            self._first.close()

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
