"""The second pass of ``build-cnm`` in scan scope: every frame written by the first pass gets the scan's
planes (associated across the frames, :mod:`cnmprep.geometry.planes.scan`, or segmented from a mesh,
:mod:`cnmprep.geometry.planes.mesh`), reconciled with its own depth and cleaned by PlaneRCNN's rules; its
CNM normals and statistics follow, and the scan's plane table is written at the commit.

Convention: plane parameters in a frame are camera-frame rows ``(n, d)`` with ``n . X = d``; the scan's table
holds world-frame rows ``n . X + d = 0`` (:class:`~cnmprep.geometry.planes.table.ScanPlaneTable`).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from cnmprep.errors import check_array
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.cnm import cnm_plane_normals, cnm_statistics
from cnmprep.geometry.planes import PlaneConfig, clean_labels
from cnmprep.geometry.planes.config import scaled_area_px, scaled_length_px
from cnmprep.geometry.planes.filling import fill_enclosed, fill_enclosed_inliers, fill_holes_along_rays
from cnmprep.geometry.planes.labelling import drop_specks, grow_into_boundaries
from cnmprep.geometry.planes.mesh import MeshPlanes
from cnmprep.geometry.planes.scan import ScanPlaneConfig, ScanPlanes

__all__ = ["PlaneTableBuilder", "apply_scan_planes", "mesh_frame_planes", "render_scan_planes", "rewrite_frame"]


class PlaneTableBuilder:
    """The plane table of a scan-scope shard being built: the scan planes, then the per-frame planes of frames
    without a pose (NaN rows: id S + j is the j-th plane of each such frame, S scan planes, no identity across
    frames, so that the ids stay within S + 254 however many such frames there are), and the frames each plane
    is labelled in."""

    def __init__(self, planes: np.ndarray, areas: np.ndarray) -> None:
        self.num_scan = len(planes)
        self.planes: list[np.ndarray] = list(planes)
        self.areas: list[float] = list(areas)
        self.seen: list[list[int]] = [[] for _ in range(self.num_scan)]
        self.fallback = 0

    @classmethod
    def of_mesh(cls, mesh: MeshPlanes) -> PlaneTableBuilder:
        return cls(mesh.table.planes, mesh.table.area_m2)

    def add_fallback(self, local: np.ndarray, own: np.ndarray, frame_id: int) -> tuple[np.ndarray, np.ndarray]:
        """A frame without a pose keeps its own planes (``local`` (H, W) ids 1..p, ``own`` (p', 4) camera-frame
        rows): its plane j takes id S + j (a NaN row of the table, added when no such frame had j planes yet).
        Returns the frame's ``(labels, params)``."""
        self.fallback += 1
        num_local = int(local.max()) if local.size else 0
        missing = self.num_scan + num_local - len(self.planes)
        if missing > 0:
            self.planes += [np.full(4, np.nan)] * missing
            self.areas += [np.nan] * missing
            self.seen += [[] for _ in range(missing)]
        lut = np.zeros(num_local + 1, dtype=np.int64)
        lut[1:] = np.arange(self.num_scan + 1, self.num_scan + num_local + 1)
        for pid in np.unique(local[local > 0]):
            self.seen[self.num_scan + int(pid) - 1].append(int(frame_id))
        labels = lut[local]
        params = np.zeros((self.num_scan + num_local, 4))
        if num_local:
            params[lut[1:] - 1] = own[:num_local]
        return labels, params

    def commit(self, writer: ShardWriter) -> None:
        writer.set_plane_table(np.asarray(self.planes, dtype=np.float64).reshape(-1, 4),
                               np.asarray(self.areas, dtype=np.float64), [np.asarray(x, dtype=np.int64)
                                                                           for x in self.seen])


def rewrite_frame(writer: ShardWriter, i: int, back: dict[str, Any], labels: np.ndarray, params: np.ndarray,
                  cnm_mode: str, coverage: bool = False) -> tuple[np.ndarray, float]:
    """Frame ``i``'s final planes (``labels`` (H, W), camera-frame ``params`` (P, 4)): CNM normals and statistics
    from the stored normals (``back``: :meth:`ShardWriter.read_back`), written with ``rewrite_planes`` (with
    ``coverage`` also the planar coverage). Returns the plane ids present (ascending, with 0) and the coverage."""
    normal, depth = back["normal"], back["depth"]
    valid = back["valid"] if "valid" in back else np.any(normal != 0, axis=-1)
    table_normals = cnm_plane_normals(normal, valid, labels, params, mode=cnm_mode)
    stats = cnm_statistics(normal, valid, labels, None, depth=depth, K=back["K"], params=params,
                           plane_normals=table_normals)
    ids = np.flatnonzero(np.bincount(labels.ravel()))  # np.unique of non-negative ids, without a sort
    rewritten = {"num_planes": float(np.count_nonzero(ids)), "plane_residual_m": stats["plane_residual_m"],
                 "cnm_local_angle_deg": stats["cnm_local_angle_deg"]}
    if coverage:
        rewritten["planar_coverage"] = stats["planar_coverage"]
    writer.rewrite_planes(i, plane=labels, plane_params=params, plane_normals=table_normals, stats=rewritten)
    return ids, float(stats["planar_coverage"])


def mesh_frame_planes(writer: ShardWriter, i: int, mesh: MeshPlanes, table: PlaneTableBuilder, pose_ok: bool,
                      cnm_mode: str, plane_config: PlaneConfig) -> float:
    """Frame ``i`` (just written) gets the mesh's planes rendered into it and reconciled with its depth
    (:meth:`~cnmprep.geometry.planes.mesh.MeshPlanes.label_frame`), then PlaneRCNN's cleaning; a frame without a
    pose keeps its own planes. Returns its planar coverage."""
    back = writer.read_back(i)
    if not pose_ok:
        labels, params = table.add_fallback(back["plane"], back["plane_params"], int(back["frame_id"]))
        return rewrite_frame(writer, i, back, labels, params, cnm_mode, coverage=True)[1]
    depth = back["depth"]
    labels = clean_labels(mesh.label_frame(depth, back["K"], back["cam_to_world"], plane_config), depth > 0,
                          plane_config)
    top = int(labels.max()) if labels.size else 0
    params = mesh.table.in_camera(back["cam_to_world"])[:top] if top else np.zeros((0, 4))
    ids, coverage = rewrite_frame(writer, i, back, labels, params, cnm_mode, coverage=True)
    for pid in ids[ids > 0]:
        table.seen[pid - 1].append(int(back["frame_id"]))
    return coverage


def _grow(labels: np.ndarray, depth: np.ndarray, normals: np.ndarray, K: np.ndarray, params: np.ndarray,
          config: ScanPlaneConfig, plane_config: PlaneConfig) -> np.ndarray:
    """The rendered planes grown into their boundary bands (``config.grow_px``, scaled with the image)."""
    if config.grow_px == 0:
        return labels
    reach = scaled_length_px(config.grow_px, depth.size)
    return grow_into_boundaries(labels, depth, K, params, plane_config, reach, normals, config.grow_angle_deg,
                                _front_sigmas(config))


def _clean(labels: np.ndarray, depth: np.ndarray, normals: np.ndarray, K: np.ndarray, params: np.ndarray,
           config: ScanPlaneConfig, plane_config: PlaneConfig) -> np.ndarray:
    """PlaneRCNN's cleaning of the rendered labels; a plane it drops is judged again on its extent
    (``config.clean_extent_px``: its labels and its inliers in the band the normal gate trimmed), and kept if that
    passes."""
    valid = depth > 0
    cleaned = clean_labels(labels, valid, plane_config)
    dropped = (labels > 0) & (cleaned == 0)
    if config.clean_extent_px == 0 or not dropped.any():
        return cleaned
    reach = scaled_length_px(config.clean_extent_px, depth.size)
    # the dropped planes, their extents and the windows that decide them lie in the dropped pixels' box grown by
    # twice the reach: the growth and the second cleaning run there, K's principal point moved with it
    h, w = labels.shape
    rows, cols = np.flatnonzero(dropped.any(axis=1)), np.flatnonzero(dropped.any(axis=0))
    r0, r1 = max(int(rows[0]) - 2 * reach, 0), min(int(rows[-1]) + 1 + 2 * reach, h)
    c0, c1 = max(int(cols[0]) - 2 * reach, 0), min(int(cols[-1]) + 1 + 2 * reach, w)
    box = (slice(r0, r1), slice(c0, c1))
    k = np.array(K, dtype=np.float64)
    k[0, 2] -= c0
    k[1, 2] -= r0
    near = cv2.dilate(dropped[box].view(np.uint8), np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)) > 0
    extent = grow_into_boundaries(labels[box], depth[box], k, params, plane_config, reach, normals[box],
                                  config.clean_extent_angle_deg, _front_sigmas(config), only=near)
    rescued = clean_labels(np.where(dropped[box], labels[box], 0), valid[box], plane_config, extent, labels.size)
    cleaned[box] = np.where(cleaned[box] > 0, cleaned[box], rescued)
    return cleaned


