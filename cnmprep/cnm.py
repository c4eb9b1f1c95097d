"""Building the CNM ground truth of a scan: one job per scan, writing ``<out_dir>/<scan>.h5`` atomically.

The input is an existing shard (its frames, colour bytes and poses are copied untouched) or a raw scan
(converted on the way, as ``cnmprep convert`` does). Every frame gets local normals
(:func:`~cnmprep.geometry.normals.normals_from_depth`), planes
(:func:`~cnmprep.geometry.planes.segment_planes`, seeded with ``config.seed + frame_id``) and the CNM
(:func:`~cnmprep.geometry.cnm.combine_normals`). Normals are computed from the depth exactly as the
shard stores it (millimetre steps), so a raw scan and its converted shard give identical outputs.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cnmprep.cnm_input import frames_of
from cnmprep.cnm_scan import PlaneTableBuilder, apply_scan_planes, mesh_frame_planes
from cnmprep.convert import ConvertConfig
from cnmprep.errors import DatasetError, InputError, check_number
from cnmprep.files import file_sha256, remove_stale_temporaries
from cnmprep.formats.schema import DEPTH_SCALE, MAX_SCAN_PLANE_ID, PLANE_SCOPES, quantize_depth
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import camera_motion
from cnmprep.geometry.cnm import CNM_MODES, apply_plane_normals, cnm_plane_normals, cnm_statistics
from cnmprep.geometry.noise import KINECT_SIGMA0
from cnmprep.geometry.normals import NormalConfig, estimate_normals
from cnmprep.geometry.planes import METHODS as PLANE_METHODS
from cnmprep.geometry.planes import PlaneConfig, segment_planes
from cnmprep.geometry.planes.config import REFERENCE_PIXELS
from cnmprep.geometry.planes.mesh import MeshPlaneConfig, segment_mesh
from cnmprep.geometry.planes.mesh_io import MESH_SUFFIX, load_mesh
from cnmprep.geometry.planes.scan import ScanPlaneConfig, ScanPlanes
from cnmprep.names import check_scan_name, path_under
from cnmprep.progress import report_frames

DEFAULT_PLANE_SCOPE = "scan"
"""The ``plane_scope`` of :class:`CnmConfig` and ``build-cnm`` by default (see the README for the measures)."""
STAT_KEYS = ("planar_coverage", "num_planes", "plane_residual_m", "cnm_local_angle_deg", "normal_valid_fraction",
             "plane_fallback")
"""Per-frame statistics of a CNM shard. ``plane_fallback`` is 1 for a frame of a scan-scope build whose pose is
invalid (it keeps its own planes, not the scan's), else 0."""


@dataclass
class CnmConfig:
    """Settings of the CNM ground truth; saved in each shard's ``cnm_config`` attribute and the manifest.

    Attributes:
        normal_window: odd window size (pixels) of a fixed-window local normal fit, or None for the
            adaptive window chosen per pixel from the noise model (the default; for sensor depth).
        edge_threshold: depth-discontinuity gate of the local normals (relative depth change per pixel of
            offset, see :func:`~cnmprep.geometry.normals.normals_from_depth`); None = its default.
        noise_sigma0: depth noise model ``sigma(z) = noise_sigma0 * z**2`` (metres) used by the normals.
        max_depth: depths at or beyond it (metres) are ignored by the normals.
        planes: plane segmentation method, ``"ransac"`` or ``"grow"``.
        plane_config: settings of the plane segmentation.
        cnm_mode: ``"fit"`` (the plane normal fitted to the plane's points; default: on noisy synthetic
            rooms its error on planar pixels is 0.1-0.2 deg against 0.5-0.8 deg for the mean) or ``"mean"``
            (each plane's renormalised mean local normal, the paper's CNM).
        seed: frame ``i`` is segmented with seed ``seed + frame_id``.
        plane_scope: ``"frame"``: plane ids and normals per frame; ``"scan"``: the frames' planes are associated
            across the scan in the world frame (:mod:`cnmprep.geometry.planes.scan`), one id per physical plane
            in every frame (ids index the shard's plane table), and planar pixels take the scan plane's normal
            (fitted on all views) rotated into the camera. Frames without a valid pose keep per-frame planes.
        scan_planes: settings of the association (scan scope).
        keyframe_m, keyframe_deg: scan scope: a frame with a valid pose gets its own planes segmented and
            associated (a keyframe) when its camera is at least ``keyframe_m`` metres from, or turned at least
            ``keyframe_deg`` degrees from, the last keyframe's; every frame gets the scan planes rendered. Video
            at 30 frames/s moves millimetres a frame, so 0.05 and 5 skip most frames' segmentation (faster), at the
            cost of small planes seen well only between keyframes (docs/scan_planes.md). 0 in either (the
            default): every frame is a keyframe. Frames without a pose always segment their own planes.
        scan_segment_stride: scan scope: a frame with a valid pose has its own planes (which only seed the scan planes
            and the multi-view search's points; the scan planes rendered into the frame are its output) segmented
            on every n-th pixel in both directions (:func:`~cnmprep.geometry.planes.segment_planes` ``stride``),
            n given at 640x480 and scaled with the image's side, rounded down (:func:`segment_stride`). At 2 the
            proposers, the labelling grid and the curvature sample see the pixels they see at full size; only the
            boundary refinement runs at half size: on the validation rooms the same planes within 0.0001 IoU,
            7 ms a frame less (docs/scan_planes.md); at 4 it is skipped and the scan planes' normals are worse.
            1: full resolution. Frame scope and frames without a pose (whose own planes are their output) always
            segment at full resolution.
        mesh_planes: settings of the segmentation of a scan's mesh into planes (:mod:`cnmprep.geometry.planes.mesh`),
            set when the scan planes come from a mesh (``build-cnm --mesh``: the ``mesh`` of :class:`CnmTask`), None
            otherwise (then absent from :meth:`to_dict`).
    """

    normal_window: int | None = None
    edge_threshold: float | None = None
    noise_sigma0: float = KINECT_SIGMA0
    max_depth: float = 10.0
    planes: str = "ransac"
    plane_config: PlaneConfig = field(default_factory=PlaneConfig)
    cnm_mode: str = "fit"
    seed: int = 0
    plane_scope: str = DEFAULT_PLANE_SCOPE
    scan_planes: ScanPlaneConfig = field(default_factory=ScanPlaneConfig)
    keyframe_m: float = 0.0
    keyframe_deg: float = 0.0
    scan_segment_stride: int = 2
    mesh_planes: MeshPlaneConfig | None = None

    def __post_init__(self) -> None:
        if isinstance(self.mesh_planes, dict):
            self.mesh_planes = MeshPlaneConfig(**self.mesh_planes)
        if self.mesh_planes is not None and not isinstance(self.mesh_planes, MeshPlaneConfig):
            raise InputError(f"mesh_planes: expected None or a MeshPlaneConfig, got {type(self.mesh_planes).__name__}")
        if self.mesh_planes is not None and self.plane_scope != "scan":
            raise InputError("mesh_planes: planes from a mesh need plane_scope='scan'")
        if self.plane_scope not in PLANE_SCOPES:
            raise InputError(f"plane_scope: expected one of {PLANE_SCOPES}, got {self.plane_scope!r}")
        if isinstance(self.scan_planes, dict):
            self.scan_planes = ScanPlaneConfig(**self.scan_planes)
        if not isinstance(self.scan_planes, ScanPlaneConfig):
            raise InputError(f"scan_planes: expected a ScanPlaneConfig, got {type(self.scan_planes).__name__}")
        w = self.normal_window
        if w is not None and (isinstance(w, bool) or not isinstance(w, int | np.integer) or w < 3 or w % 2 == 0):
            raise InputError(f"normal_window: expected None (adaptive) or an odd integer >= 3, got {w!r}")
        if self.edge_threshold is not None and not self.edge_threshold > 0:
            raise InputError(f"edge_threshold: expected None or > 0, got {self.edge_threshold!r}")
        if not self.noise_sigma0 > 0:
            raise InputError(f"noise_sigma0: expected > 0, got {self.noise_sigma0!r}")
        if not self.max_depth > 0:
            raise InputError(f"max_depth: expected > 0 metres, got {self.max_depth!r}")
        if self.planes not in PLANE_METHODS:
            raise InputError(f"planes: expected one of {PLANE_METHODS}, got {self.planes!r}")
        if isinstance(self.plane_config, dict):
            self.plane_config = PlaneConfig(**self.plane_config)
        if not isinstance(self.plane_config, PlaneConfig):
            raise InputError(f"plane_config: expected a PlaneConfig, got {type(self.plane_config).__name__}")
        if self.cnm_mode not in CNM_MODES:
            raise InputError(f"cnm_mode: expected one of {CNM_MODES}, got {self.cnm_mode!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise InputError(f"seed: expected an integer >= 0, got {self.seed!r}")
        for name in ("keyframe_m", "keyframe_deg"):
            check_number(name, getattr(self, name), ">= 0", lambda v: v >= 0)
        s = self.scan_segment_stride
        if isinstance(s, bool) or not isinstance(s, int | np.integer) or not 1 <= s <= 8:
            raise InputError(f"scan_segment_stride: expected an integer in [1, 8], got {s!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (the plane settings nested under ``plane_config``; ``mesh_planes`` only when
        set, so that the settings of builds without a mesh read as before)."""
        out = asdict(self)
        if self.mesh_planes is None:
            out.pop("mesh_planes")
        return out

    def normal_config(self) -> NormalConfig:
        """The :class:`~cnmprep.geometry.normals.NormalConfig` of these settings."""
        if self.normal_window is None:
            return NormalConfig(adaptive=True, noise_sigma0=self.noise_sigma0, max_depth=self.max_depth,
                                edge_threshold=self.edge_threshold)
        return NormalConfig(window=int(self.normal_window), noise_sigma0=self.noise_sigma0,
                            max_depth=self.max_depth, edge_threshold=self.edge_threshold)


@dataclass
class CnmTask:
    """One scan to build the CNM of (picklable).

    Attributes:
        source: an existing shard file (``convert_config`` None) or a raw scan path (folder or ``.sens``).
        scan: scan name, also the output shard's file stem.
        out_dir: folder of the output shards; must not hold the input shard itself.
        config: the CNM settings.
        convert_config: how a raw scan is converted (None for a shard input).
        dataset: the raw scan's dataset name (``scannet``, ``7scenes``, ``sun3d``), or the shard's.
        device: where the local normals are computed, ``"auto"``, ``"cpu"`` or ``"cuda"`` (resolved in
            the process that runs the job; not a setting of the output: CPU and CUDA agree within the
            tolerance of ``tests/test_gpu.py``).
        mesh: the scan's mesh (e.g. ScanNet's ``<scan>_vh_clean_2.ply``) its planes are segmented from, in the
            world frame of the poses (``config.mesh_planes`` then holds the settings; None when unset), or None:
            the scan planes come from the frames (:mod:`cnmprep.geometry.planes.scan`).
    """

    source: str
    scan: str
    out_dir: str
    config: CnmConfig = field(default_factory=CnmConfig)
    convert_config: ConvertConfig | None = None
    dataset: str = ""
    device: str = "cpu"
    mesh: str | None = None

    @property
    def shard_path(self) -> Path:
        return path_under(self.out_dir, f"{check_scan_name(self.scan, self.source)}.h5")


MESH_AUTO = "auto"
"""``build-cnm --mesh auto``: each scan's mesh is ``<scan>_vh_clean_2.ply`` beside its input (:func:`mesh_path`)."""


def mesh_path(template: str, scan: str, source: str | Path) -> Path:
    """The mesh of one scan for ``build-cnm --mesh``.

    Args:
        template: :data:`MESH_AUTO` (ScanNet's ``<scan>_vh_clean_2.ply`` in the folder of the input file, e.g. the
            ``.sens``, or inside the input folder), a path with ``{scan}`` (replaced by the scan name), or the path
            of one mesh (for a single scan).
        scan: the scan name; checked (:func:`~cnmprep.names.check_scan_name`), so it adds no folder to the path.
        source: the scan's input (a file or a folder).
    Returns:
        The path (not checked for existence: a missing mesh fails that scan's job, naming the file).
    """
    name = check_scan_name(scan, source)
    if not isinstance(template, str) or not template:
        raise InputError(f"mesh: expected {MESH_AUTO!r} or a path (with {{scan}}), got {template!r}")
    if template == MESH_AUTO:
        folder = Path(source) if Path(source).is_dir() else Path(source).parent
        return path_under(folder, f"{name}{MESH_SUFFIX}")
    return Path(template.replace("{scan}", name))


def compute_frame_cnm(depth: np.ndarray, K: np.ndarray, config: CnmConfig, frame_seed: int, *,
                      cnm_image: bool = True, device: str | torch.device = "cpu", planes: bool = True,
                      cnm_table: bool = True, plane_stride: int = 1) -> dict[str, Any]:
    """Local normals, planes and CNM of one frame.

    Args:
        depth: (H, W) float depth in metres, 0 = invalid.
        K: (3, 3) intrinsics in pixels at the frame's size.
        config: the CNM settings.
        frame_seed: seed of the plane segmentation (``config.seed + frame_id`` in a scan).
        cnm_image: also return the (H, W, 3) CNM (``False``: only its ``plane_normals`` table, which is
            what a shard stores).
        device: where the local normals are computed (``"cpu"``, ``"cuda"``, ``"auto"`` or a torch.device;
            see :func:`~cnmprep.geometry.normals.estimate_normals`).
        planes: segment the frame's planes (``False``: no planes, for a frame whose planes come from elsewhere,
            e.g. the scan's mesh).
        cnm_table: compute the CNM normals and statistics of these planes (``False``: for planes a second pass
            replaces, as in scan scope: ``plane_normals`` are zeros, ``plane_residual_m`` and
            ``cnm_local_angle_deg`` NaN; needs ``cnm_image=False``).
        plane_stride: the planes are segmented on every ``plane_stride``-th pixel and returned at full size
            (:func:`~cnmprep.geometry.planes.segment_planes` ``stride``; scan scope's ``scan_segment_stride``).
    Returns:
        ``normal`` (H, W, 3) float32 local normals (camera frame, facing the camera, 0 = undefined),
        ``valid`` (H, W) bool, ``plane`` (H, W) int32 (0 = not planar), ``plane_params`` (P, 4) float64
        ``(n, d)`` with ``n . X = d``, ``plane_normals`` (P, 3) float32 each plane's CNM normal,
        ``cnm`` (H, W, 3) float32 (with ``cnm_image``), ``stats`` dict of :data:`STAT_KEYS`.
        A frame without valid depth gives zero normals, no planes and zero coverage.
    """
    if not isinstance(config, CnmConfig):
        raise InputError(f"config: expected a CnmConfig, got {type(config).__name__}")
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise InputError(f"depth: expected shape (H, W), got {depth.shape}")
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    h, w = depth.shape
    normal, valid = estimate_normals(depth, np.asarray(K, dtype=np.float64), config=config.normal_config(),
                                     device=device)
    if valid.any() and planes:
        seg = segment_planes(depth, np.asarray(K, dtype=np.float64), normal, valid, method=config.planes,
                             config=config.plane_config, seed=int(frame_seed), stride=plane_stride)
        labels, params = seg.labels.astype(np.int32), np.asarray(seg.params, dtype=np.float64).reshape(-1, 4)
    else:
        labels, params = np.zeros((h, w), dtype=np.int32), np.zeros((0, 4), dtype=np.float64)
    if cnm_table:
        table = cnm_plane_normals(normal, valid, labels, params, mode=config.cnm_mode)
        stats = cnm_statistics(normal, valid, labels, None, depth=depth, K=K, params=params, plane_normals=table)
    else:  # the planes are replaced later (scan scope): only the coverage of these, as cnm_statistics gives it
        table = np.zeros((len(params), 3), dtype=np.float32)
        num_valid = int(np.count_nonzero(valid))
        stats = {"planar_coverage": float(np.count_nonzero(valid & (labels > 0)) / num_valid) if num_valid else 0.0,
                 "num_planes": float(int(labels.max()) if labels.size else 0), "plane_residual_m": float("nan"),
                 "cnm_local_angle_deg": float("nan")}
    stats["normal_valid_fraction"] = float(valid.sum() / max(int((depth > 0).sum()), 1))
    stats["plane_fallback"] = 0.0  # one frame on its own: its planes are its own by design
    out = {"normal": normal, "valid": valid, "plane": labels, "plane_params": params, "plane_normals": table,
           "stats": {k: stats[k] for k in STAT_KEYS}}
    if cnm_image:
        if not cnm_table:
            raise InputError("compute_frame_cnm: cnm_image needs cnm_table")
        out["cnm"] = apply_plane_normals(normal, valid, labels, table)
    return out


def cnm_settings(task: CnmTask) -> dict[str, Any]:
    """The settings a shard records as its ``cnm_config``: ``task.config``'s, and with a mesh its file name and
    sha256 (``{"mesh": {"file", "sha256"}}``), so that a re-run with another mesh is told apart."""
    settings = task.config.to_dict()
    if task.mesh is not None:
        settings["mesh"] = {"file": Path(task.mesh).name, "sha256": file_sha256(task.mesh)}
    return settings


def build_cnm_shard(task: CnmTask) -> dict[str, Any]:
    """Write ``<task.out_dir>/<task.scan>.h5``: the input's frames plus normal, plane, cnm and statistics.

    Returns:
        ``{"scan", "status": "ok", "frames", "invalid_poses", "seconds", "file", "planar_coverage"}``; in scan
        scope also ``scan_planes`` (P) and ``plane_fallback_frames`` (frames without a pose, per-frame planes);
        with a mesh also ``mesh`` (its path).
    Raises:
        InputError: the output would replace the input shard; a mesh without ``config.mesh_planes`` or the
            reverse (``mesh_planes`` needs scan scope: :class:`CnmConfig`).
        ShardError / DatasetError: the input (or the mesh) cannot be read; nothing is left under the final name
            (a previous complete shard there is kept).
    """
    if not isinstance(task, CnmTask):
        raise InputError(f"task: expected a CnmTask, got {type(task).__name__}")
    start = time.perf_counter()
    out_path = task.shard_path
    if task.convert_config is None and Path(task.source).resolve() == out_path.resolve():
        raise InputError(f"{out_path}: the output shard would replace its input; choose another -o folder")
    scan_scope = task.config.plane_scope == "scan"
    mesh = None
    if (task.mesh is None) != (task.config.mesh_planes is None):
        raise InputError(f"{task.scan}: a mesh needs config.mesh_planes and config.mesh_planes a mesh, got mesh "
                         f"{task.mesh!r} and mesh_planes {task.config.mesh_planes!r}")
    if task.mesh is not None and task.config.mesh_planes is not None:
        vertices, faces = load_mesh(task.mesh)
        mesh = segment_mesh(vertices, faces, task.config.mesh_planes, task.config.plane_config,
                            max_planes=MAX_SCAN_PLANE_ID)
        if len(mesh.table) == 0:
            raise DatasetError(task.mesh, "no planes in the mesh")
    header, frames = frames_of(task)
    first = next(frames, None)
    if first is None:
        raise InputError(f"{task.source}: no frames to process (empty sequence)")
    width, height = first.size
    remove_stale_temporaries(out_path)

    writer = ShardWriter(out_path, scan=task.scan, dataset=header["dataset"], source=str(task.source), width=width,
                         height=height, config=header["config"], color_encoding=header["color_encoding"],
                         jpeg_quality=task.convert_config.jpeg_quality if task.convert_config else 95,
                         with_cnm=True, cnm_config=cnm_settings(task), plane_scope=task.config.plane_scope)
    invalid = 0
    coverage = []
    associate = ScanPlanes(task.config.scan_planes, task.config.plane_config) if scan_scope and mesh is None else None
    table = PlaneTableBuilder.of_mesh(mesh) if mesh is not None else None
    provisional: list[np.ndarray | None] = []  # per frame: frame plane -> provisional scan plane (None: no pose)
    keyframe_pose: np.ndarray | None = None
    with writer:
        for frame in _chain(first, frames):
            stored_depth = quantize_depth(frame.depth).astype(np.float32) * np.float32(DEPTH_SCALE)
            pose_ok = frame.pose_valid
            key = associate is None or not pose_ok or _is_keyframe(task.config, keyframe_pose, frame.cam_to_world)
            stride = segment_stride(task.config.scan_segment_stride, frame.depth.shape) if scan_scope and pose_ok else 1
            out = compute_frame_cnm(stored_depth, frame.K, task.config, task.config.seed + int(frame.frame_id),
                                    cnm_image=False, device=task.device, planes=(mesh is None and key) or not pose_ok,
                                    cnm_table=not scan_scope, plane_stride=stride)  # scan scope: planes rewritten
            stats = out["stats"]
            if scan_scope:
                stats = {**stats, "plane_fallback": float(not pose_ok)}  # counted in the run's summary
            if associate is not None and not pose_ok:
                provisional.append(None)
            elif associate is not None and not key:  # no planes of its own: the scan planes only
                provisional.append(np.full(1, -1, dtype=np.int64))
            elif associate is not None:
                keyframe_pose = np.asarray(frame.cam_to_world, np.float64)
                provisional.append(associate.observe(int(frame.frame_id), out["plane"], out["plane_params"],
                                                     stored_depth, np.asarray(frame.K, np.float64), keyframe_pose,
                                                     out["normal"]))
            writer.add(frame, normal=out["normal"], plane=out["plane"], plane_normals=out["plane_normals"],
                       plane_params=out["plane_params"], stats=stats)
            if mesh is not None and table is not None:
                coverage.append(mesh_frame_planes(writer, writer.num_frames - 1, mesh, table, pose_ok,
                                                  task.config.cnm_mode, task.config.plane_config))
            else:
                coverage.append(out["stats"]["planar_coverage"])
            invalid += int(not pose_ok)
            report_frames(1)
        record: dict[str, Any] = {"scan": task.scan, "status": "ok", "frames": writer.num_frames,
                                  "invalid_poses": invalid}
        if associate is not None:
            record |= apply_scan_planes(writer, associate, provisional, task.config.cnm_mode, task.config.plane_config)
            coverage = list(record.pop("coverage"))  # of the planes stored, not the first pass's
        elif table is not None:
            table.commit(writer)
            record |= {"scan_planes": table.num_scan, "plane_fallback_frames": table.fallback,
                       "mesh": str(task.mesh)}
    return {**record, "seconds": time.perf_counter() - start, "file": str(out_path),
            "planar_coverage": float(np.mean(coverage))}


def segment_stride(stride: int, shape: tuple[int, int]) -> int:
    """The stride of a frame's own plane segmentation in scan scope (:class:`CnmConfig` ``scan_segment_stride``):
    ``stride`` (given at 640x480) times the image side's ratio to 640x480, rounded down, at least 1; ``shape`` is
    the frame's (H, W)."""
    h, w = int(shape[0]), int(shape[1])
    return max(1, int(stride * np.sqrt(h * w / REFERENCE_PIXELS) + 1e-9))


def _is_keyframe(config: CnmConfig, last: np.ndarray | None, cam_to_world: np.ndarray) -> bool:
    """Whether a frame with a valid pose is a keyframe (:class:`CnmConfig` ``keyframe_m``, ``keyframe_deg``)."""
    if last is None or config.keyframe_m == 0 or config.keyframe_deg == 0:
        return True
    metres, degrees = camera_motion(last, np.asarray(cam_to_world, np.float64))
    return metres >= config.keyframe_m or degrees >= config.keyframe_deg


def _chain(first, rest):
    yield first
    yield from rest
