"""Clutter of real rooms for :class:`~cnmprep.synth.scene.Room` (``Room(seed, clutter=True)``).

Furniture stands along the walls, in the 1.3 m wide band the camera never enters (the trajectory of
:func:`~cnmprep.synth.sequence.trajectory` keeps 1.5 m from the walls): a table on thin legs carrying a box
with a sphere sunk into its top, a torus and small boxes; shelves of thin boards with small boxes and a
ring on them; stacks of rotated boxes; chairs; a thin pillar in front of a wall; a torus on the floor; flat
boxes whose tops are seen at grazing angles. Every planar face is its own ground-truth plane (``kind``
"box"), every curved object a sphere, cylinder or torus, so plane ids and curved masks stay exact.

Pieces are built in a wall frame (x along the wall, y into the room, z up) and placed where their footprint
(grown by a margin) overlaps no other object's; a piece that finds no free place after a few tries is left
out. All draws come from the generator given, so a seed gives one room.
"""

from __future__ import annotations

import numpy as np

MARGIN_M = 0.04  # free gap around a footprint
BAND_M = 1.3  # furniture stays this close to the walls (the camera keeps 1.5 m away)
TRIES = 200

_BOX_FACES = {  # corner indices (of the 8 corners, bit 0: +x, bit 1: +y, bit 2: +z) in polygon order
    "bottom": (0, 1, 3, 2), "top": (4, 5, 7, 6), "-y": (0, 1, 5, 4), "+y": (2, 3, 7, 6),
    "-x": (0, 2, 6, 4), "+x": (1, 3, 7, 5),
}


