"""Scan planes from a reconstructed mesh (e.g. ScanNet's ``<scan>_vh_clean_2.ply``), as PlaneRCNN made its
ScanNet planes: the mesh is segmented into planes once per scan, and the planes are rendered into every frame.

Segmentation (:func:`segment_mesh`): region growing over the faces, joined across shared edges. A region
starts at the free face with the most coplanar edge neighbours and takes the connected free faces whose
normal is within ``angle_deg`` of the region's plane and whose vertices lie within ``distance_m`` of it; the
plane is refitted on the region's exact area moments (:func:`~cnmprep.geometry.planes.fitting.smallest_eigenpair`)
and the region grown again. Adjacent regions of one plane then merge (normals within ``angle_deg``, the
merged fit's RMS within ``merge_rms_m``; never across 60 deg), regions under ``min_area_m2`` are dropped,
and small regions that the frames' curvature test
(:func:`~cnmprep.geometry.planes.curvature.is_curved`) finds curved are dropped. Planes are numbered by
decreasing area.

Rendering (:meth:`MeshPlanes.label_frame`): every pixel's ray is cast into the mesh
(``open3d.t.geometry.RaycastingScene``); the pixel takes the plane of the face the ray hits first when its
measured depth agrees with that plane within the frames' noise threshold (``inlier_sigmas * sigma(z) +
inlier_floor_m``). PlaneRCNN's per-frame cleaning is left to the caller.

World planes are rows ``(nx, ny, nz, d)`` with ``n . X + d = 0``, n unit on the side the mesh's faces are
seen from (their winding), as :class:`~cnmprep.geometry.planes.table.ScanPlaneTable`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import open3d

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.config import MAX_MERGE_ANGLE_DEG, PlaneConfig
from cnmprep.geometry.planes.curvature import is_curved_region
from cnmprep.geometry.planes.fitting import plane_basis, planes_from_moments, smallest_eigenpair
from cnmprep.geometry.planes.merging import UnionFind
from cnmprep.geometry.planes.table import ScanPlaneTable

o3d: Any = open3d  # open3d's generated stubs reject its own documented calls (str paths, Tensor from numpy)

GROW_ITERATIONS = 4


@dataclass(frozen=True)
class MeshPlaneConfig:
    """Settings of the segmentation of a mesh into planes (saved with the CNM settings)."""

    angle_deg: float = 10.0
    """A face joins a region when its normal is within this angle of the region's plane (also the merge angle)."""
    distance_m: float = 0.02
    """...and its vertices lie within this distance of the plane (metres)."""
    merge_rms_m: float = 0.01
    """Adjacent regions merge when the RMS distance of their union to its plane stays below this (metres)."""
    min_area_m2: float = 0.002
    """Regions smaller than this (square metres) are not planes (500 px at 640x480 cover 0.006 m^2 at 2 m)."""
    min_width_m: float = 0.015
    """...nor regions whose area over their extent (the diagonal of their bounding box in the plane) is below
    this (metres): PlaneRCNN's width rule in the world (slivers, e.g. one facet of a tessellated pillar)."""
    surface_sigma_m: float = 0.003
    """Noise of the mesh surface (metres): the weight of its points in the curvature test."""
    curvature_max_area_m2: float = 1.5
    """Regions smaller than this get the curvature test (larger ones are rooms' planes)."""
    curvature_patch_m: float = 0.05
    """Side of the patches a ring-shaped region is tested on
    (:func:`~cnmprep.geometry.planes.curvature.is_curved_region`)."""

    def __post_init__(self) -> None:
        if not 0 < self.angle_deg < MAX_MERGE_ANGLE_DEG:
            raise InputError(f"MeshPlaneConfig.angle_deg: expected in (0, {MAX_MERGE_ANGLE_DEG}) degrees, "
                             f"got {self.angle_deg}")
        for name in ("distance_m", "merge_rms_m", "surface_sigma_m", "curvature_patch_m"):
            if not getattr(self, name) > 0:
                raise InputError(f"MeshPlaneConfig.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("min_area_m2", "min_width_m", "curvature_max_area_m2"):
            if not getattr(self, name) >= 0:
                raise InputError(f"MeshPlaneConfig.{name}: expected >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _face_geometry(vertices: np.ndarray, faces: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unit normals (F, 3) (0 for degenerate faces), areas (F,), area moments ``first`` (F, 3) = integral of X
    and ``second`` (F, 3, 3) = integral of X X^T over each triangle (exact)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    norm = np.linalg.norm(cross, axis=1)
    area = 0.5 * norm
    normals = np.where(norm[:, None] > 0, cross / np.maximum(norm, 1e-300)[:, None], 0.0)
    s = a + b + c
    first = area[:, None] * s / 3.0
    outer = (np.einsum("fi,fj->fij", a, a) + np.einsum("fi,fj->fij", b, b) + np.einsum("fi,fj->fij", c, c)
             + np.einsum("fi,fj->fij", s, s))
    second = area[:, None, None] * outer / 12.0
    return normals, area, first, second


def _edge_pairs(faces: np.ndarray) -> np.ndarray:
    """(E, 2) int64 pairs of faces that share an edge (of a non-manifold edge, consecutive faces pair up)."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges.sort(axis=1)
    owner = np.tile(np.arange(len(faces)), 3)
    code = edges[:, 0] * (int(faces.max()) + 1) + edges[:, 1]
    order = np.argsort(code, kind="stable")
    code, owner = code[order], owner[order]
    same = np.flatnonzero(code[1:] == code[:-1])
    return np.stack([owner[same], owner[same + 1]], axis=1)


def _fit(area: float, first: np.ndarray, second: np.ndarray, orient: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Plane ``n . X = d`` of area moments (n along ``orient``) and the mean squared distance to it."""
    mean = first / area
    cov = second / area - np.outer(mean, mean)
    n, smallest = smallest_eigenpair(cov)
    if n @ orient < 0:
        n = -n
    return n, float(n @ mean), max(smallest, 0.0)


@dataclass
class MeshPlanes:
    """The planes of a mesh and the faces they hold, ready to label frames.

    Attributes:
        table: the scan's plane table (``frames`` empty: filled by the caller as frames are labelled);
            ``pixels`` holds each plane's number of faces.
        face_plane: (F,) int32 plane id of each face, 0 = not planar.
        vertices: (V, 3) float64; faces: (F, 3) int64.
    """

    table: ScanPlaneTable
    face_plane: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        self._scene: Any = None

    def label_frame(self, depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray,
                    plane_config: PlaneConfig | None = None, holes: bool = True) -> np.ndarray:
        """The mesh planes rendered into one frame and reconciled with its measured depth.

        A pixel takes the plane of the first face its ray hits when its depth is valid and its back-projected
        point lies within ``inlier_sigmas * sigma(z) + inlier_floor_m`` of that plane; with ``holes``, a pixel
        without valid depth (a sensor hole: nothing to reconcile) takes it too, as PlaneRCNN's rendering of the
        mesh planes does.

        Args:
            depth: (H, W) float metres, 0 = invalid; K: (3, 3) intrinsics in pixels; cam_to_world: (4, 4) finite
                pose (camera x right, y down, z forward).
            plane_config: the frames' noise threshold (default :class:`PlaneConfig()`).
        Returns:
            (H, W) int32 plane ids (rows of ``table.planes`` + 1), 0 = none.
        """
        check_array("depth", depth, ndim=2, dtype_kind="f")
        check_array("K", K, shape=(3, 3), dtype_kind="fiu")
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="f")
        if not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0):
            raise InputError(f"K: expected finite intrinsics with positive focal lengths, got {np.asarray(K).tolist()}")
        if not np.all(np.isfinite(cam_to_world)):
            raise InputError("cam_to_world: expected a finite pose, got non-finite values")
        pc = plane_config or PlaneConfig()
        h, w = depth.shape
        if self._scene is None:
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                      o3d.core.Tensor(self.faces.astype(np.uint32)))
        k = np.asarray(K, dtype=np.float64)
        xn = ((np.arange(w) - k[0, 2]) / k[0, 0]).astype(np.float32)
        yn = ((np.arange(h) - k[1, 2]) / k[1, 1]).astype(np.float32)
        rot = np.asarray(cam_to_world[:3, :3], np.float32)
        origin = np.asarray(cam_to_world[:3, 3], np.float32)
        rays = np.empty((h, w, 6), dtype=np.float32)
        rays[..., :3] = origin
        for i in range(3):  # camera-frame direction (xn, yn, 1): the ray parameter is the z depth
            rays[..., 3 + i] = rot[i, 0] * xn[None, :] + rot[i, 1] * yn[:, None] + rot[i, 2]
        prim = self._scene.cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy()
        hit = prim != o3d.t.geometry.RaycastingScene.INVALID_ID
        label = np.zeros((h, w), dtype=np.int32)
        label[hit] = self.face_plane[prim[hit]]
        z = np.asarray(depth, dtype=np.float64)
        measured = np.isfinite(z) & (z > 0)
        use = (label > 0) & measured
        out = np.where(measured, 0, label).astype(np.int32) if holes else np.zeros((h, w), dtype=np.int32)
        if not use.any():
            return out
        zu = z[use]
        points = origin.astype(np.float64) + rays[use][:, 3:].astype(np.float64) * zu[:, None]
        plane = self.table.planes[label[use] - 1]
        dist = np.abs(np.einsum("ij,ij->i", points, plane[:, :3]) + plane[:, 3])
        thresh = pc.inlier_threshold(depth_sigma(zu, pc.noise_coeff))
        out[use] = np.where(dist <= thresh, label[use], 0)
        return out


