"""Per-frame QA panels, per-frame metrics, contact sheets, histograms and point clouds (numpy + OpenCV)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import open3d as o3d

from cnmprep.errors import DatasetError, InputError, check_array
from cnmprep.geometry.camera import backproject
from cnmprep.qa.colors import nice_range, normals_to_rgb, overlay_planes, plane_palette, scalar_to_rgb

LABEL_HEIGHT = 22
BAR_WIDTH = 64
FONT = cv2.FONT_HERSHEY_SIMPLEX
PANEL_TITLES = ("colour", "depth [m]", "local normals", "planes", "CNM", "angle CNM vs local [deg]")


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) float64 angle in degrees between two (H, W, 3) unit normal maps (NaN where either is zero)."""
    check_array("a", a, ndim=3, dtype_kind="f")
    check_array("b", b, shape=a.shape, dtype_kind="f")
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    ok = (na > 0.5) & (nb > 0.5)
    cos = np.sum(a * b, axis=-1) / np.where(ok, na * nb, 1.0)
    return np.where(ok, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), np.nan)


def frame_metrics(frame: dict[str, Any]) -> dict[str, float]:
    """Scalar QA metrics of one shard frame (as :meth:`cnmprep.formats.reader.Shard.read` returns it).

    Keys: ``valid_depth_fraction``, ``pose_valid`` (0/1) and, with CNM fields, ``planar_coverage``
    (fraction of pixels on a plane), ``num_planes``, ``plane_residual_m`` (mean |n . X - d| in metres over
    planar pixels, from the stored plane parameters; NaN without planes), ``normal_valid_fraction`` and
    ``cnm_local_angle_deg`` (mean angle between CNM and local normals over pixels where both exist).
    """
    depth = frame["depth"]
    check_array("depth", depth, ndim=2, dtype_kind="f")
    valid = depth > 0
    out = {"valid_depth_fraction": float(valid.mean()), "pose_valid": float(frame["pose_valid"])}
    if "plane" in frame:
        labels = frame["plane"]
        planar = (labels > 0) & valid
        params = np.asarray(frame["plane_params"], dtype=np.float64).reshape(-1, 4)
        out["planar_coverage"] = float((labels > 0).mean())
        out["num_planes"] = float(len(np.unique(labels[labels > 0])))
        residual = float("nan")
        if planar.any() and len(params) >= labels.max():
            pts = backproject(depth, frame["K"])[planar]
            p = params[labels[planar] - 1]
            residual = float(np.mean(np.abs(np.sum(pts * p[:, :3], axis=1) - p[:, 3])))
        out["plane_residual_m"] = residual
        out["normal_valid_fraction"] = float((np.linalg.norm(frame["normal"], axis=-1) > 0.5).mean())
        angle = angle_between_deg(frame["cnm"], frame["normal"])
        out["cnm_local_angle_deg"] = float(np.nanmean(angle)) if np.isfinite(angle).any() else float("nan")
    return out


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    strip = np.full((LABEL_HEIGHT, tile.shape[1], 3), 30, np.uint8)
    cv2.putText(strip, text, (4, LABEL_HEIGHT - 7), FONT, 0.45, (240, 240, 240), 1, cv2.LINE_AA)
    return np.concatenate([strip, tile], axis=0)