class _Placer:
    """Wall frames and the footprints taken so far (axis-aligned world rectangles)."""

    def __init__(self, room) -> None:
        lx, ly, _ = room.size
        self.size = room.size
        # (origin, along, inward, length) of the four walls
        self.walls = [
            (np.array([0.0, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), ly),
            (np.array([lx, ly]), np.array([0.0, -1.0]), np.array([-1.0, 0.0]), ly),
            (np.array([lx, 0.0]), np.array([-1.0, 0.0]), np.array([0.0, 1.0]), lx),
            (np.array([0.0, ly]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), lx),
        ]
        self.taken: list[np.ndarray] = []
        for surface, vertices in zip(room.surfaces, room._vertices, strict=True):
            if surface.kind in ("wall", "floor", "ceiling"):
                continue
            xy = np.asarray(vertices)[:, :2]
            if surface.kind == "cylinder":  # its mesh is a ring: the footprint is the disc
                xy = np.concatenate([xy, [surface.centre[:2]]])
            self.taken.append(np.array([*xy.min(axis=0), *xy.max(axis=0)]))

    def free(self, rect: np.ndarray) -> bool:
        lo, hi = rect[:2] - MARGIN_M, rect[2:] + MARGIN_M
        if np.any(rect[:2] < 0.0) or np.any(rect[2:] > self.size[:2]):
            return False
        return all(np.any(hi <= t[:2]) or np.any(lo >= t[2:]) for t in self.taken)

    def place(self, rng: np.random.Generator, width: float, depth: float, gap: tuple[float, float],
              yaw_range: float = 0.0) -> _Frame | None:
        """A frame for a piece of ``width`` x ``depth`` (local x in [0, width], y in [0, depth]) standing
        ``gap`` metres from a random wall, turned by up to ``yaw_range`` radians; None when no place is free."""
        for _ in range(TRIES):
            origin, along, inward, length = self.walls[int(rng.integers(4))]
            if length < width + 0.2:
                continue
            start = rng.uniform(0.05, length - width - 0.05)
            frame = _Frame(origin + along * start + inward * rng.uniform(*gap), along, inward,
                           rng.uniform(-yaw_range, yaw_range), (width / 2, depth / 2))
            rect = frame.footprint(width, depth)
            if self.free(rect) and self._in_band(rect):
                self.taken.append(rect)
                return frame
        return None

    def _in_band(self, rect: np.ndarray) -> bool:
        lx, ly = self.size[:2]
        return bool(rect[2] < BAND_M or rect[0] > lx - BAND_M or rect[3] < BAND_M or rect[1] > ly - BAND_M)


class _Frame:
    """Local (x along the wall, y into the room) to world xy: ``p = origin + R(yaw) (x along + y inward)``
    with the yaw about the piece's centre ``pivot``."""

    def __init__(self, origin: np.ndarray, along: np.ndarray, inward: np.ndarray, yaw: float,
                 pivot: tuple[float, float]) -> None:
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        self.along, self.inward = rot @ along, rot @ inward
        centre = origin + along * pivot[0] + inward * pivot[1]
        self.origin = centre - self.along * pivot[0] - self.inward * pivot[1]

    def xy(self, local: np.ndarray) -> np.ndarray:
        local = np.atleast_2d(local)
        return self.origin + local[:, :1] * self.along + local[:, 1:2] * self.inward

    def footprint(self, width: float, depth: float) -> np.ndarray:
        xy = self.xy(np.array([[0, 0], [width, 0], [width, depth], [0, depth]], dtype=np.float64))
        return np.array([*xy.min(axis=0), *xy.max(axis=0)])


def cuboid(room, frame: _Frame, x: tuple[float, float], y: tuple[float, float], z: tuple[float, float],
           rng: np.random.Generator, *, skip: tuple[str, ...] = ("bottom",), yaw: float = 0.0,
           albedo: np.ndarray | None = None, tilt: tuple[float, float, float] | None = None) -> np.ndarray:
    """Add a box spanning local ``x`` x ``y`` (metres, in ``frame``, turned by ``yaw`` about its own centre)
    and world heights ``z``: each face one plane with its outward normal, the faces in ``skip`` left out
    (a face resting on another surface). ``tilt = (radians, y, z)`` turns the whole box about the wall-parallel
    axis through local ``(y, z)`` (positive: the part above the axis leans toward the wall). Returns the world
    (x, y, z) centre of its top face."""
    (x0, x1), (y0, y1) = x, y
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    c, s = np.cos(yaw), np.sin(yaw)
    local = []
    for k in range(4):
        dx = (x1 - x0) / 2 * (1 if k & 1 else -1)
        dy = (y1 - y0) / 2 * (1 if k & 2 else -1)
        local.append([cx + c * dx - s * dy, cy + s * dx + c * dy])
    xy = frame.xy(np.array(local))
    corners = np.array([[*xy[k & 3], z[1] if k & 4 else z[0]] for k in range(8)], dtype=np.float64)
    if tilt is not None:
        corners = _tilted(corners, frame, *tilt)
    centre = corners.mean(axis=0)
    albedo = rng.uniform(0.3, 0.9, 3) if albedo is None else albedo
    for name, order in _BOX_FACES.items():
        if name in skip:
            continue
        quad = corners[list(order)]
        normal = np.cross(quad[1] - quad[0], quad[3] - quad[0])
        if normal @ (quad.mean(axis=0) - centre) < 0:
            normal = -normal
        tint = 1.05 if name == "top" else rng.uniform(0.85, 1.0)
        room._add_quad(quad, normal, "box", rng, np.clip(albedo * tint, 0, 1))
    if tilt is not None:
        return corners[4:].mean(axis=0)
    return np.array([*frame.xy(np.array([cx, cy]))[0], z[1]])


def _tilted(points: np.ndarray, frame: _Frame, angle: float, y: float, z: float) -> np.ndarray:
    """(N, 3) world ``points`` turned by ``angle`` radians about the axis along ``frame``'s wall through its local
    ``(y, z)``: a point above the axis moves toward the wall (local -y) for a positive angle."""
    along = np.array([*frame.along, 0.0])
    inward = np.array([*frame.inward, 0.0])
    pivot = np.array([*frame.xy(np.array([0.0, y]))[0], z])
    rel = points - pivot
    height, depth = rel[:, 2].copy(), rel @ inward
    c, s = np.cos(angle), np.sin(angle)
    new_depth, new_height = c * depth - s * height, s * depth + c * height
    return pivot + (rel @ along)[:, None] * along + new_depth[:, None] * inward + new_height[:, None] * np.array(
        [0.0, 0.0, 1.0])


def _table(room, placer: _Placer, rng: np.random.Generator) -> None:
    width, depth, height = rng.uniform(0.9, 1.2), rng.uniform(0.55, 0.7), rng.uniform(0.72, 0.78)
    frame = placer.place(rng, width, depth, (0.05, 0.3), yaw_range=0.15)
    if frame is None:
        return
    thick, leg = rng.uniform(0.03, 0.04), rng.uniform(0.035, 0.05)
    wood = rng.uniform(0.35, 0.8, 3)
    cuboid(room, frame, (0, width), (0, depth), (height - thick, height), rng, skip=(), albedo=wood)
    inset = 0.05
    for lx0 in (inset, width - inset - leg):
        for ly0 in (inset, depth - inset - leg):
            cuboid(room, frame, (lx0, lx0 + leg), (ly0, ly0 + leg), (0.0, height - thick), rng,
                   skip=("bottom", "top"), albedo=wood * 0.8)
    # a box with a sphere sunk into its top
    bw, bd, bh = rng.uniform(0.26, 0.36), rng.uniform(0.22, 0.3), rng.uniform(0.12, 0.2)
    bx = rng.uniform(0.08, 0.3)
    top = cuboid(room, frame, (bx, bx + bw), (0.1, 0.1 + bd), (height, height + bh), rng)
    r = rng.uniform(0.08, 0.1)
    room._add_sphere(top + np.array([0.0, 0.0, r * rng.uniform(-0.3, 0.3)]), r, rng)
    # a ring lying on the table top
    ring_r, tube = rng.uniform(0.08, 0.11), rng.uniform(0.02, 0.03)
    centre = frame.xy(np.array([rng.uniform(0.55, 0.7) * width, depth * rng.uniform(0.3, 0.45)]))[0]
    room._add_torus(np.array([*centre, height + tube]), ring_r, tube, rng)
    # small boxes (planes of a few hundred to a few thousand pixels)
    for k in range(2):
        sx, sy, sz = rng.uniform(0.08, 0.16), rng.uniform(0.08, 0.14), rng.uniform(0.06, 0.14)
        x0 = width * (0.78 + 0.1 * k) - sx / 2
        y0 = depth * rng.uniform(0.5, 0.7)
        cuboid(room, frame, (x0, x0 + sx), (y0, y0 + sy), (height, height + sz), rng, yaw=rng.uniform(-0.6, 0.6))


def _shelf(room, placer: _Placer, rng: np.random.Generator) -> None:
    width, depth, height = rng.uniform(0.8, 1.2), rng.uniform(0.28, 0.35), rng.uniform(1.5, 1.9)
    frame = placer.place(rng, width, depth, (0.0, 0.02))
    if frame is None:
        return
    board = 0.02
    wood = rng.uniform(0.3, 0.85, 3)
    for x0 in (0.0, width - board):
        cuboid(room, frame, (x0, x0 + board), (0, depth), (0.0, height), rng, albedo=wood)
    levels = np.linspace(0.1, height - board, 4)
    for k, z0 in enumerate(levels):
        cuboid(room, frame, (board, width - board), (0, depth), (z0, z0 + board), rng, skip=(), albedo=wood * 0.95)
        if k == len(levels) - 1:
            continue
        gap = levels[k + 1] - z0 - board
        x = board + 0.04
        while True:  # small boxes along the board
            sx = rng.uniform(0.08, 0.2)
            if x + sx > width - board - 0.03:
                break
            sy, sz = rng.uniform(0.1, depth - 0.05), rng.uniform(0.3, 0.85) * gap
            y0 = rng.uniform(0.0, depth - sy)
            if rng.random() < 0.2 and sx > 0.12:  # a ring instead of a box
                tube = rng.uniform(0.015, 0.025)
                centre = frame.xy(np.array([x + sx / 2, depth / 2]))[0]
                room._add_torus(np.array([*centre, z0 + board + tube]), sx / 2 - tube, tube, rng)
            else:
                cuboid(room, frame, (x, x + sx), (y0, y0 + sy), (z0 + board, z0 + board + sz), rng,
                       yaw=rng.uniform(-0.15, 0.15))
            x += sx + rng.uniform(0.02, 0.12)


def _stack(room, placer: _Placer, rng: np.random.Generator) -> None:
    size = rng.uniform(0.45, 0.65)
    frame = placer.place(rng, size, size, (0.05, 0.4), yaw_range=0.5)
    if frame is None:
        return
    z0, half = 0.0, size / 2
    for _ in range(int(rng.integers(2, 4))):
        h = rng.uniform(0.22, 0.4)
        cuboid(room, frame, (size / 2 - half, size / 2 + half), (size / 2 - half * 0.85, size / 2 + half * 0.85),
               (z0, z0 + h), rng, yaw=rng.uniform(-0.5, 0.5))
        z0 += h
        half *= rng.uniform(0.6, 0.8)


def _chair(room, placer: _Placer, rng: np.random.Generator) -> None:
    seat, height = rng.uniform(0.42, 0.48), rng.uniform(0.44, 0.47)
    frame = placer.place(rng, seat, seat, (0.1, 0.5), yaw_range=0.5)
    if frame is None:
        return
    thick, leg = 0.04, rng.uniform(0.03, 0.04)
    colour = rng.uniform(0.2, 0.8, 3)
    cuboid(room, frame, (0, seat), (0, seat), (height - thick, height), rng, skip=(), albedo=colour)
    for x0 in (0.02, seat - 0.02 - leg):
        for y0 in (0.02, seat - 0.02 - leg):
            cuboid(room, frame, (x0, x0 + leg), (y0, y0 + leg), (0.0, height - thick), rng, skip=("bottom", "top"),
                   albedo=colour * 0.7)
    cuboid(room, frame, (0, seat), (0.0, 0.03), (height, height + rng.uniform(0.35, 0.45)), rng, albedo=colour)


def _pillar(room, placer: _Placer, rng: np.random.Generator) -> None:
    r = rng.uniform(0.06, 0.1)
    frame = placer.place(rng, 2 * r, 2 * r, (0.12, 0.3))
    if frame is not None:
        room._add_cylinder(frame.xy(np.array([r, r]))[0], r, rng)


def _floor_torus(room, placer: _Placer, rng: np.random.Generator) -> None:
    big, tube = rng.uniform(0.15, 0.22), rng.uniform(0.03, 0.05)
    side = 2 * (big + tube)
    frame = placer.place(rng, side, side, (0.1, 0.6))
    if frame is not None:
        room._add_torus(np.array([*frame.xy(np.array([side / 2, side / 2]))[0], tube]), big, tube, rng)


def _flat_box(room, placer: _Placer, rng: np.random.Generator) -> None:
    sx, sy = rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.5)
    frame = placer.place(rng, sx, sy, (0.05, 0.7), yaw_range=0.7)
    if frame is not None:
        cuboid(room, frame, (0, sx), (0, sy), (0.0, rng.uniform(0.03, 0.08)), rng)