def segment_mesh(vertices: np.ndarray, faces: np.ndarray, config: MeshPlaneConfig | None = None,
                 plane_config: PlaneConfig | None = None, max_planes: int = 65535) -> MeshPlanes:
    """Planes of a triangle mesh by region growing over its faces (module docstring).

    Args:
        vertices: (V, 3) float metres (world frame); faces: (F, 3) int vertex indices.
        config: :class:`MeshPlaneConfig`; plane_config: the frames' settings (curvature test thresholds).
        max_planes: at most this many planes (the largest).
    Returns:
        :class:`MeshPlanes`. Deterministic.
    """
    check_array("vertices", vertices, ndim=2, dtype_kind="f")
    check_array("faces", faces, ndim=2, dtype_kind="iu")
    if vertices.shape[1] != 3 or faces.shape[1] != 3:
        raise InputError(f"vertices / faces: expected (V, 3) / (F, 3), got {vertices.shape} / {faces.shape}")
    config = config or MeshPlaneConfig()
    plane_config = plane_config or PlaneConfig()
    if not isinstance(config, MeshPlaneConfig) or not isinstance(plane_config, PlaneConfig):
        raise InputError("config / plane_config: expected a MeshPlaneConfig and a PlaneConfig")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    num_faces = len(faces)
    normals, area, first, second = _face_geometry(vertices, faces)
    pairs = _edge_pairs(faces)
    cos_max = np.cos(np.deg2rad(config.angle_deg))
    offsets = np.einsum("fi,fi->f", normals, first / np.maximum(area, 1e-300)[:, None])
    # seeds: faces with the most coplanar edge neighbours (normals within a quarter of the angle: the facets of a
    # tessellated curved surface are not, and seed nothing) first, then the largest
    cos_seed = np.cos(np.deg2rad(config.angle_deg / 4))
    coplanar = ((np.einsum("ei,ei->e", normals[pairs[:, 0]], normals[pairs[:, 1]]) >= cos_seed)
                & (np.abs(np.einsum("ei,ei->e", normals[pairs[:, 0]], first[pairs[:, 1]] / np.maximum(
                    area[pairs[:, 1]], 1e-300)[:, None]) - offsets[pairs[:, 0]]) <= config.distance_m))
    smooth = np.bincount(pairs[coplanar].ravel(), minlength=num_faces)
    free = area > 0
    order = np.lexsort((-area, -smooth))
    order = order[free[order]]
    corners = vertices[faces]  # (F, 3, 3)
    neighbours = _neighbour_table(pairs, num_faces)
    visited = np.full(num_faces, -1, dtype=np.int64)  # the growth (token) that last looked at a face
    token = 0
    slot = np.zeros(num_faces, dtype=np.int64)
    region_of = np.zeros(num_faces, dtype=np.int64)  # 0 = none, else region index + 1
    regions: list[np.ndarray] = []
    for seed in order:
        if not free[seed]:
            continue
        region = np.array([seed])
        if smooth[seed] > 0:
            n, d = normals[seed], float(offsets[seed])
            for _ in range(GROW_ITERATIONS):
                token += 1
                grown = _grow(seed, n, d, free, neighbours, visited, token, slot, normals, corners, cos_max,
                              config.distance_m)
                if np.array_equal(grown, region):
                    break
                region = grown
                if area[region].sum() < config.min_area_m2:
                    break  # too small to be a plane: a refit would not make it one (facets of curved objects)
                n, d, _ = _fit(float(area[region].sum()), first[region].sum(axis=0), second[region].sum(axis=0),
                               normals[region].T @ area[region])
        free[region] = False
        regions.append(region)
        region_of[region] = len(regions)
    merged = _merge_regions(regions, region_of, pairs, area, first, second, normals, config)
    planes, areas, members = [], [], []
    for faces_of in merged:
        total = float(area[faces_of].sum())
        if total < config.min_area_m2:
            continue
        n, d, _ = _fit(total, first[faces_of].sum(axis=0), second[faces_of].sum(axis=0),
                       normals[faces_of].T @ area[faces_of])
        e1, e2 = plane_basis(n)
        uv = vertices[faces[faces_of].ravel()] @ np.stack([e1, e2], axis=1)
        if total < config.min_width_m * float(np.linalg.norm(uv.max(axis=0) - uv.min(axis=0))):
            continue
        if total < config.curvature_max_area_m2 and _curved(vertices, faces, faces_of, normals, area, n, config,
                                                            plane_config):
            continue
        planes.append([*n, -d])
        areas.append(total)
        members.append(faces_of)
    rank = np.argsort(-np.asarray(areas), kind="stable")[:max_planes]
    face_plane = np.zeros(num_faces, dtype=np.int32)
    for new_id, r in enumerate(rank, start=1):
        face_plane[members[r]] = new_id
    table = ScanPlaneTable(planes=np.asarray([planes[r] for r in rank], dtype=np.float64).reshape(-1, 4),
                           area_m2=np.asarray([areas[r] for r in rank], dtype=np.float64),
                           pixels=np.asarray([len(members[r]) for r in rank], dtype=np.int64),
                           frames=[np.zeros(0, np.int64) for _ in rank])
    return MeshPlanes(table=table, face_plane=face_plane, vertices=vertices, faces=faces)