def scale_bar(height: int, vmin: float, vmax: float, ticks: int = 5) -> np.ndarray:
    """(height, BAR_WIDTH, 3) uint8 vertical TURBO colour bar from vmin (bottom) to vmax (top), with ticks."""
    if height < 20:
        raise InputError(f"scale bar height must be >= 20 px, got {height}")
    bar = np.full((height, BAR_WIDTH, 3), 255, np.uint8)
    margin = 8 if height >= 40 else 4
    ticks = max(2, min(ticks, height // 16))
    ramp = np.linspace(vmax, vmin, height - 2 * margin)[:, None].repeat(14, axis=1)
    bar[margin:height - margin, 4:18] = scalar_to_rgb(ramp, vmin, vmax)
    for k in range(ticks):
        frac = k / (ticks - 1)
        y = int(round(margin + frac * (height - 2 * margin - 1)))
        value = vmax - frac * (vmax - vmin)
        cv2.line(bar, (18, y), (22, y), (0, 0, 0), 1)
        text = f"{value:.1f}" if abs(vmax - vmin) < 20 else f"{value:.0f}"
        cv2.putText(bar, text, (24, min(max(y + 4, 10), height - 2)), FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    return bar


def _resize(img: np.ndarray, width: int, nearest: bool = False) -> np.ndarray:
    h, w = img.shape[:2]
    if w == width:
        return img
    height = max(1, int(round(h * width / w)))
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(img, (width, height), interpolation=interp)


def frame_panel(frame: dict[str, Any], tile_width: int = 320, depth_range: tuple[float, float] | None = None,
                angle_max_deg: float = 30.0) -> np.ndarray:
    """One QA panel: colour | depth + bar (m) | local normals | planes on colour | CNM | angle + bar (deg).

    Args:
        frame: a shard frame (:meth:`cnmprep.formats.reader.Shard.read`); without CNM fields the last four tiles
            show the invalid pattern with the label "no CNM".
        tile_width: width in pixels of each tile (tiles keep the frame's aspect ratio).
        depth_range: (vmin, vmax) metres of the depth colour map; default: rounded 1-99 % of this frame.
        angle_max_deg: top of the angle colour map (larger angles are clipped to it).
    Returns:
        (H', W', 3) uint8 RGB image.
    """
    color, depth = frame["color"], frame["depth"]
    check_array("color", color, ndim=3, dtype_kind="u")
    check_array("depth", depth, shape=color.shape[:2], dtype_kind="f")
    if tile_width < 32:
        raise InputError(f"tile_width must be >= 32 px, got {tile_width}")
    vmin, vmax = depth_range or nice_range(depth)
    valid = depth > 0
    tiles = [color, scalar_to_rgb(depth, vmin, vmax, valid)]
    has_cnm = "cnm" in frame
    if has_cnm:
        angle = angle_between_deg(frame["cnm"], frame["normal"])
        tiles += [normals_to_rgb(frame["normal"]), overlay_planes(color, frame["plane"]),
                  normals_to_rgb(frame["cnm"]), scalar_to_rgb(angle, 0.0, angle_max_deg, np.isfinite(angle))]
    else:
        tiles += [scalar_to_rgb(np.full(depth.shape, np.nan), 0.0, 1.0)] * 4
    titles = list(PANEL_TITLES) if has_cnm else [*PANEL_TITLES[:2], *(f"{t} (no CNM)" for t in PANEL_TITLES[2:])]
    # Plane ids and angles are resized without blending so small tiles keep exact ids and values.
    tiles = [_label(_resize(t, tile_width, nearest=i in (3, 5)), title)
             for i, (t, title) in enumerate(zip(tiles, titles))]
    th = tiles[0].shape[0]
    depth_bar = _label(scale_bar(th - LABEL_HEIGHT, vmin, vmax), "m")
    angle_bar = _label(scale_bar(th - LABEL_HEIGHT, 0.0, angle_max_deg), "deg")
    row = [tiles[0], tiles[1], depth_bar, *tiles[2:], angle_bar]
    sep = np.full((th, 2, 3), 255, np.uint8)
    parts = []
    for part in row:
        parts += [part, sep]
    panel = np.concatenate(parts[:-1], axis=1)
    title = f"frame {frame['frame_id']}" + ("" if frame["pose_valid"] else "  (INVALID POSE)")
    return _label(panel, title)


def contact_sheet(thumbnails: Sequence[np.ndarray], captions: Sequence[str], flagged: Sequence[bool],
                  columns: int = 6) -> np.ndarray:
    """Grid of equally sized (h, w, 3) uint8 thumbnails with captions; flagged ones framed in red."""
    if not thumbnails:
        raise InputError("contact sheet needs at least one thumbnail")
    if not len(thumbnails) == len(captions) == len(flagged):
        raise InputError(f"{len(thumbnails)} thumbnails, {len(captions)} captions, {len(flagged)} flags")
    h, w = thumbnails[0].shape[:2]
    pad = 4
    cell_h, cell_w = h + LABEL_HEIGHT + 2 * pad, w + 2 * pad
    rows = (len(thumbnails) + columns - 1) // columns
    cols = min(columns, len(thumbnails))
    sheet = np.full((rows * cell_h, cols * cell_w, 3), 255, np.uint8)
    for k, (thumb, cap, bad) in enumerate(zip(thumbnails, captions, flagged)):
        if thumb.shape[:2] != (h, w):
            raise InputError(f"thumbnail {k} has shape {thumb.shape}, expected {(h, w, 3)}")
        r, c = divmod(k, columns)
        y, x = r * cell_h, c * cell_w
        if bad:
            sheet[y:y + cell_h, x:x + cell_w] = (220, 30, 30)
        sheet[y + pad:y + pad + h + LABEL_HEIGHT, x + pad:x + pad + w] = _label(thumb, cap)
    return sheet


def write_histograms(metrics: Mapping[str, Sequence[float]], path: str | Path, title: str = "") -> Path:
    """Small histograms (one per metric, over frames) in one PNG, drawn with matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [k for k, v in metrics.items() if np.isfinite(np.asarray(v, dtype=float)).any()]
    if not names:
        raise InputError("no finite metric to plot")
    fig, axes = plt.subplots(1, len(names), figsize=(2.6 * len(names), 2.2), dpi=80, squeeze=False)
    for ax, name in zip(axes[0], names):
        v = np.asarray(metrics[name], dtype=float)
        ax.hist(v[np.isfinite(v)], bins=20, color="#3b6ea8")
        ax.set_title(name, fontsize=8)
        ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def frame_point_cloud(frame: dict[str, Any], color_by: str = "plane") -> o3d.geometry.PointCloud:
    """Points of a frame's valid depth, in the world frame (camera frame when the pose is invalid).

    ``color_by``: ``"plane"`` (plane palette; non-planar points grey), ``"cnm"`` (the normal colour
    mapping of :func:`~cnmprep.qa.colors.normals_to_rgb`) or ``"color"`` (the image). Point normals are the
    CNM rotated into the same frame, when present.
    """
    if color_by not in ("plane", "cnm", "color"):
        raise InputError(f"color_by must be 'plane', 'cnm' or 'color', got {color_by!r}")
    if color_by != "color" and "cnm" not in frame:
        raise DatasetError(None, f"frame {frame['frame_id']} has no CNM fields to colour points by {color_by}")
    depth = frame["depth"]
    valid = depth > 0
    pts = backproject(depth, frame["K"])[valid]
    rot, trans = np.eye(3), np.zeros(3)
    if frame["pose_valid"]:
        rot, trans = frame["pose"][:3, :3], frame["pose"][:3, 3]
    if color_by == "plane":
        labels = frame["plane"]
        palette = plane_palette(int(labels.max(initial=0))).copy()
        palette[0] = (160, 160, 160)
        rgb = palette[labels[valid]]
    elif color_by == "cnm":
        rgb = normals_to_rgb(frame["cnm"])[valid]
    else:
        rgb = frame["color"][valid]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts @ rot.T + trans))
    pcd.colors = o3d.utility.Vector3dVector(rgb.astype(np.float64) / 255.0)
    if "cnm" in frame:
        pcd.normals = o3d.utility.Vector3dVector(frame["cnm"][valid].astype(np.float64) @ rot.T)
    return pcd


def scan_plane_cloud(shard, max_frames: int = 50, step: int = 4) -> o3d.geometry.PointCloud:
    """The scan planes of a scan-scope shard as one coloured point cloud in the world frame: the planar pixels
    (every ``step``-th in both directions) of up to ``max_frames`` evenly spaced frames with a valid pose, each
    point snapped onto its scan plane (``/planes``) and coloured with that id's palette colour (the colour the
    panels and the contact sheet give the id); point normals are the planes'.

    Args:
        shard: an open :class:`~cnmprep.formats.reader.Shard` with ``plane_scope == "scan"``.
    """
    if getattr(shard, "planes", None) is None:
        raise InputError(f"{shard.path}: not a scan-scope shard (no plane table)")
    if max_frames < 1 or step < 1:
        raise InputError(f"max_frames and step must be >= 1, got {max_frames}, {step}")
    planes = shard.planes
    palette = plane_palette(len(planes))
    positions = [i for i in np.flatnonzero(shard.pose_valid)]
    positions = positions[::max(1, -(-len(positions) // max_frames))]
    pts_all, ids_all = [], []
    for i in positions:
        fr = shard.read(int(i), fields=["depth", "plane"])
        depth, labels = fr["depth"][::step, ::step], fr["plane"][::step, ::step]
        K = fr["K"].copy()
        K[:2] /= step
        K[:2, 2] = (fr["K"][:2, 2] + 0.5) / step - 0.5
        keep = (depth > 0) & (labels > 0)
        keep &= np.all(np.isfinite(planes[np.maximum(labels, 1) - 1]), axis=-1)
        world = backproject(depth, K)[keep] @ fr["pose"][:3, :3].T + fr["pose"][:3, 3]
        ids = labels[keep]
        n, d = planes[ids - 1, :3], planes[ids - 1, 3]
        pts_all.append(world - (np.einsum("ij,ij->i", world, n) + d)[:, None] * n)
        ids_all.append(ids)
    pts = np.concatenate(pts_all) if pts_all else np.zeros((0, 3))
    ids = np.concatenate(ids_all) if ids_all else np.zeros(0, np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(palette[ids].astype(np.float64) / 255.0)
    pcd.normals = o3d.utility.Vector3dVector(planes[ids - 1, :3] if len(ids) else np.zeros((0, 3)))
    return pcd