def _leaning_board(room, placer: _Placer, rng: np.random.Generator) -> None:
    """A board standing on the floor and leaning back toward the wall, 3-10 deg from upright."""
    width, height, thick = rng.uniform(0.2, 0.45), rng.uniform(0.3, 0.7), rng.uniform(0.015, 0.025)
    angle = np.deg2rad(rng.uniform(3.0, 10.0))
    lean = height * np.sin(angle) + thick
    frame = placer.place(rng, width, lean + 0.02, (0.0, 0.03))
    if frame is not None:
        cuboid(room, frame, (0, width), (lean + 0.02 - thick, lean + 0.02), (0.0, height), rng,
               tilt=(angle, lean + 0.02, 0.0))


def _propped_slab(room, placer: _Placer, rng: np.random.Generator) -> None:
    """A flat slab on the floor with its far edge propped up, its top 3-10 deg from level (a lid, a book)."""
    width, depth, thick = rng.uniform(0.2, 0.4), rng.uniform(0.15, 0.3), rng.uniform(0.02, 0.04)
    angle = np.deg2rad(rng.uniform(3.0, 10.0))
    frame = placer.place(rng, width, depth, (0.1, 0.6), yaw_range=0.5)
    if frame is not None:
        cuboid(room, frame, (0, width), (0, depth), (0.0, thick), rng, tilt=(-angle, depth, 0.0))


def add_clutter(room, rng: np.random.Generator, tilted_rng: np.random.Generator | None = None) -> None:
    """Furnish ``room`` (a :class:`~cnmprep.synth.scene.Room` being built) from ``rng``: one table, one or two
    shelves, one or two stacks of boxes, one or two chairs, a pillar in front of a wall, a torus on the floor
    and two or three flat boxes (each left out when no free place along the walls is found). With
    ``tilted_rng``, then also two boards leaning 3-10 deg from upright and two slabs propped 3-10 deg from level,
    drawn from it alone (the other pieces stay the same)."""
    placer = _Placer(room)
    builders = [_table, _shelf, _stack, _chair, _pillar, _floor_torus]
    builders += [_shelf] * int(rng.integers(0, 2)) + [_stack] * int(rng.integers(0, 2))
    builders += [_chair] * int(rng.integers(0, 2)) + [_flat_box] * int(rng.integers(2, 4))
    for build in builders:
        build(room, placer, rng)
    if tilted_rng is not None:
        for build in (_leaning_board, _propped_slab, _leaning_board, _propped_slab):
            build(room, placer, tilted_rng)
