"""Synthetic RGB-D sequences: a room, a handheld-like trajectory, Kinect-like depth and exact ground truth."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import cast

import cv2
import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.camera import intrinsics_matrix, invalid_pose, scale_intrinsics
from cnmprep.geometry.noise import KINECT_SIGMA0, depth_sigma
from cnmprep.synth.scene import GTPlane, RenderResult, Room

SEVENSCENES_K = intrinsics_matrix(585.0, 585.0, 320.0, 240.0)  # at 640 x 480
SCANNET_K_COLOR = intrinsics_matrix(1170.187988, 1170.187988, 647.75, 483.75)  # at 1296 x 968
FPS = 30.0
CORRELATED_KINECT_NOISE = {"depth_noise_scale": 1.8, "depth_noise_fields": ((0.3, 2.5), (0.55, 35.0))}
"""The depth noise structure measured on real Kinect v1 frames (7-Scenes RedKitchen seq-01, every 5th of frames
150-199, residuals of the planes ``build-cnm`` labels against each plane refitted in the frame, in units of
``depth_sigma``): standard deviation 1.6 and autocorrelation 0.80, 0.72, 0.59, 0.46, 0.38, 0.27 at 1, 2, 4, 8,
16, 32 px. These settings (sigma x 1.8: 15 % of the variance independent per pixel, 30 % smoothed over 2.5 px,
55 % over 35 px, :class:`SynthConfig` ``depth_noise_fields``) give, measured the same way on synthetic clutter
(seeds 5 and 8), 1.52-1.58 and 0.77-0.79, 0.72-0.74, 0.59-0.62, 0.42-0.44, 0.35-0.38, 0.26-0.29: the refit in the
frame absorbs part of the widest part, in both. An upper bound of the sensor's own noise: the real residuals
also hold the surfaces' departures from planes and the labels' errors at their borders."""


@dataclass(frozen=True)
class SynthConfig:
    """Settings of one synthetic sequence (every field is saved with what it produces).

    Attributes:
        seed: room layout, texture, trajectory and noise all derive from it.
        num_frames: number of frames (>= 1).
        width, height: depth-camera image size in pixels (also the size of ``color`` in a frame).
        noise: Kinect-like depth noise and holes, and colour sensor noise; False gives exact depth.
        fx, fy, cx, cy: depth-camera intrinsics in pixels; None = the 7-Scenes default camera
            (585, 585, 320, 240 at 640 x 480) scaled exactly to ``width`` x ``height``.
        color_width, color_height: size of the separate colour camera of the ScanNet layouts.
        max_range: metres; depth (and ground-truth depth) beyond it is 0, like a sensor's range limit.
        depth_noise_coeff: axial noise sigma = coeff * z^2 (metres), Kinect v1's 1.425e-3.
        depth_noise_scale: multiplies that sigma (the standard deviation of the noise actually added).
        depth_noise_fields: spatially correlated parts of the noise, ``(share, smoothing_px)`` each: that share of
            its variance is white noise smoothed by a Gaussian of ``smoothing_px`` pixels (standard deviation;
            autocorrelation ``exp(-lag^2 / (4 smoothing_px^2))``), scaled to unit variance; the rest
            (1 - the shares' sum) is independent per pixel. Empty (the default): independent per pixel, as
            the noise model ``build-cnm`` assumes. :data:`CORRELATED_KINECT_NOISE` is the structure measured
            on real Kinect frames.
        hole_fraction: fraction of pixels dropped in random blobs (before grazing-angle dropouts).
        grazing_cos: pixels whose |cos(incidence)| is below this get no depth.
        invalid_pose_frames: frame ids whose pose is lost (all NaN in the sequence and in written layouts).
        step_scale: multiplies the camera speed (1.0: about 0.2 m between frames 10 apart).
        clutter: furnish the room (:mod:`cnmprep.synth.clutter`: tables on thin legs, shelves, stacked boxes,
            chairs, a sphere sunk into a box top, a pillar in front of a wall, tori, flat boxes, many small
            planes); False gives the plain room (walls, floor, ceiling, three boxes, two panels, four curved
            objects).
        tilted: with ``clutter``, also small planes tilted 3-10 deg from upright or level (leaning boards,
            propped slabs), against which the scan planes' snap to the vertical is measured; the rest of the room
            is the same as without them.
    """

    seed: int = 0
    num_frames: int = 30
    width: int = 640
    height: int = 480
    noise: bool = True
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    color_width: int = 1296
    color_height: int = 968
    max_range: float = 4.5
    depth_noise_coeff: float = KINECT_SIGMA0
    depth_noise_scale: float = 1.0
    depth_noise_fields: tuple[tuple[float, float], ...] = ()
    hole_fraction: float = 0.03
    grazing_cos: float = 0.08
    invalid_pose_frames: tuple[int, ...] = ()
    step_scale: float = 1.0
    clutter: bool = False
    tilted: bool = False

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise InputError(f"num_frames must be >= 1, got {self.num_frames}")
        if self.tilted and not self.clutter:
            raise InputError("SynthConfig.tilted: expected clutter=True (the tilted pieces are clutter), got "
                             "clutter=False")
        if min(self.width, self.height, self.color_width, self.color_height) < 8:
            raise InputError(f"image sizes must be at least 8 px, got depth {self.width}x{self.height}, "
                             f"colour {self.color_width}x{self.color_height}")
        if self.max_range <= 0 or self.depth_noise_coeff < 0 or not 0 <= self.hole_fraction < 1:
            raise InputError(f"expected max_range > 0, depth_noise_coeff >= 0, 0 <= hole_fraction < 1, got "
                             f"{self.max_range}, {self.depth_noise_coeff}, {self.hole_fraction}")
        fields = tuple((float(share), float(px)) for share, px in self.depth_noise_fields)
        object.__setattr__(self, "depth_noise_fields", fields)
        shares = [share for share, _ in fields]
        if (not np.isfinite(self.depth_noise_scale) or self.depth_noise_scale <= 0
                or not all(0 < share <= 1 and np.isfinite(px) and px > 0 for share, px in fields)
                or sum(shares) > 1 + 1e-9):
            raise InputError(f"expected depth_noise_scale > 0 and depth_noise_fields of (share in (0, 1], "
                             f"smoothing_px > 0) with shares summing to at most 1, got {self.depth_noise_scale}, "
                             f"{self.depth_noise_fields}")
        intrinsics = (self.fx, self.fy, self.cx, self.cy)
        if any(v is None for v in intrinsics) and not all(v is None for v in intrinsics):
            raise InputError(f"give all of fx, fy, cx, cy or none, got {intrinsics}")
        object.__setattr__(self, "invalid_pose_frames", tuple(int(i) for i in self.invalid_pose_frames))
        outside = [i for i in self.invalid_pose_frames if not 0 <= i < self.num_frames]
        if outside:
            raise InputError(f"invalid_pose_frames must be frame ids in 0..{self.num_frames - 1}, got {outside}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 depth-camera intrinsics at ``width`` x ``height``."""
        if self.fx is None:
            return scale_intrinsics(SEVENSCENES_K, (640, 480), (self.width, self.height))
        return intrinsics_matrix(cast(float, self.fx), cast(float, self.fy), cast(float, self.cx),
                                 cast(float, self.cy))

    @property
    def K_color(self) -> np.ndarray:
        """(3, 3) float64 intrinsics of the ScanNet-like colour camera at ``color_width`` x ``color_height``."""
        return scale_intrinsics(SCANNET_K_COLOR, (1296, 968), (self.color_width, self.color_height))

    def to_dict(self) -> dict:
        out = asdict(self)
        out["invalid_pose_frames"] = list(self.invalid_pose_frames)
        out["depth_noise_fields"] = [list(part) for part in self.depth_noise_fields]
        return out


@dataclass
class SynthFrame:
    """One synthetic frame. Sizes (H, W) = (config.height, config.width).

    Attributes:
        frame_id: index in the sequence.
        color: (H, W, 3) uint8 RGB seen by the depth camera (procedural texture, shading, sensor noise).
        depth: (H, W) float32 metres, Kinect-like (noise, holes, range limit), 0 = invalid.
        depth_gt: (H, W) float32 exact z depth in metres, 0 where no hit or beyond ``max_range``.
        normal_gt: (H, W, 3) float32 exact unit normals in the camera frame facing the camera, 0 where
            ``depth_gt`` is 0.
        plane_id: (H, W) int32 plane instance id (global per scene), 0 = curved surface or ``depth_gt`` 0.
        curved_mask: (H, W) bool, pixels on spheres and cylinders (False where ``depth_gt`` is 0).
        cam_to_world: (4, 4) float64 pose as a dataset would record it: all NaN for an invalid-pose frame.
        true_cam_to_world: (4, 4) float64 pose the frame was rendered from (always finite).
        timestamp: seconds (frame_id / 30).
    """

    frame_id: int
    color: np.ndarray
    depth: np.ndarray
    depth_gt: np.ndarray
    normal_gt: np.ndarray
    plane_id: np.ndarray
    curved_mask: np.ndarray
    cam_to_world: np.ndarray
    true_cam_to_world: np.ndarray
    timestamp: float

    @property
    def pose_valid(self) -> bool:
        return bool(np.all(np.isfinite(self.cam_to_world)))


@dataclass
class SynthSequence:
    """A generated sequence with its scene, so more views (e.g. the colour camera) can be rendered.

    Attributes:
        config: the settings that produced it.
        K: (3, 3) float64 depth-camera intrinsics.
        frames: the frames in order (a list, or :class:`LazyFrames` that renders each frame when indexed).
        planes: ground-truth planes of the scene (ids as in ``SynthFrame.plane_id``).
        room: the scene; ``room.render(pose, K, w, h)`` renders any view.
    """

    config: SynthConfig
    K: np.ndarray
    frames: Sequence[SynthFrame]
    planes: list[GTPlane]
    room: Room = field(repr=False)

    @property
    def K_color(self) -> np.ndarray:
        return self.config.K_color

    def plane(self, plane_id: int) -> GTPlane:
        """The ground-truth plane with the given id."""
        for p in self.planes:
            if p.id == plane_id:
                return p
        raise InputError(f"plane id {plane_id} not in 1..{len(self.planes)}")

    def render_color_camera(self, index: int) -> np.ndarray:
        """(color_height, color_width, 3) uint8 RGB of frame ``index`` seen by the separate colour camera
        (same pose, intrinsics ``K_color``), with the same sensor noise model as ``frames[i].color``
        (deterministic under the seed) unless ``config.noise`` is False."""
        if not 0 <= index < len(self.frames):
            raise InputError(f"frame index must be in 0..{len(self.frames) - 1}, got {index}")
        cfg = self.config
        frame = self.frames[index]
        color = self.room.render(frame.true_cam_to_world, cfg.K_color, cfg.color_width, cfg.color_height).color
        if color is None:
            raise InputError("render_color_camera: the renderer returned no colour")
        if cfg.noise:
            color = add_color_noise(color, np.random.default_rng([int(cfg.seed), int(frame.frame_id), 9]))
        return color


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """(4, 4) float64 camera-to-world of an OpenCV camera at ``eye`` looking at ``target`` (world z up).

    Args:
        eye, target: (3,) world points in metres (not vertically aligned).
        roll: rotation about the viewing axis in radians.
    """
    forward = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(right) < 1e-9:
        raise InputError("look_at: the viewing direction is vertical; no unique camera frame")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


def trajectory(room_size: np.ndarray, num_frames: int, seed: int, step_scale: float = 1.0) -> np.ndarray:
    """(N, 4, 4) float64 smooth handheld-like camera-to-world poses inside the room, looking outwards.

    The camera wanders in the central part of the floor plan at 1.3-1.55 m height while panning slowly
    (about 1 degree per frame) with a slight downward pitch and a small roll; 10 frames apart it moves
    typically 0.1-0.3 m, like ScanNet's handheld captures.
    """
    check_array("room_size", np.asarray(room_size), shape=(3,), dtype_kind="fiu")
    if num_frames < 1:
        raise InputError(f"num_frames must be >= 1, got {num_frames}")
    rng = np.random.default_rng([int(seed), 91])
    lx, ly, _ = room_size
    centre = np.array([lx / 2, ly / 2])
    amp = np.array([lx / 2 - 1.5, ly / 2 - 1.5]) * rng.uniform(0.7, 1.0, 2)
    phase = rng.uniform(0, 2 * np.pi, 6)
    frames = np.arange(num_frames, dtype=np.float64) * step_scale
    w_pos = 0.035
    x = centre[0] + amp[0] * np.sin(w_pos * frames + phase[0])
    y = centre[1] + amp[1] * np.sin(0.8 * w_pos * frames + phase[1])
    z = 1.42 + 0.12 * np.sin(0.6 * w_pos * frames + phase[2])
    yaw = rng.uniform(0, 2 * np.pi) + 0.016 * frames + 0.25 * np.sin(0.02 * frames + phase[3])
    pitch = -0.28 + 0.12 * np.sin(0.03 * frames + phase[4])
    roll = 0.04 * np.sin(0.05 * frames + phase[5])
    poses = np.empty((num_frames, 4, 4))
    for i in range(num_frames):
        eye = np.array([x[i], y[i], z[i]])
        direction = np.array([np.cos(yaw[i]) * np.cos(pitch[i]), np.sin(yaw[i]) * np.cos(pitch[i]),
                              np.sin(pitch[i])])
        poses[i] = look_at(eye, eye + direction, roll[i])
    return poses


def kinect_depth(depth_gt: np.ndarray, cos_incidence: np.ndarray, config: SynthConfig,
                 rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 noisy sensor depth from exact depth: Gaussian axial noise of sigma
    ``depth_noise_scale * coeff * z^2`` (independent per pixel, or with the correlated parts of
    ``depth_noise_fields``), blob holes covering ``hole_fraction`` of the image, grazing-angle dropouts,
    0 = invalid. The holes are the same whatever the noise's structure (drawn before its correlated parts).
    """
    check_array("depth_gt", depth_gt, ndim=2, dtype_kind="f")
    check_array("cos_incidence", cos_incidence, shape=depth_gt.shape, dtype_kind="f")
    h, w = depth_gt.shape
    sigma = depth_sigma(depth_gt, config.depth_noise_coeff)  # float32: a Python float is weak
    if config.depth_noise_scale != 1.0:
        sigma = sigma * np.float32(config.depth_noise_scale)
    noise = rng.standard_normal((h, w), dtype=np.float32)
    blobs = cv2.resize(rng.random((max(2, h // 24), max(2, w // 24))).astype(np.float32), (w, h),
                       interpolation=cv2.INTER_CUBIC)
    if config.depth_noise_fields:
        noise *= np.float32(np.sqrt(max(1.0 - sum(share for share, _ in config.depth_noise_fields), 0.0)))
        for share, smoothing_px in config.depth_noise_fields:
            noise += np.float32(np.sqrt(share)) * smooth_unit_noise(rng, (h, w), smoothing_px)
    depth = depth_gt + noise * sigma
    holes = blobs < np.quantile(blobs, config.hole_fraction) if config.hole_fraction > 0 else np.zeros((h, w), bool)
    holes |= cos_incidence < config.grazing_cos
    depth[holes | (depth_gt <= 0)] = 0.0
    return np.clip(depth, 0.0, None).astype(np.float32)


def smooth_unit_noise(rng: np.random.Generator, shape: tuple[int, int], smoothing_px: float) -> np.ndarray:
    """(H, W) float32 white noise smoothed by a Gaussian of ``smoothing_px`` pixels (standard deviation) and scaled
    to unit variance by the kernel's norm; drawn with a margin of 3 ``smoothing_px`` cropped off, so that the
    borders are like the rest."""
    radius = int(np.ceil(3 * smoothing_px))
    kernel = cv2.getGaussianKernel(2 * radius + 1, smoothing_px).astype(np.float64)
    norm = float(np.sum(kernel ** 2))  # the separable 2-D kernel's sum of squares is norm ** 2
    white = rng.standard_normal((shape[0] + 2 * radius, shape[1] + 2 * radius), dtype=np.float32)
    smooth = cv2.sepFilter2D(white, -1, kernel, kernel, borderType=cv2.BORDER_REFLECT)
    return (smooth[radius:-radius, radius:-radius] / np.float32(norm)).astype(np.float32)


def add_color_noise(color: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    """(H, W, 3) uint8 colour with Gaussian sensor noise of ``sigma`` grey levels, rounded and clipped."""
    noisy = color + np.rint(rng.standard_normal(color.shape, dtype=np.float32) * np.float32(sigma))
    return np.clip(noisy, 0, 255).astype(np.uint8)


def _render_frame(room: Room, config: SynthConfig, K: np.ndarray, frame_id: int,
                  pose: np.ndarray) -> SynthFrame:
    view: RenderResult = room.render(pose, K, config.width, config.height)
    beyond = view.depth > config.max_range  # out of the sensor's range: no ground truth there either
    depth_gt = np.where(beyond, np.float32(0.0), view.depth)
    view.normal[beyond] = 0.0
    view.plane_id[beyond] = 0
    view.curved_mask[beyond] = False
    color = view.color
    if color is None:
        raise InputError("the renderer returned no colour")
    depth = depth_gt.copy()
    if config.noise:
        rng = np.random.default_rng([int(config.seed), int(frame_id), 5])
        depth = kinect_depth(depth_gt, view.cos_incidence, config, rng)
        color = add_color_noise(color, rng)
    recorded = invalid_pose() if frame_id in config.invalid_pose_frames else pose.copy()
    return SynthFrame(frame_id=frame_id, color=color, depth=depth, depth_gt=depth_gt, normal_gt=view.normal,
                      plane_id=view.plane_id, curved_mask=view.curved_mask, cam_to_world=recorded,
                      true_cam_to_world=pose.copy(), timestamp=frame_id / FPS)


class LazyFrames(Sequence):
    """Frames of a sequence rendered when indexed, keeping only the most recent one in memory, so long
    sequences can be written frame by frame (rendering is deterministic: a frame rendered twice is identical).
    """

    def __init__(self, room: Room, config: SynthConfig, K: np.ndarray, poses: np.ndarray) -> None:
        self._room, self._config, self._K, self._poses = room, config, K, poses
        self._cached: tuple[int, SynthFrame] | None = None

    def __len__(self) -> int:
        return len(self._poses)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {len(self)} frames")
        index %= len(self)
        if self._cached is None or self._cached[0] != index:
            self._cached = (index, _render_frame(self._room, self._config, self._K, index, self._poses[index]))
        return self._cached[1]


def generate_sequence(config: SynthConfig, lazy: bool = False) -> SynthSequence:
    """Render a whole synthetic sequence (deterministic under ``config.seed``).

    Args:
        config: :class:`SynthConfig`.
        lazy: if True, ``frames`` renders each frame when it is indexed and keeps only the last one (memory
            flat in ``num_frames``; for writing long sequences); otherwise every frame is rendered now.
    Returns:
        :class:`SynthSequence` with ``num_frames`` frames at ``width`` x ``height``.
    """
    if not isinstance(config, SynthConfig):
        raise InputError(f"config: expected SynthConfig, got {type(config).__name__}")
    room = Room(config.seed, clutter=config.clutter, tilted=config.tilted)
    K = config.K
    poses = trajectory(room.size, config.num_frames, config.seed, config.step_scale)
    frames: Sequence[SynthFrame] = LazyFrames(room, config, K, poses)
    if not lazy:
        frames = [frames[i] for i in range(config.num_frames)]
    return SynthSequence(config=config, K=K, frames=frames, planes=list(room.planes), room=room)
