"""Writers of a synthetic sequence in every raw dataset layout the readers support, and of its ground truth.

Each writer produces exactly the real format (see ``cnmprep/datasets/*``), so every reader can be tested on
data with known answers:

* ``scannet-sens``: ``<out>/<scan>/<scan>.sens`` (v4, JPEG colour from a separate colour camera, zlib depth
  in mm, float32 poses, lost poses as -inf) and the scene's exact mesh ``<scan>_vh_clean_2.ply`` beside it.
* ``scannet``: the SensReader export ``<out>/<scan>/{color/N.jpg, depth/N.png, pose/N.txt, intrinsic/*.txt}``
  (text with ``%f``, lost poses as ``-inf``).
* ``7scenes``: ``<out>/<scene>/seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}`` plus the scene's
  ``TrainSplit.txt`` / ``TestSplit.txt``; invalid depth written as 65535 on even rows and 0 on odd rows.
* ``sun3d``: ``<out>/<scan>/{image,depth,extrinsics,intrinsics.txt}`` with bit-rotated depth, an older and a
  newer extrinsics file (the newer one is correct), one depth frame missing (the middle frame's image then
  matches the previous depth by timestamp) and one extra depth frame before the first image.
* ``tum``: ``<out>/<scan>/{rgb/<stamp>.png, depth/<stamp>.png, rgb.txt, depth.txt, groundtruth.txt}`` with
  depth as value / 5000 m and three clocks (see :func:`tum_timestamps`): depth 10 ms after its colour image,
  the pose 3 ms after it, one colour image without depth (the middle one), one depth image without colour,
  and lost poses as lines of ``nan``. The scan name must name the sensor (``freiburg1/2/3``) and the
  sequence be generated with that sensor's intrinsics (:func:`tum_config_intrinsics`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np

from cnmprep.datasets.imageio import depth_to_mm, encode_jpeg, sun3d_depth_encode, write_color, write_u16_png
from cnmprep.datasets.scannet import write_sens
from cnmprep.errors import InputError
from cnmprep.geometry.camera import intrinsics_matrix, rotation_to_quaternion, scale_intrinsics
from cnmprep.geometry.planes.mesh_io import MESH_SUFFIX, write_mesh
from cnmprep.names import scan_name_problem
from cnmprep.synth.sequence import FPS, SEVENSCENES_K, SynthSequence

LAYOUTS = ("scannet-sens", "scannet", "7scenes", "sun3d", "tum")
DEFAULT_SCAN_NAMES = {"scannet-sens": "scene0000_00", "scannet": "scene0000_00", "7scenes": "synthroom_seq-01",
                      "sun3d": "synthroom_sun3d", "tum": "rgbd_dataset_freiburg1_synthroom"}
TUM_TIME0_S = 1305031102.0
TUM_DEPTH_DELAY_S = 0.010
TUM_POSE_DELAY_S = 0.003
SUN3D_IMAGE_TIME0_US = 1_000_000
SUN3D_DEPTH_DELAY_US = 2_000
SUN3D_OLD_EXTRINSICS = "20140101000000.txt"
SUN3D_NEW_EXTRINSICS = "20150101000000.txt"


def _text_f(matrix: np.ndarray) -> str:
    """Rows of ``%f`` values separated by spaces (ScanNet's export text); non-finite values as -inf."""
    rows = np.where(np.isfinite(matrix), matrix, -np.inf)
    return "".join(" ".join(f"{v:f}" for v in row) + "\n" for row in rows)


def sevenscenes_number(value: float) -> str:
    """A value as 7-Scenes writes it: 8 significant digits with a three-digit exponent (``7.0352107e-001``)."""
    if not np.isfinite(value):
        return "nan"
    mantissa, exponent = f"{value:.7e}".split("e")
    return f"{mantissa}e{int(exponent):+04d}"


def _pose_7scenes(pose: np.ndarray) -> str:
    return "".join("".join(f"{sevenscenes_number(v):>16}\t" for v in row) + "\r\n" for row in pose)


def _seven_scenes_parts(scan_name: str) -> tuple[str, str]:
    m = re.fullmatch(r"(.+)_(seq-\d+)", scan_name)
    return (m.group(1), m.group(2)) if m else (scan_name, "seq-01")


def _update_split(path: Path, sequence: str) -> None:
    entry = f"sequence{int(sequence.split('-')[1])}"
    lines = [x.strip() for x in path.read_text().splitlines() if x.strip()] if path.exists() else []
    if entry not in lines:
        lines.append(entry)
    path.write_text("".join(f"{x}\r\n" for x in sorted(lines, key=lambda s: int(s[len("sequence"):]))))


def scan_path(out_dir: str | Path, layout: str, scan_name: str | None = None) -> Path:
    """Where :func:`write_layout` puts a scan: the ``.sens`` file, or the scan / sequence folder."""
    if layout not in LAYOUTS:
        raise InputError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    name = scan_name or DEFAULT_SCAN_NAMES[layout]
    problem = scan_name_problem(name)
    if problem is not None:
        raise InputError(f"scan_name: {problem}")
    out_dir = Path(out_dir)
    if layout == "scannet-sens":
        return out_dir / name / f"{name}.sens"
    if layout == "7scenes":
        scene, sequence = _seven_scenes_parts(name)
        return out_dir / scene / sequence
    return out_dir / name


def write_layout(seq: SynthSequence, out_dir: str | Path, layout: str = "scannet-sens", scan_name: str | None = None,
                 *, split: str = "train", jpeg_quality: int = 95) -> Path:
    """Write ``seq`` in a raw dataset layout under ``out_dir``.

    Args:
        seq: a generated sequence.
        out_dir: folder the layout is written under (created).
        layout: one of :data:`LAYOUTS`.
        scan_name: scan name (``<scene>_seq-XX`` for 7-Scenes); default per layout in :data:`DEFAULT_SCAN_NAMES`.
        split: 7-Scenes only: ``"train"`` or ``"test"``, the split file the sequence is listed in.
        jpeg_quality: quality of the JPEG colour images (ScanNet, SUN3D).
    Returns:
        Path of the scan a reader opens: the ``.sens`` file, or the scan / sequence folder.
    """
    if not isinstance(seq, SynthSequence):
        raise InputError(f"seq: expected SynthSequence, got {type(seq).__name__}")
    if split not in ("train", "test"):
        raise InputError(f"split must be 'train' or 'test', got {split!r}")
    scan_path(out_dir, layout, scan_name)  # validates layout and name
    name = scan_name or DEFAULT_SCAN_NAMES[layout]
    out_dir = Path(out_dir)
    if layout == "scannet-sens":
        return _write_scannet_sens(seq, out_dir / name, name, jpeg_quality)
    if layout == "scannet":
        return _write_scannet_export(seq, out_dir / name, jpeg_quality)
    if layout == "7scenes":
        return _write_7scenes(seq, out_dir, name, split)
    if layout == "tum":
        return _write_tum(seq, out_dir / name, name)
    return _write_sun3d(seq, out_dir / name, jpeg_quality)


def _write_scannet_sens(seq: SynthSequence, folder: Path, name: str, jpeg_quality: int) -> Path:
    cfg = seq.config
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.sens"

    def records():
        for i, frame in enumerate(seq.frames):
            jpeg = encode_jpeg(seq.render_color_camera(i), jpeg_quality)
            stamp = int(round(frame.timestamp * 1e6))
            yield frame.cam_to_world, jpeg, depth_to_mm(frame.depth), stamp, stamp

    write_sens(path, records(), K_color=seq.K_color, K_depth=seq.K, color_size=(cfg.color_width, cfg.color_height),
               depth_size=(cfg.width, cfg.height))
    # the scene's exact mesh beside the .sens, as ScanNet's <scan>_vh_clean_2.ply (build-cnm --mesh auto)
    vertices, faces, _ = seq.room.mesh()
    write_mesh(folder / f"{name}{MESH_SUFFIX}", vertices, faces)
    return path


def _write_scannet_export(seq: SynthSequence, folder: Path, jpeg_quality: int) -> Path:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for fname, K in (("intrinsic_color.txt", seq.K_color), ("intrinsic_depth.txt", seq.K)):
        m = np.eye(4)
        m[:3, :3] = K
        (folder / "intrinsic" / fname).write_text(_text_f(m))
    for fname in ("extrinsic_color.txt", "extrinsic_depth.txt"):
        (folder / "intrinsic" / fname).write_text(_text_f(np.eye(4)))
    for i, frame in enumerate(seq.frames):
        n = frame.frame_id
        write_color(folder / "color" / f"{n}.jpg", seq.render_color_camera(i), jpeg_quality)
        write_u16_png(folder / "depth" / f"{n}.png", depth_to_mm(frame.depth))
        (folder / "pose" / f"{n}.txt").write_text(_text_f(frame.cam_to_world))
    return folder


def _write_7scenes(seq: SynthSequence, out_dir: Path, scan_name: str, split: str) -> Path:
    cfg = seq.config
    expected_K = scale_intrinsics(SEVENSCENES_K, (640, 480), (cfg.width, cfg.height))
    if not np.allclose(seq.K, expected_K, rtol=0, atol=1e-9):
        raise InputError("7-Scenes has no intrinsics file (its readers assume 585, 585, 320, 240 at 640x480): "
                         f"generate with the default intrinsics, got K {seq.K.tolist()}")
    scene, sequence = _seven_scenes_parts(scan_name)
    scene_dir = out_dir / scene
    folder = scene_dir / sequence
    folder.mkdir(parents=True, exist_ok=True)
    rows = np.arange(cfg.height)[:, None]
    for frame in seq.frames:
        stem = folder / f"frame-{frame.frame_id:06d}"
        write_color(f"{stem}.color.png", frame.color)
        mm = depth_to_mm(frame.depth)
        mm[(mm == 0) & (rows % 2 == 0)] = 65535  # both invalid codes of the dataset
        write_u16_png(f"{stem}.depth.png", mm)
        Path(f"{stem}.pose.txt").write_text(_pose_7scenes(frame.cam_to_world), newline="")
    for key, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
        path = scene_dir / fname
        if key == split:
            _update_split(path, sequence)
        elif not path.exists():
            path.write_text("")
    return folder


def sun3d_timestamps(seq: SynthSequence) -> tuple[list[int], list[tuple[int, int | None]]]:
    """Image timestamps (microseconds) and ``(depth timestamp, frame index it shows or None)`` as written by
    the ``sun3d`` layout (see the module docstring)."""
    n = len(seq.frames)
    images = [SUN3D_IMAGE_TIME0_US + int(round(i / FPS * 1e6)) for i in range(n)]
    dropped = n // 2 if n >= 3 else None
    depths: list[tuple[int, int | None]] = [(images[0] - 20_000, None)]
    depths += [(images[i] + SUN3D_DEPTH_DELAY_US, i) for i in range(n) if i != dropped]
    return images, depths


def _write_sun3d(seq: SynthSequence, folder: Path, jpeg_quality: int) -> Path:
    cfg = seq.config
    for sub in ("image", "depth", "extrinsics"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    (folder / "intrinsics.txt").write_text("".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in seq.K))
    images, depths = sun3d_timestamps(seq)
    depth_names = {index: f"{j:07d}-{stamp:012d}.png" for j, (stamp, index) in enumerate(depths)}
    write_u16_png(folder / "depth" / depth_names[None], np.zeros((cfg.height, cfg.width), np.uint16))
    current, stale = [], []
    for i, frame in enumerate(seq.frames):  # one pass: each frame is rendered once even when lazy
        write_color(folder / "image" / f"{frame.frame_id:07d}-{images[i]:012d}.jpg", frame.color, jpeg_quality)
        if i in depth_names:
            write_u16_png(folder / "depth" / depth_names[i], sun3d_depth_encode(depth_to_mm(frame.depth)))
        block = frame.cam_to_world[:3, :4]
        current.append(block)
        older = block.copy()
        older[:, 3] += 0.5  # a superseded reconstruction: must not be used
        stale.append(older)
    for fname, blocks in ((SUN3D_OLD_EXTRINSICS, stale), (SUN3D_NEW_EXTRINSICS, current)):
        text = "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for block in blocks for row in block)
        (folder / "extrinsics" / fname).write_text(text)
    return folder


def tum_config_intrinsics(scan_name: str, size: tuple[int, int]) -> dict[str, float]:
    """``{"fx", "fy", "cx", "cy"}`` of the TUM sensor a scan name tells, scaled exactly from 640 x 480 to ``size``
    (for :class:`~cnmprep.synth.SynthConfig`). InputError if the name tells no sensor."""
    from cnmprep.datasets.tum import TUM_INTRINSICS, TUM_SIZE, sensor_of

    sensor = sensor_of(scan_name)
    if sensor is None:
        raise InputError(f"a TUM scan name must tell the sensor (freiburg1/2/3), got {scan_name!r}")
    K = scale_intrinsics(intrinsics_matrix(*TUM_INTRINSICS[sensor]), TUM_SIZE, size)
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}