def _neighbour_table(pairs: np.ndarray, num: int) -> np.ndarray:
    """(F, K) int64 the faces sharing an edge with each face, padded with -1 (K = the largest number)."""
    both = np.concatenate([pairs, pairs[:, ::-1]])
    both = both[np.lexsort((both[:, 1], both[:, 0]))]
    degree = np.bincount(both[:, 0], minlength=num)
    table = np.full((num, max(1, int(degree.max()) if len(degree) else 1)), -1, dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(degree)[:-1]])
    slot = np.arange(len(both)) - start[both[:, 0]]
    table[both[:, 0], slot] = both[:, 1]
    return table


def _grow(seed: int, n: np.ndarray, d: float, free: np.ndarray, neighbours: np.ndarray, visited: np.ndarray,
          token: int, slot: np.ndarray, normals: np.ndarray, corners: np.ndarray, cos_max: float, distance: float
          ) -> np.ndarray:
    """Ascending faces connected to ``seed`` through shared edges whose normal is within the angle of ``n`` and
    whose corners lie within ``distance`` of the plane ``n . X = d`` (breadth first over the free faces;
    ``visited`` marks the faces this growth, numbered ``token``, has looked at; ``slot`` is scratch space)."""
    visited[seed] = token
    members = [np.array([seed])]
    frontier = members[0]
    while len(frontier):
        cand = neighbours[frontier].ravel()
        cand = cand[cand >= 0]
        cand = cand[free[cand] & (visited[cand] != token)]
        visited[cand] = token
        slot[cand] = np.arange(len(cand))  # duplicates: the last one's slot wins, keep that one
        cand = cand[slot[cand] == np.arange(len(cand))]
        ok = (normals[cand] @ n >= cos_max) & (np.max(np.abs(corners[cand] @ n - d), axis=1) <= distance)
        frontier = cand[ok]
        members.append(frontier)
    return np.sort(np.concatenate(members))