def _front_sigmas(config: ScanPlaneConfig) -> float | None:
    """The growths' bound on a grown pixel's height in front of its plane (``config.grow_front_sigmas``)."""
    return None if config.grow_front_sigmas < 0 else config.grow_front_sigmas


def _fill_holes(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray,
                params: np.ndarray, associate: ScanPlanes) -> np.ndarray:
    """The sensor holes along the rendered planes, by ray casting (``ScanPlaneConfig.hole_reach_px``)."""
    pose = np.asarray(cam_to_world, dtype=np.float64)

    def covers(points: np.ndarray, ids: np.ndarray) -> np.ndarray:
        return associate.covers(points @ pose[:3, :3].T + pose[:3, 3], ids)

    reach = scaled_length_px(associate.config.hole_reach_px, depth.size)
    return fill_holes_along_rays(labels, depth, K, params, covers, reach)


def render_scan_planes(associate: ScanPlanes, depth: np.ndarray, normals: np.ndarray, K: np.ndarray,
                       cam_to_world: np.ndarray, params: np.ndarray, kept: np.ndarray, segmented: bool,
                       plane_config: PlaneConfig) -> np.ndarray:
    """One frame's scan plane labels: the scan planes rendered into it and reconciled with its depth
    (:meth:`~cnmprep.geometry.planes.scan.ScanPlanes.label_frame`, after ``finish``); where none is rendered,
    ``kept``'s labels (the frame's own planes' filled sensor holes); the boundary bands, specks and sensor holes
    filled, each plane's small pieces dropped; then PlaneRCNN's cleaning, which judges a plane it would drop again
    on its extent (its labels and its inliers in the band the normal gate trimmed, ``ScanPlaneConfig.clean_extent_px``).

    Args:
        associate: the scan's finished :class:`~cnmprep.geometry.planes.scan.ScanPlanes`.
        depth: (H, W) float metres (0 = invalid); normals: (H, W, 3) float camera-frame unit local normals facing
            the camera (0 = undefined); K: (3, 3) intrinsics in pixels; cam_to_world: (4, 4) finite pose.
        params: (P, 4) float64 the scan planes in the camera frame, rows ``(n, d)`` with ``n . X = d``.
        kept: (H, W) int scan plane ids (0 = none) the pixels keep where no plane is rendered.
        segmented: whether the frame had planes of its own; if not (not a keyframe), sensor holes one scan plane
            encloses take it too.
        plane_config: the frames' noise model, inlier threshold and cleaning rules.
    Returns:
        (H, W) int scan plane ids, 0 = none.
    """
    config = associate.config
    rendered = associate.label_frame(depth, normals, K, cam_to_world)
    check_array("kept", kept, shape=tuple(rendered.shape), dtype_kind="iu")
    labels = np.where(rendered > 0, rendered, kept)
    labels = _grow(labels, depth, normals, K, params, config, plane_config)
    if config.fill_specks_px:
        small = scaled_area_px(config.fill_specks_px, depth.size)
        labels = fill_enclosed_inliers(labels, depth, K, params, plane_config, small)
    if config.hole_reach_px:
        labels = _fill_holes(labels, depth, K, cam_to_world, params, associate)
    if not segmented:
        labels = fill_enclosed(labels, depth > 0, small=0)
    if config.speck_min_px:
        labels = drop_specks(labels, scaled_area_px(config.speck_min_px, depth.size))
    return _clean(labels, depth, normals, K, params, config, plane_config)


