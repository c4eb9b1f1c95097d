"""Procedural indoor rooms and their exact ray-cast rendering.

World frame: metres, z up, the floor at z = 0, the room spanning ``[0, Lx] x [0, Ly] x [0, Hz]``.
Visibility comes from open3d's ``RaycastingScene`` on a triangle mesh of the room; the depth and normal
of every hit are then recomputed analytically from the surface the hit triangle belongs to (ray-plane in
float32, ray-sphere / ray-cylinder in float64), so ground truth is exact (to float32) for the ideal
surfaces, not for their tessellation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import open3d

from cnmprep.errors import InputError, check_array

o3d: Any = open3d  # open3d's generated stubs reject its own documented calls (Tensor from numpy)

PLANE_KINDS = ("wall", "floor", "ceiling", "box", "panel")
TEXTURE_TEXELS = 1024
TEXTURE_LEVELS = 7  # mip levels, so distant or low-resolution views are not aliased
TEXEL_SIZE_M = 0.004  # the texture tile spans 4.1 m before it repeats
MAX_RAYS_PER_CAST = 320 * 1024  # larger images are rendered in bands of rows (640 x 480 is one band)


@dataclass(frozen=True)
class GTPlane:
    """One ground-truth plane instance of a scene.

    Attributes:
        id: plane instance id (1..P), the same in every frame of the scene.
        normal: (3,) float64 unit normal in the world frame, pointing to the side the surface is seen from
            (into the room for walls, out of a box for its faces, away from the wall for panels).
        offset: ``d`` in metres with ``normal . X = offset`` for world points X on the plane.
        kind: one of ``wall``, ``floor``, ``ceiling``, ``box``, ``panel``.
    """

    id: int
    normal: np.ndarray
    offset: float
    kind: str

    def in_camera(self, cam_to_world: np.ndarray) -> np.ndarray:
        """(4,) float64 ``(n, d)`` of this plane in the camera frame with ``n . X = d`` and ``d < 0``
        (``n`` facing the camera centre); NaN for an invalid (NaN) pose."""
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="f")
        rot, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
        n_cam = rot.T @ self.normal
        d_cam = self.offset - self.normal @ t
        if d_cam > 0:
            n_cam, d_cam = -n_cam, -d_cam
        return np.array([*n_cam, d_cam], dtype=np.float64)


@dataclass
class Surface:
    """One renderable surface: a planar polygon (``plane`` set) or a curved object (sphere / cylinder)."""

    kind: str  # a plane kind, or "sphere" / "cylinder" / "torus"
    albedo: np.ndarray  # (3,) float32 RGB in [0, 1]
    plane: GTPlane | None = None
    centre: np.ndarray | None = None  # sphere / torus centre, or a point on the cylinder axis (vertical axis)
    radius: float = 0.0  # sphere or cylinder radius, torus major radius (centre to tube axis)
    minor_radius: float = 0.0  # torus tube radius (tori have a vertical axis)
    uv_axes: np.ndarray | None = None  # (2, 3) in-plane texture axes of a plane
    uv_offset: np.ndarray = field(default_factory=lambda: np.zeros(2))

    @property
    def curved(self) -> bool:
        return self.plane is None


@dataclass
class RenderResult:
    """Exact rendering of one view. Shapes (H, W) unless noted; misses have depth 0.

    Attributes:
        depth: float32 z depth in metres, 0 where the ray hits nothing.
        normal: (H, W, 3) float32 unit normals in the camera frame facing the camera; 0 where no hit.
        plane_id: int32 plane instance id, 0 for curved surfaces and misses.
        curved_mask: bool, hit on a sphere, cylinder or torus.
        surface_index: int32 index into ``Room.surfaces``, -1 for misses.
        color: (H, W, 3) uint8 RGB (noise-free shading of the procedural texture), or None if not asked.
        cos_incidence: float32 ``|cos|`` of the angle between the ray and the surface normal, 0 for misses.
    """

    depth: np.ndarray
    normal: np.ndarray
    plane_id: np.ndarray
    curved_mask: np.ndarray
    surface_index: np.ndarray
    color: np.ndarray | None
    cos_incidence: np.ndarray


def _tileable_noise_pyramid(rng: np.random.Generator, size: int, levels: int) -> list[np.ndarray]:
    """Mip levels of a tileable 1/f noise texture: level l is (size / 2^l)^2 float32, the exact band-limited
    downsampling of level 0 (its spectrum cropped), all on one intensity scale, clipped to [0, 1]."""
    white = rng.standard_normal((size, size))
    freq = np.fft.fftfreq(size)
    radial = np.sqrt(freq[:, None] ** 2 + freq[None, :] ** 2)
    radial[0, 0] = 1.0
    amplitude = radial ** -0.9
    amplitude[radial > 0.25] = 0.0
    amplitude[0, 0] = 0.0
    spectrum = np.fft.fft2(white) * amplitude
    pyramid = []
    for level in range(levels):
        n = size >> level
        keep = np.fft.fftfreq(size) * size
        rows = np.abs(keep) < n / 4  # band limit of this level: wavelengths >= 4 of its texels
        sub = np.zeros((n, n), dtype=complex)
        idx = np.nonzero(rows)[0]
        target = np.where(keep[idx] < 0, keep[idx] + n, keep[idx]).astype(int)
        sub[np.ix_(target, target)] = spectrum[np.ix_(idx, idx)]
        pyramid.append(np.real(np.fft.ifft2(sub)) * (n * n) / (size * size))
    lo, hi = np.percentile(pyramid[0], [1, 99])
    return [np.clip((p - lo) / (hi - lo), 0.0, 1.0).astype(np.float32) for p in pyramid]


def _plane_axes(normal: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal in-plane axes of a plane with unit ``normal``."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(normal[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    a1 = np.cross(normal, helper)
    a1 /= np.linalg.norm(a1)
    return np.stack([a1, np.cross(normal, a1)])


class Room:
    """A procedural room: walls, floor, ceiling, boxes, slanted panels, spheres and a cylinder pillar.

    Args:
        seed: every dimension, placement, colour and the texture derive from it.
        clutter: also furnish the room (:func:`add_clutter`): a table on thin legs with objects on it, shelves
            of thin boards, stacked and rotated boxes, chairs, a sphere sunk into a box top, a pillar in front
            of a wall, tori lying on planes, flat boxes seen at grazing angles and many small boxes. The room
            without clutter is the same as with ``clutter=False`` (clutter draws from its own random stream).
        tilted: with ``clutter``, also small tilted planes: boards leaning 3-10 deg from upright and slabs propped
            3-10 deg from level (their own random stream: the rest of the room is the same as without them).
    """

    def __init__(self, seed: int, clutter: bool = False, tilted: bool = False) -> None:
        rng = np.random.default_rng([int(seed), 7231])
        self.size = np.array([rng.uniform(4.2, 5.0), rng.uniform(3.8, 4.5), rng.uniform(2.5, 2.8)])
        self.surfaces: list[Surface] = []
        self.planes: list[GTPlane] = []
        self._vertices: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._face_surface: list[np.ndarray] = []
        self._vertex_count = 0
        self._grid_cache: dict = {}
        self.boxes: list[tuple[np.ndarray, np.ndarray]] = []
        self.texture_levels = _tileable_noise_pyramid(rng, TEXTURE_TEXELS, TEXTURE_LEVELS)
        self.light = np.array([self.size[0] * 0.45, self.size[1] * 0.55, self.size[2] - 0.2])
        self._build(rng)
        if clutter:
            from cnmprep.synth.clutter import add_clutter

            add_clutter(self, np.random.default_rng([int(seed), 7231, 11]),
                        np.random.default_rng([int(seed), 7231, 13]) if tilted else None)
        self.vertices = np.concatenate(self._vertices).astype(np.float32)
        self.faces = np.concatenate(self._faces).astype(np.uint32)
        self.face_surface = np.concatenate(self._face_surface).astype(np.int32)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))
        self._centres = np.stack([s.centre if s.centre is not None else np.zeros(3) for s in self.surfaces])
        self._radii = np.array([s.radius for s in self.surfaces])
        self._is_sphere = np.array([s.kind == "sphere" for s in self.surfaces])
        self._is_cylinder = np.array([s.kind == "cylinder" for s in self.surfaces])
        self._is_torus = np.array([s.kind == "torus" for s in self.surfaces])
        self._minor_radii = np.array([s.minor_radius for s in self.surfaces])
        plane_rows = [(*s.plane.normal, s.plane.offset) if s.plane else (0, 0, 0, 0) for s in self.surfaces]
        self._plane_eq = np.array(plane_rows, dtype=np.float64)
        self._plane_ids = np.array([s.plane.id if s.plane else 0 for s in self.surfaces], dtype=np.int32)
        uv_axes = [s.uv_axes if s.uv_axes is not None else np.zeros((2, 3)) for s in self.surfaces]
        self._uv_axes = np.stack(uv_axes)
        self._uv_offsets = np.stack([s.uv_offset for s in self.surfaces])
        self._albedo = np.stack([s.albedo for s in self.surfaces]).astype(np.float32)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The scene as one triangle mesh, exactly as it is rendered (each planar surface its own quads, curved
        objects tessellated), in the world frame (metres).

        Returns:
            ``vertices (V, 3) float64``, ``faces (F, 3) int64`` (counter-clockwise seen from the side a plane's
            normal points to, for planes), ``face_plane (F,) int32`` the GT plane id of each face (0 = curved).
        """
        return (np.concatenate(self._vertices), np.concatenate(self._faces).astype(np.int64),
                self._plane_ids[self.face_surface])

    # ----------------------------------------------------------------------------------------- building
    def _add_mesh(self, vertices: np.ndarray, faces: np.ndarray, surface: Surface) -> None:
        index = len(self.surfaces)
        self.surfaces.append(surface)
        self._vertices.append(np.asarray(vertices, dtype=np.float64))
        self._faces.append(np.asarray(faces, dtype=np.int64) + self._vertex_count)
        self._face_surface.append(np.full(len(faces), index))
        self._vertex_count += len(vertices)

    def _add_quad(self, corners: np.ndarray, normal: np.ndarray | list[int], kind: str, rng: np.random.Generator,
                  albedo: np.ndarray | None = None) -> None:
        """A planar quad (4 corners in order) as its own plane instance with the given world normal."""
        normal = np.asarray(normal, dtype=np.float64)
        normal /= np.linalg.norm(normal)
        plane = GTPlane(id=len(self.planes) + 1, normal=normal, offset=float(normal @ corners[0]), kind=kind)
        self.planes.append(plane)
        if albedo is None:
            albedo = rng.uniform(0.35, 0.95, 3)
        surface = Surface(kind=kind, albedo=albedo, plane=plane, uv_axes=_plane_axes(normal),
                          uv_offset=rng.uniform(0, TEXTURE_TEXELS * TEXEL_SIZE_M, 2))
        self._add_mesh(corners, np.array([[0, 1, 2], [0, 2, 3]]), surface)

    def _add_box(self, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator,
                 against: tuple[str, ...] = ()) -> None:
        """An axis-aligned box standing on the floor: top and sides, each its own plane (no bottom).

        ``against`` names the sides that touch a wall (``-x``, ``+x``, ``-y``, ``+y``); they are not built.
        """
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        self.boxes.append((np.asarray(lo, np.float64), np.asarray(hi, np.float64)))
        albedo = rng.uniform(0.3, 0.9, 3)
        faces = {
            "top": ([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], [0, 0, 1], 1.05),
            "-y": ([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]], [0, -1, 0], 1.0),
            "+y": ([[x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1]], [0, 1, 0], 0.9),
            "-x": ([[x0, y0, z0], [x0, y1, z0], [x0, y1, z1], [x0, y0, z1]], [-1, 0, 0], 0.95),
            "+x": ([[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]], [1, 0, 0], 0.85),
        }
        for side, (corners, normal, tint) in faces.items():
            if side not in against:
                self._add_quad(np.array(corners, dtype=np.float64), normal, "box", rng, np.clip(albedo * tint, 0, 1))

    def _add_sphere(self, centre: np.ndarray, radius: float, rng: np.random.Generator) -> None:
        mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=48)
        vertices = np.asarray(mesh.vertices) + centre
        surface = Surface(kind="sphere", albedo=rng.uniform(0.3, 0.95, 3), centre=np.asarray(centre, float),
                          radius=float(radius))
        self._add_mesh(vertices, np.asarray(mesh.triangles), surface)

    def _add_cylinder(self, centre_xy: np.ndarray, radius: float, rng: np.random.Generator) -> None:
        """A vertical pillar from floor to ceiling (side surface only: its ends touch floor and ceiling)."""
        segments = 96
        angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([centre_xy[0] + radius * np.cos(angles), centre_xy[1] + radius * np.sin(angles)], axis=1)
        bottom = np.concatenate([ring, np.zeros((segments, 1))], axis=1)
        top = np.concatenate([ring, np.full((segments, 1), self.size[2])], axis=1)
        i = np.arange(segments)
        j = (i + 1) % segments
        faces = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
        surface = Surface(kind="cylinder", albedo=rng.uniform(0.3, 0.95, 3),
                          centre=np.array([centre_xy[0], centre_xy[1], 0.0]), radius=float(radius))
        self._add_mesh(np.concatenate([bottom, top]), faces, surface)

    def _add_torus(self, centre: np.ndarray, radius: float, minor_radius: float, rng: np.random.Generator) -> None:
        """A torus with a vertical axis (lying on a horizontal plane when ``centre[2]`` is that plane's height
        plus ``minor_radius``)."""
        mesh = o3d.geometry.TriangleMesh.create_torus(torus_radius=radius, tube_radius=minor_radius,
                                                      radial_resolution=96, tubular_resolution=32)
        surface = Surface(kind="torus", albedo=rng.uniform(0.3, 0.95, 3), centre=np.asarray(centre, float),
                          radius=float(radius), minor_radius=float(minor_radius))
        self._add_mesh(np.asarray(mesh.vertices) + centre, np.asarray(mesh.triangles), surface)

    def _build(self, rng: np.random.Generator) -> None:
        lx, ly, hz = self.size
        wall_albedo = rng.uniform(0.55, 0.95, 3)
        self._add_quad(np.array([[0, 0, 0], [0, ly, 0], [0, ly, hz], [0, 0, hz]]), [1, 0, 0], "wall", rng,
                       wall_albedo)
        self._add_quad(np.array([[lx, 0, 0], [lx, ly, 0], [lx, ly, hz], [lx, 0, hz]]), [-1, 0, 0], "wall", rng,
                       wall_albedo * 0.92)
        self._add_quad(np.array([[0, 0, 0], [lx, 0, 0], [lx, 0, hz], [0, 0, hz]]), [0, 1, 0], "wall", rng,
                       wall_albedo * 0.96)
        self._add_quad(np.array([[0, ly, 0], [lx, ly, 0], [lx, ly, hz], [0, ly, hz]]), [0, -1, 0], "wall", rng,
                       wall_albedo * 0.88)
        self._add_quad(np.array([[0, 0, 0], [lx, 0, 0], [lx, ly, 0], [0, ly, 0]]), [0, 0, 1], "floor", rng)
        self._add_quad(np.array([[0, 0, hz], [lx, 0, hz], [lx, ly, hz], [0, ly, hz]]), [0, 0, -1], "ceiling", rng,
                       np.array([0.9, 0.9, 0.88]))
        # Boxes: one in the corner (0, 0), one against the wall y = Ly, one against the wall x = Lx.
        w, d, h = rng.uniform(0.6, 1.0), rng.uniform(0.5, 0.8), rng.uniform(0.5, 0.9)
        self._add_box(np.array([0.0, 0.0, 0.0]), np.array([w, d, h]), rng, against=("-x", "-y"))
        w, d, h_b = rng.uniform(0.7, 1.1), rng.uniform(0.4, 0.6), rng.uniform(0.6, 0.8)
        xb = lx * rng.uniform(0.45, 0.55)
        box_b_lo, box_b_hi = np.array([xb, ly - d, 0.0]), np.array([xb + w, ly, h_b])
        self._add_box(box_b_lo, box_b_hi, rng, against=("+y",))
        w, d, h = rng.uniform(0.4, 0.6), rng.uniform(0.7, 1.0), rng.uniform(0.8, 1.2)
        yc = ly * rng.uniform(0.25, 0.35)
        self._add_box(np.array([lx - w, yc, 0.0]), np.array([lx, yc + d, h]), rng, against=("+x",))
        # Slanted panels leaning against the walls x = 0 and y = 0.
        width, foot, top = rng.uniform(0.8, 1.1), rng.uniform(0.3, 0.45), rng.uniform(1.2, 1.6)
        yp = ly * rng.uniform(0.5, 0.6)
        corners = np.array([[foot, yp, 0], [foot, yp + width, 0], [0.02, yp + width, top], [0.02, yp, top]])
        normal = np.cross(corners[1] - corners[0], corners[3] - corners[0])
        self._add_quad(corners, normal if normal[0] > 0 else -normal, "panel", rng)
        width, foot, top = rng.uniform(0.8, 1.1), rng.uniform(0.3, 0.45), rng.uniform(1.0, 1.4)
        xp = lx * rng.uniform(0.4, 0.5)
        corners = np.array([[xp, foot, 0], [xp + width, foot, 0], [xp + width, 0.02, top], [xp, 0.02, top]])
        normal = np.cross(corners[1] - corners[0], corners[3] - corners[0])
        self._add_quad(corners, normal if normal[1] > 0 else -normal, "panel", rng)
        # Curved objects: a sphere on box B, a sphere on the floor, a pillar near the corner (Lx, Ly).
        r = rng.uniform(0.15, 0.22)
        centre_b = (box_b_lo + box_b_hi) / 2
        self._add_sphere(np.array([centre_b[0], centre_b[1], h_b + r]), r, rng)
        r = rng.uniform(0.2, 0.3)
        self._add_sphere(np.array([lx * rng.uniform(0.15, 0.25), ly - 0.35 - r, r]), r, rng)
        self._add_cylinder(np.array([lx - rng.uniform(0.6, 0.8), ly - rng.uniform(0.9, 1.0)]),
                           rng.uniform(0.12, 0.18), rng)
        # A ball on each of the two other boxes, so most viewing directions see a curved surface.
        for lo, hi in (self.boxes[0], self.boxes[2]):
            r = rng.uniform(0.12, 0.18)
            centre = (lo + hi) / 2
            self._add_sphere(np.array([centre[0], centre[1], hi[2] + r]), r, rng)

    # ---------------------------------------------------------------------------------------- rendering
    def _normalised_grid(self, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(H, W) float32 normalised image coordinates ``x/z``, ``y/z`` of every pixel and ``1/|(x/z, y/z, 1)|``
        (cached per camera)."""
        key = (tuple(np.asarray(K, np.float64).ravel()), width, height)
        if key not in self._grid_cache:
            xn = ((np.arange(width, dtype=np.float64) - K[0, 2]) / K[0, 0])[None, :].repeat(height, 0)
            yn = ((np.arange(height, dtype=np.float64) - K[1, 2]) / K[1, 1])[:, None].repeat(width, 1)
            inv_len = 1.0 / np.sqrt(xn * xn + yn * yn + 1.0)
            if len(self._grid_cache) >= 4:
                self._grid_cache.clear()
            self._grid_cache[key] = (xn.astype(np.float32), yn.astype(np.float32), inv_len.astype(np.float32))
        return self._grid_cache[key]

    def render(self, cam_to_world: np.ndarray, K: np.ndarray, width: int, height: int,
               with_color: bool = True) -> RenderResult:
        """Ray cast one pinhole view.

        Args:
            cam_to_world: (4, 4) float64 finite rigid pose of the camera.
            K: (3, 3) intrinsics (pixel centres at integers).
            width, height: image size in pixels.
            with_color: also shade the procedural texture (noise-free).
        Returns:
            :class:`RenderResult` with exact z depth (float32 arithmetic on the ideal surfaces), camera-frame
            normals facing the camera, plane ids.
        """
        check_array("cam_to_world", cam_to_world, shape=(4, 4), dtype_kind="f")
        check_array("K", K, shape=(3, 3), dtype_kind="fiu")
        if not np.all(np.isfinite(cam_to_world)):
            raise InputError("cam_to_world: expected a finite pose to render, got non-finite values")
        if width <= 0 or height <= 0:
            raise InputError(f"image size must be positive, got {width}x{height}")
        rows_per_chunk = max(1, MAX_RAYS_PER_CAST // width)
        if height > rows_per_chunk:  # bound the working memory: render bands of rows (identical results)
            parts = []
            for top in range(0, height, rows_per_chunk):
                K_band = np.array(K, dtype=np.float64)
                K_band[1, 2] -= top
                parts.append(self.render(cam_to_world, K_band, width, min(rows_per_chunk, height - top), with_color))
            fields: dict[str, Any] = {name: None if getattr(parts[0], name) is None else
                                      np.concatenate([getattr(p, name) for p in parts])
                                      for name in RenderResult.__dataclass_fields__}
            return RenderResult(**fields)
        rot, origin = np.asarray(cam_to_world[:3, :3], np.float64), np.asarray(cam_to_world[:3, 3], np.float64)
        xn, yn, inv_len = self._normalised_grid(K, width, height)
        # Camera-frame ray directions are (xn, yn, 1): the ray parameter t is the z depth.
        rot32 = rot.astype(np.float32)
        rays = np.empty((height, width, 6), dtype=np.float32)
        rays[..., :3] = origin
        for k in range(3):
            rays[..., 3 + k] = rot32[k, 0] * xn + rot32[k, 1] * yn + rot32[k, 2]
        hit = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        prim = hit["primitive_ids"].numpy()
        t_mesh = hit["t_hit"].numpy()
        valid = prim != o3d.t.geometry.RaycastingScene.INVALID_ID
        all_hit = bool(valid.all())
        num_surfaces = len(self.surfaces)
        if all_hit:
            surf = self.face_surface[prim]
        else:  # index num_surfaces is a dummy surface for misses, so every per-surface table can be gathered
            surf = np.full((height, width), num_surfaces, dtype=np.int32)
            surf[valid] = self.face_surface[prim[valid]]

        # Planes in the camera frame: n_c . X_c = d - n . origin, with X_c = t (xn, yn, 1). Curved surfaces and
        # misses get n = (0, 0, 1), rhs 0 (depth 0) and are overwritten below.
        planar_table = np.append(self._plane_ids > 0, False)
        normal_table = np.tile(np.array([0.0, 0.0, 1.0]), (num_surfaces + 1, 1))
        rhs_table = np.zeros(num_surfaces + 1)
        normal_table[:-1][planar_table[:-1]] = (self._plane_eq[:, :3] @ rot)[planar_table[:-1]]
        rhs_table[:-1][planar_table[:-1]] = (self._plane_eq[:, 3] - self._plane_eq[:, :3] @ origin)[planar_table[:-1]]
        normal = normal_table.astype(np.float32)[surf]
        denom = normal[..., 0] * xn + normal[..., 1] * yn + normal[..., 2]
        depth = rhs_table.astype(np.float32)[surf] / denom
        normal *= np.where(denom > 0, np.float32(-1.0), np.float32(1.0))[..., None]
        planar = planar_table[surf]

        curved_mask = valid & ~planar
        torus_mask = curved_mask & np.append(self._is_torus, False)[surf]
        if np.any(torus_mask):
            self._torus_hits(torus_mask, surf, t_mesh, xn, yn, rot, origin, depth, normal, denom)
        if np.any(curved_mask & ~torus_mask):
            rows, cols = np.nonzero(curved_mask & ~torus_mask)
            sc = surf[rows, cols]
            d = np.stack([xn[rows, cols], yn[rows, cols], np.ones(len(rows))], axis=1).astype(np.float64)
            centre = (self._centres[sc] - origin) @ rot
            axis = rot[2]  # world z in the camera frame (the cylinders' axis)
            is_cyl = self._is_cylinder[sc][:, None]
            d_p = np.where(is_cyl, d - (d @ axis)[:, None] * axis, d)
            c_p = np.where(is_cyl, centre - (centre @ axis)[:, None] * axis, centre)
            a = np.einsum("ij,ij->i", d_p, d_p)
            b = -np.einsum("ij,ij->i", d_p, c_p)
            c = np.einsum("ij,ij->i", c_p, c_p) - self._radii[sc] ** 2
            t = (-b - np.sqrt(np.maximum(b * b - a * c, 0.0))) / a  # real: the ray crossed the inscribed mesh
            normal_c = t[:, None] * d - centre
            normal_c = np.where(is_cyl, normal_c - (normal_c @ axis)[:, None] * axis, normal_c)
            normal_c /= np.linalg.norm(normal_c, axis=1, keepdims=True)
            depth[rows, cols] = t
            normal[rows, cols] = normal_c
            denom[rows, cols] = np.einsum("ij,ij->i", normal_c, d)
        cos_inc = np.abs(denom) * inv_len
        plane_id = np.append(self._plane_ids, 0).astype(np.int32)[surf]
        if not all_hit:
            normal[~valid] = 0.0
            cos_inc[~valid] = 0.0
        color = None
        if with_color:
            # pixel footprint on the surface, in level-0 texels (stretched by 1/cos at grazing incidence)
            footprint = depth / (np.float32(K[0, 0] * TEXEL_SIZE_M) * np.maximum(cos_inc, np.float32(0.25)))
            color = self._shade(rot, origin, surf, depth, xn, yn, normal, valid, footprint)
        surf[~valid] = -1
        return RenderResult(depth=depth, normal=normal, plane_id=plane_id, curved_mask=curved_mask,
                            surface_index=surf, color=color, cos_incidence=cos_inc)

    def _torus_hits(self, mask: np.ndarray, surf: np.ndarray, t_mesh: np.ndarray, xn: np.ndarray, yn: np.ndarray,
                    rot: np.ndarray, origin: np.ndarray, depth: np.ndarray, normal: np.ndarray,
                    denom: np.ndarray) -> None:
        """Exact depth and normal of the torus pixels in ``mask`` (updated in place): Newton's method on the
        torus quartic ``(|q|^2 + R^2 - r^2)^2 - 4 R^2 (q_x^2 + q_y^2) = 0`` along each ray, started at the
        tessellation's hit (float64). Where it does not converge (a facet chord outside the ideal surface,
        next to the inner silhouette) the tessellation's depth and facet-free gradient normal are kept."""
        rows, cols = np.nonzero(mask)
        sc = surf[rows, cols]
        d_cam = np.stack([xn[rows, cols], yn[rows, cols], np.ones(len(rows))], axis=1).astype(np.float64)
        d_w = d_cam @ rot.T
        q0 = origin - self._centres[sc]
        big, small = self._radii[sc], self._minor_radii[sc]
        t = t_mesh[rows, cols].astype(np.float64)
        k = big * big - small * small
        for _ in range(8):
            q = q0 + t[:, None] * d_w
            s2 = np.einsum("ij,ij->i", q, q) + k
            f = s2 * s2 - 4 * big * big * (q[:, 0] ** 2 + q[:, 1] ** 2)
            df = 4 * s2 * np.einsum("ij,ij->i", q, d_w) - 8 * big * big * (q[:, 0] * d_w[:, 0] + q[:, 1] * d_w[:, 1])
            step = np.divide(f, df, out=np.zeros_like(f), where=np.abs(df) > 1e-12)
            t = t - np.clip(step, -0.01, 0.01)
        def gradient(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            q = q0 + t[:, None] * d_w
            s2 = np.einsum("ij,ij->i", q, q) + k
            grad = 4 * s2[:, None] * q
            grad[:, :2] -= 8 * (big * big)[:, None] * q[:, :2]
            return s2 * s2 - 4 * big * big * (q[:, 0] ** 2 + q[:, 1] ** 2), grad

        f, grad = gradient(t)
        distance = np.abs(f) / np.maximum(np.linalg.norm(grad, axis=1), 1e-30)  # first-order distance, metres
        ok = (distance < 1e-6) & (np.abs(t - t_mesh[rows, cols]) < 2 * small)
        t = np.where(ok, t, t_mesh[rows, cols])
        _, grad = gradient(t)
        n_c = grad @ rot
        n_c /= np.linalg.norm(n_c, axis=1, keepdims=True)
        facing = np.einsum("ij,ij->i", n_c, d_cam)
        n_c[facing > 0] *= -1
        depth[rows, cols] = t
        normal[rows, cols] = n_c
        denom[rows, cols] = np.einsum("ij,ij->i", n_c, d_cam)

    def _sample_texture(self, map_x: np.ndarray, map_y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear mip-mapped lookup: level ``log2(footprint)`` (pixel footprint in level-0 texels)."""
        lod = np.clip(np.log2(np.maximum(footprint, 1e-6)), 0, TEXTURE_LEVELS - 1).astype(np.float32)
        lower = np.floor(lod).astype(np.int32)
        frac = lod - lower
        out = np.zeros(map_x.shape, dtype=np.float32)
        sampled: dict[int, np.ndarray] = {}

        def level_image(level: int) -> np.ndarray:
            if level not in sampled:
                scale = np.float32(0.5 ** level)
                sampled[level] = cv2.remap(self.texture_levels[level], map_x * scale, map_y * scale, cv2.INTER_LINEAR,
                                           borderMode=cv2.BORDER_WRAP)
            return sampled[level]

        for level in np.flatnonzero(np.bincount(lower.ravel(), minlength=TEXTURE_LEVELS)):
            sel = lower == level
            here, there = level_image(int(level)), level_image(min(int(level) + 1, TEXTURE_LEVELS - 1))
            out[sel] = here[sel] + (there[sel] - here[sel]) * frac[sel]
        return out

    def _shade(self, rot: np.ndarray, origin: np.ndarray, surf: np.ndarray, depth: np.ndarray, xn: np.ndarray,
               yn: np.ndarray, normal: np.ndarray, valid: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Procedural texture (a function of the surface point only) times Lambertian shading of a point light,
        computed in the camera frame."""
        num_surfaces = len(self.surfaces)
        x_c = (xn * depth).astype(np.float32)
        y_c = (yn * depth).astype(np.float32)
        z_c = depth.astype(np.float32)
        # Planar texture coordinates u_k = a_k . X_w + offset_k = (a_k . origin + offset_k) + (R^T a_k) . X_c.
        axes_cam = np.zeros((num_surfaces + 1, 2, 3))
        axes_cam[:-1] = self._uv_axes @ rot
        uv_const = np.zeros((num_surfaces + 1, 2))
        uv_const[:-1] = self._uv_axes @ origin + self._uv_offsets
        axes_cam, uv_const = axes_cam.astype(np.float32), uv_const.astype(np.float32)
        tex_u = uv_const[surf, 0] + axes_cam[surf, 0, 0] * x_c + axes_cam[surf, 0, 1] * y_c + axes_cam[surf, 0, 2] * z_c
        tex_v = uv_const[surf, 1] + axes_cam[surf, 1, 0] * x_c + axes_cam[surf, 1, 1] * y_c + axes_cam[surf, 1, 2] * z_c
        curved = valid & (np.append(self._plane_ids, 1)[surf] == 0)
        if np.any(curved):
            rows, cols = np.nonzero(curved)
            sc = surf[rows, cols]
            points_c = np.stack([x_c[rows, cols], y_c[rows, cols], z_c[rows, cols]], axis=1).astype(np.float64)
            rel = points_c @ rot.T + origin - self._centres[sc]
            radius = self._radii[sc]
            tex_u[rows, cols] = 2.0 * radius * np.arctan2(rel[:, 1], rel[:, 0])
            horizontal = np.hypot(rel[:, 0], rel[:, 1])
            tex_v[rows, cols] = np.where(self._is_sphere[sc], 2.0 * radius * np.arctan2(rel[:, 2], horizontal),
                                         rel[:, 2])
        # BORDER_WRAP tiles the texture for coordinates outside the tile (any multiple of its size).
        map_x = (tex_u * np.float32(1.0 / TEXEL_SIZE_M)).astype(np.float32)
        map_y = (tex_v * np.float32(1.0 / TEXEL_SIZE_M)).astype(np.float32)
        tex = self._sample_texture(map_x, map_y, footprint)
        light = ((self.light - origin) @ rot).astype(np.float32)
        lx, ly, lz = light[0] - x_c, light[1] - y_c, light[2] - z_c
        dist = np.sqrt(lx * lx + ly * ly + lz * lz)
        lambert = np.abs(normal[..., 0] * lx + normal[..., 1] * ly + normal[..., 2] * lz) / dist
        shading = (0.3 + 0.8 * lambert * np.clip(2.5 / dist, 0.0, 1.2)) * (0.35 + 0.9 * tex)
        albedo = np.concatenate([self._albedo, np.zeros((1, 3), np.float32)])[surf]
        color = albedo * (shading * np.float32(255.0))[..., None]
        color[~valid] = 0.0
        return np.clip(color, 0, 255).astype(np.uint8)
