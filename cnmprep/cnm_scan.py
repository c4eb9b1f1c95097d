"""The second pass of ``build-cnm`` in scan scope: every frame written by the first pass gets the scan's
planes (associated across the frames, :mod:`cnmprep.geometry.planes.scan`, or segmented from a mesh,
:mod:`cnmprep.geometry.planes.mesh`), reconciled with its own depth and cleaned by PlaneRCNN's rules; its
CNM normals and statistics follow, and the scan's plane table is written at the commit.

Convention: plane parameters in a frame are camera-frame rows ``(n, d)`` with ``n . X = d``; the scan's table
holds world-frame rows ``n . X + d = 0`` (:class:`~cnmprep.geometry.planes.table.ScanPlaneTable`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.cnm import cnm_plane_normals, cnm_statistics
from cnmprep.geometry.planes import PlaneConfig, clean_labels
from cnmprep.geometry.planes.config import scaled_area_px, scaled_length_px
from cnmprep.geometry.planes.filling import fill_enclosed, fill_enclosed_inliers, fill_holes_along_rays
from cnmprep.geometry.planes.labelling import drop_specks, grow_into_boundaries
from cnmprep.geometry.planes.mesh import MeshPlanes
from cnmprep.geometry.planes.scan import ScanPlaneConfig, ScanPlanes

__all__ = ["PlaneTableBuilder", "apply_scan_planes", "mesh_frame_planes", "rewrite_frame"]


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
    front = None if config.grow_front_sigmas < 0 else config.grow_front_sigmas
    return grow_into_boundaries(labels, depth, K, params, plane_config, reach, normals, config.grow_angle_deg, front)


def _fill_holes(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray,
                params: np.ndarray, associate: ScanPlanes) -> np.ndarray:
    """The sensor holes along the rendered planes, by ray casting (``ScanPlaneConfig.hole_reach_px``)."""
    pose = np.asarray(cam_to_world, dtype=np.float64)

    def covers(points: np.ndarray, ids: np.ndarray) -> np.ndarray:
        return associate.covers(points @ pose[:3, :3].T + pose[:3, 3], ids)

    reach = scaled_length_px(associate.config.hole_reach_px, depth.size)
    return fill_holes_along_rays(labels, depth, K, params, covers, reach)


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
            # the scan planes rendered into the frame and reconciled with its depth; pixels without depth or
            # normal that the frame's planes cover (filled sensor holes) keep them; the boundary bands, specks and
            # sensor holes filled, each plane's small pieces dropped; then PlaneRCNN's cleaning
            rendered = associate.label_frame(depth, normal, back["K"], back["cam_to_world"])
            labels = np.where(rendered > 0, rendered, np.where(valid & (depth > 0), 0, lut[local]))
            params = scan_table.in_camera(back["cam_to_world"])
            labels = _grow(labels, depth, normal, back["K"], params, associate.config, plane_config)
            if associate.config.fill_specks_px:
                small = scaled_area_px(associate.config.fill_specks_px, depth.size)
                labels = fill_enclosed_inliers(labels, depth, back["K"], params, plane_config, small)
            if associate.config.hole_reach_px:
                labels = _fill_holes(labels, depth, back["K"], back["cam_to_world"], params, associate)
            if num_local == 0:  # no planes of its own (not a keyframe): sensor holes one scan plane encloses
                labels = fill_enclosed(labels, depth > 0, small=0)
            if associate.config.speck_min_px:
                labels = drop_specks(labels, scaled_area_px(associate.config.speck_min_px, depth.size))
            labels = clean_labels(labels, depth > 0, plane_config)
            top = int(labels.max()) if labels.size else 0
            params = params[:top] if top else np.zeros((0, 4))
        ids, coverage = rewrite_frame(writer, i, back, labels, params, cnm_mode, coverage=True)
        coverages.append(coverage)
        if prov is not None:
            for pid in ids[ids > 0]:
                table.seen[pid - 1].append(back["frame_id"])
    table.commit(writer)
    return {"scan_planes": len(scan_table), "plane_fallback_frames": table.fallback, "coverage": coverages}
