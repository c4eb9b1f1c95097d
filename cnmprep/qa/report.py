"""The QA report of a set of shards: per-frame panels, per-scan statistics and pages, one index page.

Layout under the report folder::

    index.html                 every scan, sortable summary table, contact-sheet thumbnails
    report.json                the QaConfig and the summary of every scan
    <scan>/index.html          flagged frames first, statistics, histograms, contact sheet, panels
    <scan>/stats.json          per-frame metrics, flags, the QaConfig and the shard's size and mtime
    <scan>/frame_<id>.png      one panel per sampled frame
    <scan>/contact_sheet.jpg, <scan>/histograms.png (sampled frames), <scan>/histograms_all.png (the
    shard's own per-frame statistics over all frames, when it has any), <scan>/points_<id>.ply (``ply_frames``),
    <scan>/scan_planes.ply (with ``ply_frames``, for a scan-scope shard: its planes, coloured by id)

A scan whose ``stats.json`` records the same config and the same shard file (size, mtime) is skipped on a
re-run; ``overwrite=True`` recomputes it.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import open3d as o3d

from cnmprep.errors import DatasetError, InputError
from cnmprep.files import atomic_replace, atomic_write_text, remove_stale_temporaries, temporary_path
from cnmprep.formats.manifest import list_shards
from cnmprep.formats.reader import open_shard
from cnmprep.names import path_under
from cnmprep.qa.colors import nice_range, normals_to_rgb, overlay_planes
from cnmprep.qa.html import index_html, scan_html
from cnmprep.qa.panels import (
    contact_sheet,
    frame_metrics,
    frame_panel,
    frame_point_cloud,
    scan_plane_cloud,
    write_histograms,
)


@dataclass
class QaConfig:
    """Settings of a QA report (saved in ``report.json`` and every ``stats.json``).

    Attributes:
        every: sample every K-th frame of each shard.
        max_frames: at most this many sampled frames per shard (None = all), spread evenly.
        tile_width: width in pixels of each tile of a panel.
        thumb_width: width of a contact-sheet thumbnail.
        angle_max_deg: top of the angle colour map.
        ply_frames: frame ids whose point clouds are written (when the shard holds them).
        ply_color: colouring of the point clouds, ``"plane"`` or ``"cnm"``.
        coverage_tolerance: a frame is flagged when its planar coverage differs from the scan's median by
            more than this (absolute fraction).
        min_valid_depth: a frame is flagged when its fraction of valid depth is below this.
    """

    every: int = 1
    max_frames: int | None = None
    tile_width: int = 320
    thumb_width: int = 160
    angle_max_deg: float = 30.0
    ply_frames: tuple[int, ...] = field(default_factory=tuple)
    ply_color: str = "plane"
    coverage_tolerance: float = 0.25
    min_valid_depth: float = 0.5

    def __post_init__(self) -> None:
        if self.every < 1:
            raise InputError(f"every must be >= 1, got {self.every}")
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError(f"max_frames must be >= 1 or None, got {self.max_frames}")
        if self.tile_width < 32 or self.thumb_width < 32:
            raise InputError(f"tile and thumbnail widths must be >= 32 px, got {self.tile_width}, {self.thumb_width}")
        if self.ply_color not in ("plane", "cnm"):
            raise InputError(f"ply_color must be 'plane' or 'cnm', got {self.ply_color!r}")
        if not self.angle_max_deg > 0:
            raise InputError(f"angle_max_deg must be > 0, got {self.angle_max_deg}")
        self.ply_frames = tuple(int(f) for f in self.ply_frames)


def sample_positions(num_frames: int, every: int, max_frames: int | None) -> list[int]:
    """Positions 0, every, 2 every, ...; thinned evenly to ``max_frames`` (first and last kept)."""
    positions = list(range(0, num_frames, every))
    if max_frames is not None and len(positions) > max_frames:
        pick = np.unique(np.round(np.linspace(0, len(positions) - 1, max_frames)).astype(int))
        positions = [positions[k] for k in pick]
    return positions


def flag_frames(metrics: list[dict[str, float]], config: QaConfig) -> list[list[str]]:
    """Reasons to look at each frame: invalid pose, little valid depth, no planes, coverage off median."""
    coverages = np.array([m.get("planar_coverage", np.nan) for m in metrics], dtype=float)
    median = float(np.nanmedian(coverages)) if np.isfinite(coverages).any() else float("nan")
    flags = []
    for m, cov in zip(metrics, coverages):
        reasons = []
        if not m["pose_valid"]:
            reasons.append("invalid pose")
        if m["valid_depth_fraction"] < config.min_valid_depth:
            reasons.append(f"valid depth {m['valid_depth_fraction']:.0%}")
        if "num_planes" in m and m["num_planes"] == 0:
            reasons.append("no planes found")
        elif np.isfinite(cov) and abs(cov - median) > config.coverage_tolerance:
            reasons.append(f"planar coverage {cov:.0%} vs median {median:.0%}")
        flags.append(reasons)
    return flags


def frame_thumbnail(frame: dict[str, Any], width: int) -> np.ndarray:
    """A frame's contact-sheet cell: colour, CNM (black without one) and, for a CNM shard, the planes in
    their fixed palette colours (so a scan-scope plane has one colour on the whole sheet), side by side.

    Args:
        frame: a :meth:`~cnmprep.formats.reader.Shard.read` result (``color`` (H, W, 3) uint8; ``cnm`` and
            ``plane`` when the shard has them).
        width: width of each tile in pixels (the height keeps the frame's aspect ratio).
    Returns:
        (h, 2 width or 3 width, 3) uint8 RGB.
    """
    if isinstance(width, bool) or not isinstance(width, int) or width < 8:
        raise InputError(f"width: expected an integer >= 8 pixels, got {width!r}")
    height = int(round(frame["color"].shape[0] * width / frame["color"].shape[1]))
    color = cv2.resize(frame["color"], (width, height), interpolation=cv2.INTER_AREA)
    cnm = normals_to_rgb(frame["cnm"]) if "cnm" in frame else np.zeros_like(frame["color"])
    tiles = [color, cv2.resize(cnm, (width, height), interpolation=cv2.INTER_NEAREST)]
    if "plane" in frame:
        tiles.append(overlay_planes(color, _nearest(frame["plane"], height, width)))
    return np.concatenate(tiles, axis=1)


def _nearest(labels: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W) integer ids sampled at the nearest source pixel of each (height, width) thumbnail pixel."""
    rows = np.minimum((np.arange(height) + 0.5) * labels.shape[0] / height, labels.shape[0] - 1).astype(np.intp)
    cols = np.minimum((np.arange(width) + 0.5) * labels.shape[1] / width, labels.shape[1] - 1).astype(np.intp)
    return labels[np.ix_(rows, cols)]


def _write_png(path: Path, rgb: np.ndarray, ext: str = ".png") -> None:
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, 88] if ext == ".jpg" else [])
    if not ok:
        raise DatasetError(path, "image encoding failed")
    remove_stale_temporaries(path)
    tmp = temporary_path(path)
    try:
        tmp.write_bytes(buf.tobytes())
        atomic_replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _shard_identity(path: Path) -> dict[str, Any]:
    st = path.stat()
    return {"path": str(path.resolve()), "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


def _summary_of(scan: str, stats: dict[str, Any]) -> dict[str, Any]:
    frames = stats["frames"]

    def mean(key: str) -> float | None:
        v = np.array([f["metrics"].get(key, np.nan) for f in frames], dtype=float)
        return round(float(np.nanmean(v)), 4) if np.isfinite(v).any() else None

    residual = mean("plane_residual_m")
    return {"scan": scan, "dataset": stats["dataset"], "frames": stats["num_frames"], "sampled": len(frames),
            "invalid_poses": stats["invalid_poses"], "flagged": sum(bool(f["flags"]) for f in frames),
            "has_cnm": stats["has_cnm"], "planar_coverage": mean("planar_coverage"),
            "planes_per_frame": mean("num_planes"), "valid_depth": mean("valid_depth_fraction"),
            "plane_residual_mm": None if residual is None else round(1000 * residual, 2),
            "cnm_local_angle_deg": mean("cnm_local_angle_deg"),
            "thumbnail": f"{scan}/contact_sheet.jpg", "page": f"{scan}/index.html"}


def build_scan_report(shard_path: str | Path, out_dir: str | Path, config: QaConfig | None = None,
                      overwrite: bool = False, strict_ply: bool = True) -> dict[str, Any]:
    """Write the QA pages of one shard into ``out_dir/<scan>/`` and return its summary row.

    ``config.ply_frames`` ids the shard does not hold raise :class:`InputError` when ``strict_ply``, else
    are ignored (a report over several scans writes each id where it exists).

    The summary has ``scan``, ``frames``, ``sampled``, ``invalid_poses``, ``flagged``, means of the
    metrics of :func:`~cnmprep.qa.panels.frame_metrics`, ``status`` ("ok" or "skipped") and ``seconds``.
    """
    config = config or QaConfig()
    start = time.perf_counter()
    shard_path = Path(shard_path)
    shard = open_shard(shard_path)
    scan_dir = path_under(out_dir, shard.scan)  # the shard checked its scan name; this checks the path
    stats_path = scan_dir / "stats.json"
    identity = _shard_identity(shard_path)
    if not overwrite and stats_path.is_file():
        try:
            old = json.loads(stats_path.read_text())
        except json.JSONDecodeError:
            old = {}
        if old.get("config") == json.loads(json.dumps(asdict(config))) and old.get("shard") == identity:
            shard.close()
            return {**_summary_of(shard.scan, old), "status": "skipped", "seconds": 0.0}
    scan_dir.mkdir(parents=True, exist_ok=True)
    positions = sample_positions(len(shard), config.every, config.max_frames)
    ply_positions = {}
    for fid in config.ply_frames:
        try:
            ply_positions[shard.index_of(fid)] = fid
        except KeyError:
            if not strict_ply:
                continue
            raise InputError(f"{shard_path}: --ply frame {fid} is not in the shard "
                             f"(ids {shard.frame_ids[:3].tolist()}...)") from None
    valid_depth = [shard.read(i, fields=("depth",))["depth"] for i in positions[:: max(1, len(positions) // 8)]]
    depth_range = nice_range(np.concatenate([d.ravel() for d in valid_depth]))
    frames, thumbs = [], []
    for i in positions:
        fr = shard.read(i)
        metrics = frame_metrics(fr)
        panel = frame_panel(fr, config.tile_width, depth_range, config.angle_max_deg)
        name = f"frame_{fr['frame_id']:06d}.png"
        _write_png(scan_dir / name, panel)
        thumbs.append(frame_thumbnail(fr, config.thumb_width))
        frames.append({"position": i, "frame_id": fr["frame_id"], "panel": name, "metrics": metrics})
    for f, reasons in zip(frames, flag_frames([f["metrics"] for f in frames], config)):
        f["flags"] = reasons
    for pos, fid in ply_positions.items():
        pcd = frame_point_cloud(shard.read(pos), config.ply_color if shard.has_cnm else "color")
        ply = scan_dir / f"points_{fid:06d}.ply"
        tmp = ply.with_name(f".{ply.stem}.{os.getpid()}.tmp.ply")
        if not o3d.io.write_point_cloud(tmp, pcd, write_ascii=False):
            raise DatasetError(ply, "Open3D could not write the point cloud")
        atomic_replace(tmp, ply)
    scan_ply = []
    if ply_positions and getattr(shard, "plane_scope", "frame") == "scan":  # the scan's planes in one cloud
        ply = scan_dir / "scan_planes.ply"
        tmp = ply.with_name(f".{ply.stem}.{os.getpid()}.tmp.ply")
        if not o3d.io.write_point_cloud(tmp, scan_plane_cloud(shard), write_ascii=False):
            raise DatasetError(ply, "Open3D could not write the point cloud")
        atomic_replace(tmp, ply)
        scan_ply.append(ply.name)
    _write_png(scan_dir / "contact_sheet.jpg",
               contact_sheet(thumbs, [f"frame {f['frame_id']}" for f in frames], [bool(f["flags"]) for f in frames]),
               ext=".jpg")
    metric_names = ["valid_depth_fraction", "planar_coverage", "num_planes", "plane_residual_m", "cnm_local_angle_deg"]
    series = {k: [f["metrics"].get(k, np.nan) for f in frames] for k in metric_names if k in frames[0]["metrics"]}
    write_histograms(series, scan_dir / "histograms.png", title=f"{shard.scan}: {len(frames)} sampled frames")
    all_frames = {k: v for k, v in shard.stats.items() if np.isfinite(v).any()}
    if all_frames:  # the CNM builder's per-frame statistics cover every frame, not only the sampled ones
        write_histograms(all_frames, scan_dir / "histograms_all.png",
                         title=f"{shard.scan}: shard statistics over all {len(shard)} frames")
    stats = {"scan": shard.scan, "dataset": shard.dataset, "num_frames": len(shard),
             "invalid_poses": int((~shard.pose_valid).sum()), "has_cnm": shard.has_cnm, "depth_range_m": depth_range,
             "frames": frames, "config": asdict(config), "shard": identity,
             "ply": [f"points_{fid:06d}.ply" for fid in ply_positions.values()] + scan_ply,
             "histograms_all": bool(all_frames),
             "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    summary = _summary_of(shard.scan, stats)
    atomic_write_text(scan_dir / "index.html", scan_html(stats, summary))
    atomic_write_text(stats_path, json.dumps(stats, indent=1, default=float))
    shard.close()
    return {**summary, "status": "ok", "seconds": round(time.perf_counter() - start, 2)}


def build_report(sources: Sequence[str | Path], out_dir: str | Path, config: QaConfig | None = None,
                 overwrite: bool = False, on_scan=None) -> dict[str, Any]:
    """QA report of every shard named by ``sources`` (``.h5`` files or folders of them) in ``out_dir``.

    A shard that fails is recorded with ``status`` "failed" and its error line, and the others go on;
    ``on_scan(row)`` is called after each shard. Returns ``{"config", "scans": [rows], "index": path}``.
    """
    config = config or QaConfig()
    out_dir = Path(out_dir)
    shards = list_shards(sources)
    if not shards:
        raise InputError(f"no shards found in {[str(s) for s in sources]}")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for path in shards:
        try:
            row = build_scan_report(path, out_dir, config, overwrite=overwrite, strict_ply=len(shards) == 1)
        except (DatasetError, InputError) as exc:
            row = {"scan": path.stem, "status": "failed", "error": str(exc)}
        rows.append(row)
        if on_scan is not None:
            on_scan(row)
    report = {"config": asdict(config), "scans": rows, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    atomic_write_text(out_dir / "report.json", json.dumps(report, indent=1, default=float))
    atomic_write_text(out_dir / "index.html", index_html(rows))
    return {**report, "index": str(out_dir / "index.html")}