def _merge_regions(regions: list[np.ndarray], region_of: np.ndarray, pairs: np.ndarray, area: np.ndarray,
                   first: np.ndarray, second: np.ndarray, normals: np.ndarray, config: MeshPlaneConfig
                   ) -> list[np.ndarray]:
    """Join adjacent regions of one plane (greedy, best merged fit first); returns the ascending faces of each
    group, groups in the order of their first region."""
    num = len(regions)
    if num < 2:
        return regions
    member = np.flatnonzero(region_of > 0)
    rid = region_of[member] - 1
    g_area = np.bincount(rid, weights=area[member], minlength=num)
    g_first = np.stack([np.bincount(rid, weights=first[member, k], minlength=num) for k in range(3)], axis=1)
    g_second = np.stack([np.bincount(rid, weights=second[member, a, b], minlength=num)
                         for a in range(3) for b in range(3)], axis=1).reshape(num, 3, 3)
    weighted = normals[member] * area[member, None]
    g_orient = np.stack([np.bincount(rid, weights=weighted[:, k], minlength=num) for k in range(3)], axis=1)
    g_normal, _, _ = planes_from_moments(g_area, g_first, g_second)
    g_normal[np.einsum("gi,gi->g", g_normal, g_orient) < 0] *= -1
    ra, rb = region_of[pairs[:, 0]] - 1, region_of[pairs[:, 1]] - 1
    touch = (ra >= 0) & (rb >= 0) & (ra != rb)
    codes = np.unique(np.minimum(ra[touch], rb[touch]) * num + np.maximum(ra[touch], rb[touch]))
    ci, cj = codes // num, codes % num
    keep = (g_area[ci] > 0) & (g_area[cj] > 0)
    ci, cj = ci[keep], cj[keep]
    _, _, pair_mse = planes_from_moments(g_area[ci] + g_area[cj], g_first[ci] + g_first[cj],
                                         g_second[ci] + g_second[cj])
    order = np.argsort(pair_mse, kind="stable")
    cos_max = np.cos(np.deg2rad(config.angle_deg))
    groups = UnionFind(num)
    for i, j in zip(ci[order].tolist(), cj[order].tolist(), strict=True):
        gi, gj = groups.find(i), groups.find(j)
        if gi == gj or g_normal[gi] @ g_normal[gj] < cos_max:
            continue
        w, f, sec, o = g_area[gi] + g_area[gj], g_first[gi] + g_first[gj], g_second[gi] + g_second[gj], \
            g_orient[gi] + g_orient[gj]
        n, _, mse = _fit(w, f, sec, o)
        if np.sqrt(mse) > config.merge_rms_m:
            continue
        groups.parent[gj] = gi
        g_area[gi], g_first[gi], g_second[gi], g_orient[gi], g_normal[gi] = w, f, sec, o, n
    roots = np.array([groups.find(i) for i in range(num)])
    face_root = roots[rid]
    by_root = np.lexsort((member, face_root))
    faces_sorted, root_sorted = member[by_root], face_root[by_root]
    cuts = np.flatnonzero(np.diff(root_sorted)) + 1
    return np.split(faces_sorted, cuts)


def _curved(vertices: np.ndarray, faces: np.ndarray, faces_of: np.ndarray, normals: np.ndarray, area: np.ndarray,
            normal: np.ndarray, config: MeshPlaneConfig, plane_config: PlaneConfig) -> bool:
    """The frames' curvature test on a region: its face centroids and vertices (weights ``1 /
    surface_sigma_m^2``), with the face normals and the area-weighted vertex normals as local normals."""
    corner = faces[faces_of]
    centroids = vertices[corner].mean(axis=1)
    ids, inverse = np.unique(corner.ravel(), return_inverse=True)
    vnorm = np.zeros((len(ids), 3))
    np.add.at(vnorm, inverse, np.repeat(normals[faces_of] * area[faces_of, None], 3, axis=0))
    vnorm /= np.maximum(np.linalg.norm(vnorm, axis=1, keepdims=True), 1e-300)
    points = np.concatenate([centroids, vertices[ids]])
    local = np.concatenate([normals[faces_of], vnorm])
    weights = np.full(len(points), 1.0 / config.surface_sigma_m ** 2)
    e1, e2 = plane_basis(normal)
    return is_curved_region(points, weights, normal, plane_config, local, e1, e2, config.curvature_patch_m)