def apply_scan_planes(writer: ShardWriter, associate: ScanPlanes, provisional: list[np.ndarray | None],
                      cnm_mode: str, plane_config: PlaneConfig) -> dict[str, Any]:
    """Second pass over the frames written: the scan planes are rendered into each frame and reconciled with its
    depth (:meth:`~cnmprep.geometry.planes.scan.ScanPlanes.label_frame`), PlaneRCNN's cleaning applies, plane
    parameters and CNM normals are the scan planes' (in the camera frame), the statistics follow. Frames without
    a pose keep their own planes, numbered after the scan planes (NaN rows of the table). Returns the record's
    counters and ``coverage``: each frame's planar coverage of the planes stored (also its ``planar_coverage``)."""
    scan_table, remap = associate.finish()
    table = PlaneTableBuilder(scan_table.planes, scan_table.area_m2)
    coverages = []
    for i, prov in enumerate(provisional):
        back = writer.read_back(i)
        local, normal, depth = back["plane"], back["normal"], back["depth"]
        if prov is None:  # no pose: the frame's own planes, appended to the table without a world plane
            labels, params = table.add_fallback(local, back["plane_params"], int(back["frame_id"]))
        else:
            valid = back["valid"]
            num_local = int(local.max()) if local.size else 0
            lut = np.zeros(num_local + 1, dtype=np.int64)
            lut[1:] = np.where(prov[1:] >= 0, remap[np.maximum(prov[1:], 0)], 0)
            params = scan_table.in_camera(back["cam_to_world"])
            labels = render_scan_planes(associate, depth, normal, back["K"], back["cam_to_world"], params,
                                        np.where(valid & (depth > 0), 0, lut[local]), num_local > 0, plane_config)
            top = int(labels.max()) if labels.size else 0
            params = params[:top] if top else np.zeros((0, 4))
        ids, coverage = rewrite_frame(writer, i, back, labels, params, cnm_mode, coverage=True)
        coverages.append(coverage)
        if prov is not None:
            for pid in ids[ids > 0]:
                table.seen[pid - 1].append(back["frame_id"])
    table.commit(writer)
    return {"scan_planes": len(scan_table), "plane_fallback_frames": table.fallback, "coverage": coverages}
