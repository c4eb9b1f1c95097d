"""Export shards to other tools' layouts: SimpleRecon's ScanNet layout and its tuple files.

One job per shard writes ``<out>/<subfolder>/<scan>/`` (see :mod:`cnmprep.datasets.simplerecon` for the
layout) into a temporary folder beside it and renames it when complete, so a scan folder under its final
name is always whole; a marker ``.cnmprep-export.json`` inside it records the settings and the shard's
sha256, and a re-run skips scans whose marker matches (``overwrite`` redoes them).

Colour: a shard that stores JPEG (``color_encoding`` "jpeg") gives its stored bytes to
``frame-%06d.color.jpg`` untouched, so the export is bit-exact; colour stored losslessly is encoded as JPEG
at ``jpeg_quality`` (the layout names a ``.jpg``), and the optional precached ``.color.512.png`` /
``.color.640.png`` are lossless. Depth is written as uint16 millimetres (the shard's own units: exact), poses as
``%.17g`` text (exact; an invalid pose as ``-inf``, as ScanNet's export writes lost tracking).

The frame ids are the shard's (the source's) ids, so ``numColorFrames`` is the largest id + 1 (the id range
SimpleRecon scans when it has to compute ``valid_frames.txt``), and ``valid_frames.txt`` lists the frames with
a valid pose, each with its distance in ids to the previous listed one minus one (SimpleRecon's
``dist_to_last_valid``).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cnmprep.datasets.imageio import depth_to_mm, write_color, write_u16_png
from cnmprep.datasets.simplerecon import (
    INTRINSIC_DIR,
    INTRINSIC_FILES,
    SENSOR_DIR,
    SUBFOLDERS,
    TUPLES_DIR,
    VALID_FRAMES,
    check_name,
    frame_stem,
    tuple_line,
)
from cnmprep.errors import DatasetError, InputError, ShardError
from cnmprep.files import atomic_write_text, file_sha256, stale_temporaries
from cnmprep.formats.reader import open_shard
from cnmprep.names import path_under
from cnmprep.resize import resize_color, resize_depth

__all__ = ["FORMATS", "LAYOUT_VERSION", "MARKER", "PRECACHE", "export_is_done", "export_job", "export_job_overwrite",
           "export_simplerecon_scan", "ExportConfig", "ExportTask", "intrinsic_text", "metadata_text", "TupleSummary",
           "valid_frames_text", "write_tuples"]

FORMATS = ("simplerecon",)
MARKER = ".cnmprep-export.json"
#: Precached files SimpleRecon looks for: suffix -> (kind, (width, height)).
PRECACHE = {"color.512.png": ("color", (512, 384)), "color.640.png": ("color", (640, 480)),
            "depth.256.png": ("depth", (256, 192))}


@dataclass(frozen=True)
class ExportConfig:
    """Settings of an export (saved in each scan's marker).

    Attributes:
        format: ``"simplerecon"``.
        subfolder: ``"scans"`` (train and val scans) or ``"scans_test"`` (SimpleRecon's test split folder).
        precache: also write the precached ``frame-%06d.color.512.png``, ``.color.640.png`` and ``.depth.256.png``.
        jpeg_quality: JPEG quality of colour that has to be encoded (shards storing colour losslessly).
    """

    format: str = "simplerecon"
    subfolder: str = "scans"
    precache: bool = False
    jpeg_quality: int = 95

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise InputError(f"format: expected one of {FORMATS}, got {self.format!r}")
        if self.subfolder not in SUBFOLDERS:
            raise InputError(f"subfolder: expected one of {SUBFOLDERS}, got {self.subfolder!r}")
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise InputError(f"jpeg_quality: expected an int in 1..100, got {self.jpeg_quality!r}")


@dataclass
class ExportTask:
    """One shard to export (picklable)."""

    scan: str
    source: str
    out_dir: str
    config: ExportConfig = field(default_factory=ExportConfig)

    @property
    def scan_dir(self) -> Path:
        return path_under(self.out_dir, self.config.subfolder, self.scan)


def _number(value: float) -> str:
    return repr(float(value))


def _matrix_text(matrix: np.ndarray) -> str:
    """A matrix as ``%.17g`` text, one row a line (exact)."""
    return "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in matrix)


def _pose_text(pose: np.ndarray) -> str:
    """4x4 camera-to-world as ``%.17g`` text (exact); an invalid pose as ``-inf`` everywhere (ScanNet's lost
    tracking)."""
    return _matrix_text(pose if np.all(np.isfinite(pose)) else np.full((4, 4), -np.inf))


def metadata_text(scan: str, K: np.ndarray, size: tuple[int, int], num_frames: int) -> str:
    """The ``<scan>.txt`` of an exported scan: one camera (colour = depth = the shard's), ``key = value`` lines.

    ``num_frames`` is written as ``numColorFrames`` and ``numDepthFrames`` (the frame-id range).
    """
    w, h = size
    lines = {"colorHeight": h, "colorWidth": w, "depthHeight": h, "depthWidth": w,
             "fx_color": _number(K[0, 0]), "fx_depth": _number(K[0, 0]), "fy_color": _number(K[1, 1]),
             "fy_depth": _number(K[1, 1]), "mx_color": _number(K[0, 2]), "mx_depth": _number(K[0, 2]),
             "my_color": _number(K[1, 2]), "my_depth": _number(K[1, 2]), "numColorFrames": num_frames,
             "numDepthFrames": num_frames, "sceneType": "cnmprep export"}
    return "".join(f"{k} = {v}\n" for k, v in lines.items())


def intrinsic_text(K: np.ndarray) -> str:
    """``intrinsic/intrinsic_depth.txt`` (and ``intrinsic_color.txt``: the same camera) of an exported scan: the
    4x4 homogeneous intrinsics as ``%.17g`` text, as ScanNet's export writes them and SimpleRecon reads them."""
    full = np.eye(4)
    full[:3, :3] = np.asarray(K, dtype=np.float64)
    return _matrix_text(full)


def valid_frames_text(scan: str, frame_ids: np.ndarray, pose_valid: np.ndarray) -> str:
    """``valid_frames.txt``: ``scan %06d dist_to_last_valid`` for each frame with a valid pose, in id order."""
    out, last = [], -1
    for fid, ok in sorted(zip(frame_ids.tolist(), pose_valid.tolist())):
        if ok:
            out.append(f"{scan} {fid:06d} {fid - last - 1}\n")
            last = fid
    return "".join(out)


LAYOUT_VERSION = 2
"""Version of what an export writes (2: with ``intrinsic/``); an export of another version is redone on a re-run."""


def _marker_settings(task: ExportTask, sha256: str) -> dict[str, Any]:
    return {"config": asdict(task.config), "shard_sha256": sha256, "layout_version": LAYOUT_VERSION}


def export_is_done(task: ExportTask, sha256: str | None = None) -> bool:
    """True if ``task.scan_dir`` holds a complete export of the same shard (sha256) with the same settings."""
    marker = task.scan_dir / MARKER
    try:
        data = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    sha256 = sha256 or file_sha256(task.source)
    return data.get("settings") == _marker_settings(task, sha256)


def _remove_stale_folders(final: Path) -> None:
    """The temporary and set-aside folders (``.<scan>.<host>.<pid>.tmp`` / ``.old``) of exports of this scan
    killed on this host: their processes are gone, so nothing will rename or remove them."""
    for marker in (".tmp", ".old"):
        for path in stale_temporaries(final, marker):
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)


def _write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)


def export_simplerecon_scan(task: ExportTask, overwrite: bool = False) -> dict[str, Any]:
    """Write one shard as ``<out>/<subfolder>/<scan>/`` of SimpleRecon's layout (atomically, see the module).

    Returns:
        ``{"scan", "status": "ok" | "skipped", "frames", "invalid_poses", "seconds", "file"}``.
    Raises:
        ShardError: the shard cannot be read, or its frames do not share one camera (the layout has one
            intrinsics per scan); DatasetError: the scan name breaks the scan-name rule (cnmprep.names).
    """
    if not isinstance(task, ExportTask):
        raise InputError(f"task: expected an ExportTask, got {type(task).__name__}")
    start = time.perf_counter()
    shard = open_shard(task.source)
    try:  # the checks before the export proper close the shard when they refuse it
        scan = check_name(shard.scan, "scan name", task.source)
        if scan != task.scan:
            raise ShardError(task.source, f"holds scan {scan!r}, the task says {task.scan!r}")
        sha256 = file_sha256(task.source)
        final = task.scan_dir
        if not overwrite and export_is_done(task, sha256):
            shard.close()
            return {"scan": scan, "status": "skipped", "frames": len(shard), "seconds": time.perf_counter() - start,
                    "file": str(final)}
        K = shard.K
        if len(K) and not np.allclose(K, K[0], rtol=0, atol=1e-9):
            raise ShardError(task.source, "frames have different intrinsics; SimpleRecon's layout has one camera "
                                          "per scan")
        final.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_folders(final)
        tmp = final.with_name(f".{scan}.{socket.gethostname()}.{os.getpid()}.tmp")
        if tmp.exists():
            shutil.rmtree(tmp)
        sensor = tmp / SENSOR_DIR
        sensor.mkdir(parents=True)
    except BaseException:
        shard.close()
        raise
    cfg = task.config
    try:
        for i in range(len(shard)):
            fid = int(shard.frame_ids[i])
            stem = sensor / frame_stem(fid)
            fr = shard.read(i, fields=("depth",) if shard.color_encoding == "jpeg" and not cfg.precache
                            else ("depth", "color"))
            if shard.color_encoding == "jpeg":
                _write_bytes(Path(f"{stem}.color.jpg"), shard.color_jpeg(i))  # the stored bytes, untouched
            else:
                write_color(f"{stem}.color.jpg", fr["color"], cfg.jpeg_quality)
            write_u16_png(f"{stem}.depth.png", depth_to_mm(fr["depth"]))
            Path(f"{stem}.pose.txt").write_text(_pose_text(shard.cam_to_world[i]))
            if cfg.precache:
                for suffix, (kind, size) in PRECACHE.items():
                    if kind == "color":
                        write_color(f"{stem}.{suffix}", resize_color(fr["color"], size))
                    else:
                        write_u16_png(f"{stem}.{suffix}", depth_to_mm(resize_depth(fr["depth"], size, "nearest")))
        id_range = int(shard.frame_ids.max()) + 1 if len(shard) else 0
        (tmp / f"{scan}.txt").write_text(metadata_text(scan, K[0], (shard.width, shard.height), id_range))
        (tmp / INTRINSIC_DIR).mkdir()
        for name in INTRINSIC_FILES:  # SimpleRecon reads the depth camera's from here, not from <scan>.txt
            (tmp / INTRINSIC_DIR / name).write_text(intrinsic_text(K[0]))
        (tmp / VALID_FRAMES).write_text(valid_frames_text(scan, shard.frame_ids, shard.pose_valid))
        record = {"settings": _marker_settings(task, sha256), "scan": scan, "shard": str(task.source),
                  "frames": len(shard), "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        (tmp / MARKER).write_text(json.dumps(record, indent=2, sort_keys=True))
        invalid = int((~shard.pose_valid).sum())
        frames = len(shard)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        shard.close()
    if final.exists():  # replace: the old folder goes aside first, so a crash leaves one whole folder
        old = final.with_name(f".{scan}.{socket.gethostname()}.{os.getpid()}.old")
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)
    return {"scan": scan, "status": "ok", "frames": frames, "invalid_poses": invalid,
            "seconds": time.perf_counter() - start, "file": str(final)}


def export_job(task: ExportTask) -> dict[str, Any]:
    """Job function for :func:`pipelines.runner.run_scan_tasks` (resumes: a matching export is skipped)."""
    return export_simplerecon_scan(task, overwrite=False)


def export_job_overwrite(task: ExportTask) -> dict[str, Any]:
    """Job function that re-exports even a complete, matching scan folder."""
    return export_simplerecon_scan(task, overwrite=True)


@dataclass
class TupleSummary:
    """What writing a tuple file did: ``written`` tuples, ``skipped`` (scan not exported) per scan."""

    path: Path
    written: int = 0
    skipped: dict[str, int] = field(default_factory=dict)


def write_tuples(windows: str | Path, out_dir: str | Path, name: str, exported_scans: set[str]) -> TupleSummary:
    """Write ``<out_dir>/tuples/<name>.txt`` from a windows file: one line per window, the scan, then the
    reference id and the source ids ordered by pose distance to the reference (the window's ``motion``;
    ties keep the window's order), as SimpleRecon's tuple files.

    Windows of scans not in ``exported_scans`` are skipped and counted. Written atomically.
    Raises DatasetError naming the windows file and line for a malformed window or a scan name that is not a
    plain name; InputError for a bad ``name``.
    """
    from cnmprep.windows import iter_window_records

    check_name(name, "tuple file name")
    lines = []
    summary = TupleSummary(path=path_under(out_dir, TUPLES_DIR, f"{name}.txt"))
    for number, record in iter_window_records(windows):
        scan = record["scan"]
        if not isinstance(scan, str):
            raise DatasetError(windows, f"line {number}: 'scan' must be a string, got {scan!r}")
        check_name(scan, f"line {number}: scan name", windows)
        if scan not in exported_scans:
            summary.skipped[scan] = summary.skipped.get(scan, 0) + 1
            continue
        sources = list(record["sources"])
        motion = record.get("motion")
        if isinstance(motion, list) and len(motion) == len(sources) and all(
                isinstance(m, int | float) for m in motion):
            sources = [s for _, _, s in sorted(zip(motion, range(len(sources)), sources))]
        lines.append(tuple_line(scan, [record["ref"], *sources]) + "\n")
    summary.path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(summary.path, "".join(lines))
    summary.written = len(lines)
    return summary