def tum_timestamps(seq: SynthSequence) -> tuple[list[float], list[tuple[float, int | None]], list[float]]:
    """Colour stamps (one per frame; the middle frame's has no depth), ``(depth stamp, frame it shows or None)``
    and pose stamps (one per frame) of the ``tum`` layout, in seconds."""
    n = len(seq.frames)
    rgb = [TUM_TIME0_S + i / FPS for i in range(n)]
    dropped = n // 2 if n >= 3 else None
    depth: list[tuple[float, int | None]] = [(rgb[i] + TUM_DEPTH_DELAY_S, i) for i in range(n) if i != dropped]
    depth.append((rgb[-1] + 0.5, None))  # a depth image long after the last colour image: no partner
    return rgb, depth, [t + TUM_POSE_DELAY_S for t in rgb]


def _write_tum(seq: SynthSequence, folder: Path, name: str) -> Path:
    cfg = seq.config
    expected = tum_config_intrinsics(name, (cfg.width, cfg.height))
    K_expected = intrinsics_matrix(expected["fx"], expected["fy"], expected["cx"], expected["cy"])
    if not np.allclose(seq.K, K_expected, rtol=0, atol=1e-9):
        raise InputError("TUM RGB-D has no intrinsics file (its reader takes the sensor's from the name): generate "
                         f"with tum_config_intrinsics({name!r}, size), got K {seq.K.tolist()}")
    for sub in ("rgb", "depth"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    rgb_stamps, depth_stamps, pose_stamps = tum_timestamps(seq)
    depth_of = {index: stamp for stamp, index in depth_stamps if index is not None}
    rgb_lines, gt_lines = [], []
    for i, frame in enumerate(seq.frames):  # one pass: each frame is rendered once even when lazy
        rgb_name = f"rgb/{rgb_stamps[i]:.6f}.png"
        write_color(folder / rgb_name, frame.color)
        rgb_lines.append(f"{rgb_stamps[i]:.6f} {rgb_name}\n")
        if i in depth_of:
            mm5 = np.rint(np.asarray(frame.depth, np.float64) * 5000.0)
            mm5[(mm5 < 0) | (mm5 > 65535) | ~np.isfinite(mm5)] = 0
            write_u16_png(folder / f"depth/{depth_of[i]:.6f}.png", mm5.astype(np.uint16))
        pose = frame.cam_to_world
        if np.all(np.isfinite(pose)):
            values = [*pose[:3, 3], *rotation_to_quaternion(pose[:3, :3])]
        else:
            values = [float("nan")] * 7
        gt_lines.append(f"{pose_stamps[i]:.6f} " + " ".join(f"{v:.17g}" for v in values) + "\n")
    extra = [stamp for stamp, index in depth_stamps if index is None]
    for stamp in extra:
        write_u16_png(folder / f"depth/{stamp:.6f}.png", np.zeros((cfg.height, cfg.width), np.uint16))
    depth_lines = [f"{stamp:.6f} depth/{stamp:.6f}.png\n" for stamp, _ in sorted(depth_stamps)]
    header = "# {} images\n# file: '{}.bag'\n# timestamp filename\n"
    (folder / "rgb.txt").write_text(header.format("color", name) + "".join(rgb_lines))
    (folder / "depth.txt").write_text(header.format("depth", name) + "".join(depth_lines))
    (folder / "groundtruth.txt").write_text(f"# ground truth trajectory\n# file: '{name}.bag'\n"
                                            "# timestamp tx ty tz qx qy qz qw\n" + "".join(gt_lines))
    return folder


def write_ground_truth(seq: SynthSequence, path: str | Path) -> Path:
    """Write the sequence's exact ground truth to an HDF5 file (gzip, one frame per chunk).

    Datasets: ``frame_id`` (N,), ``depth_gt`` (N, H, W) float32 m, ``normal_gt`` (N, H, W, 3) float32 camera
    frame facing the camera, ``plane_id`` (N, H, W) int32, ``curved_mask`` (N, H, W) bool, ``cam_to_world``
    (N, 4, 4) as recorded (NaN = invalid), ``true_cam_to_world`` (N, 4, 4), ``K`` (3, 3), ``K_color`` (3, 3),
    ``planes/{id, normal, offset, kind}`` (world frame, ``normal . X = offset``); attribute ``config`` (JSON).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n, h, w = len(seq.frames), seq.config.height, seq.config.width
    comp = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    with h5py.File(path, "w") as f:
        f.attrs["config"] = json.dumps(seq.config.to_dict(), sort_keys=True)
        f.attrs["frame_convention"] = "camera x right, y down, z forward; world z up; depth metres, 0 = none"
        f["K"], f["K_color"] = seq.K, seq.K_color
        fields = {key: f.create_dataset(key, (n, *shape), dtype=dtype, chunks=(1, *shape), **comp)
                  for key, shape, dtype in (("depth_gt", (h, w), np.float32), ("normal_gt", (h, w, 3), np.float32),
                                            ("plane_id", (h, w), np.int32), ("curved_mask", (h, w), bool))}
        frame_ids, poses, true_poses = [], [], []
        for i, fr in enumerate(seq.frames):  # one pass: each frame is rendered once even when lazy
            for key, ds in fields.items():
                ds[i] = getattr(fr, key)
            frame_ids.append(fr.frame_id)
            poses.append(fr.cam_to_world)
            true_poses.append(fr.true_cam_to_world)
        f["frame_id"] = np.array(frame_ids, dtype=np.int64)
        f["cam_to_world"] = np.stack(poses)
        f["true_cam_to_world"] = np.stack(true_poses)
        planes = f.create_group("planes")
        planes["id"] = np.array([p.id for p in seq.planes], dtype=np.int32)
        planes["normal"] = np.stack([p.normal for p in seq.planes])
        planes["offset"] = np.array([p.offset for p in seq.planes])
        planes["kind"] = np.array([p.kind for p in seq.planes], dtype=h5py.string_dtype())
    return path
