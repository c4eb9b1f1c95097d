"""The shard layout: one self-describing HDF5 file per scan; its names, versions and value encodings.

This module and its siblings in :mod:`cnmprep.formats` are the only places that know the layout;
``docs/format.md`` documents it for users of other tools. Summary (format ``cnmprep-shard``, version 3;
versions 1 and 2 are still read)::

    /                      attrs: format, format_version, scan, dataset, source, height, width,
                                  num_frames, color_encoding, depth_scale, depth_units, pose_convention,
                                  config (JSON of the settings that produced it), cnm_config (JSON, or ""),
                                  complete (True once the last frame is written), created_by,
                                  plane_scope ("frame" or "scan"; version 3)
    /frame_id              (N,) int64       frame index in the source sequence
    /timestamp             (N,) float64     seconds, NaN if unknown
    /K                     (N, 3, 3) float64 intrinsics at (width, height), pixel centres at integers
    /cam_to_world          (N, 4, 4) float64 camera-to-world, all NaN when invalid
    /pose_valid            (N,) bool
    /color                 (N,) vlen uint8  JPEG bytes (color_encoding "jpeg"), PNG bytes ("png", lossless)
                           or (N, H, W, 3) uint8 RGB (color_encoding "raw", lossless)
    /depth                 (N, H, W) uint16 depth / depth_scale (metres = value * depth_scale), 0 = invalid
    /normal                (N, H, W, 2) uint16 octahedral codes of the local unit normals (camera frame,
                           facing the camera), attrs encoding="octahedral", bits; (0, 0) = undefined
    /plane                 (N, H, W) uint8 plane instance id per pixel, 0 = not planar (uint16 in scan scope:
                           ids index /planes, the same physical plane has the same id in every frame)
    /plane_params          (N,) vlen float32, P*4 values (n_x, n_y, n_z, d) per plane id 1..P, n . X = d
    /plane_normals         (N,) vlen float32, P*3 values: the CNM normal of each plane id 1..P
                           ((0, 0, 0): the plane's pixels keep their local normals)
    /stats/<name>          (N,) float64 per-frame statistics (planar_coverage, num_planes, ...)
    /planes                (P, 4) float64 scan scope only: the scan's planes in the world frame, rows
                           (n_x, n_y, n_z, d) with n . X + d = 0, n unit; row i is plane id i + 1 (NaN rows:
                           per-frame planes of frames without a valid pose)
    /plane_area            (P,) float64 square metres of each plane the scan saw (NaN for per-frame rows)
    /plane_frames          (P,) vlen int64 ascending frame ids each plane is seen in

The CNM is not stored: :meth:`Shard.read` derives it (a plane's normal on its pixels, the local normal
elsewhere). Version 1 stored /normal and /cnm as (N, H, W, 3) float16 and /plane as int32; version 2 had
no plane table (plane ids were per frame).

Image arrays: one frame per chunk, gzip level 1 + shuffle (built into every HDF5 build); the small per-frame
arrays (frame_id, timestamp, K, cam_to_world, pose_valid) are contiguous and written when the shard is
committed (:mod:`cnmprep.formats.writer`). Files are written to a temporary name in the same folder
(``.<name>.<host>.<pid>.tmp``), fsync'ed, then renamed, so a final name always holds a complete shard.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CNM_FIELDS", "DEPTH_SCALE", "FIELDS", "FORMAT_NAME", "FORMAT_VERSION", "MAX_PLANE_ID", "MAX_SCAN_PLANE_ID",
    "MAX_TRANSLATION", "NORMAL_BITS", "PLANE_SCOPES", "POSE_CONVENTION", "READABLE_VERSIONS", "cnm_from_planes",
    "depth_to_metres", "intrinsics_usable", "plane_normal_table", "pose_problems", "quantize_depth",
    "shard_translation_bound",
]

FORMAT_NAME = "cnmprep-shard"
FORMAT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)
PLANE_SCOPES = ("frame", "scan")
NORMAL_BITS = 10  # octahedral bits per component of stored normals: max error 0.25 deg (mean 0.09)
DEPTH_SCALE = 0.001  # metres per stored unit: lossless for millimetre sensors (all supported datasets)
CNM_FIELDS = ("normal", "plane", "cnm")
FIELDS = ("color", "depth", "normal", "cnm", "plane", "plane_params")
"""Names :meth:`Shard.read` accepts in ``fields`` (``plane`` also returns ``plane_params``)."""
MAX_TRANSLATION = 1000.0
"""Largest distance (metres) from the world origin of a pose flagged valid in a shard (the convert default)."""
POSE_CONVENTION = "cam_to_world 4x4; camera frame x right, y down, z forward (OpenCV); NaN = invalid"
MAX_PLANE_ID = 254  # plane ids are stored as uint8 (the segmenters return at most 254 planes)
MAX_SCAN_PLANE_ID = 65535  # scan-scope plane ids are stored as uint16


def plane_normal_table(cnm: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(P, 3) float32: the CNM normal shared by all pixels of each plane id 1..P (P = largest id), or
    (0, 0, 0) for a plane whose pixels do not share one (they keep their local normals in the CNM).

    Args:
        cnm: (H, W, 3) float CNM. labels: (H, W) int plane ids, 0 = not planar.
    """
    num = int(labels.max()) if labels.size else 0
    table = np.zeros((num, 3), dtype=np.float32)
    if num == 0:
        return table
    flat = labels.reshape(-1).astype(np.intp)
    values = np.asarray(cnm, dtype=np.float32).reshape(-1, 3)
    representative = np.full(num + 1, -1, dtype=np.intp)
    representative[flat] = np.arange(flat.size)  # some pixel of each id (any: all are checked below)
    present = representative[1:] >= 0
    table[present] = values[representative[1:][present]]
    lut = np.zeros((num + 1, 3), dtype=np.float32)
    lut[1:] = table
    labelled = flat > 0
    differs = np.any(values[labelled] != lut[flat[labelled]], axis=1)
    table[np.bincount(flat[labelled][differs], minlength=num + 1)[1:] > 0] = 0
    return table


def cnm_from_planes(normal: np.ndarray, labels: np.ndarray, plane_normals: np.ndarray) -> np.ndarray:
    """The CNM from local normals (H, W, 3) float32, plane ids (H, W) and each plane's CNM normal (P, 3):
    a plane's normal on its pixels where it is non-zero, the local normal elsewhere. (H, W, 3) float32."""
    num = plane_normals.shape[0]
    if num == 0:
        return normal.copy()
    lut = np.zeros((max(int(labels.max()) if labels.size else 0, num) + 1, 3), dtype=np.float32)
    lut[1:num + 1] = plane_normals
    take = np.take(np.any(lut != 0, axis=1), labels)
    out = normal.copy()
    np.copyto(out, np.take(lut, labels, axis=0), where=take[..., None])
    return out


def quantize_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> uint16 units of :data:`DEPTH_SCALE` (rounded); non-finite, < half a unit or
    too far -> 0."""
    scaled = np.asarray(depth, dtype=np.float32) * np.float32(1.0 / DEPTH_SCALE)
    scaled += np.float32(0.5)  # round half up by truncation below (all kept values are positive)
    scaled[~((scaled >= 1.0) & (scaled < 65536.0))] = 0  # NaN fails every comparison
    return scaled.astype(np.uint16)


def depth_to_metres(stored: np.ndarray, depth_scale: float = DEPTH_SCALE) -> np.ndarray:
    """Stored uint16 depth -> float32 metres, 0 = invalid.

    Computed as ``float32(v) / float32(1 / depth_scale)`` (a division by 1000 for millimetres): the float32
    nearest to the exact value, and the formula of the dataset readers
    (``cnmprep.datasets.imageio.depth_from_mm``), so millimetre depth read from a raw dataset comes back
    from a shard bit-exact.
    """
    units_per_metre = 1.0 / depth_scale
    if abs(units_per_metre - round(units_per_metre)) < 1e-9:
        units_per_metre = float(round(units_per_metre))
    return np.asarray(stored).astype(np.float32) / np.float32(units_per_metre)


def shard_translation_bound(config: dict) -> float:
    """The pose bound a shard was converted with (``max_translation`` of its config), at least
    :data:`MAX_TRANSLATION`."""
    value = config.get("max_translation") if isinstance(config, dict) else None
    return max(MAX_TRANSLATION, float(value)) if isinstance(value, int | float) and np.isfinite(value) else \
        MAX_TRANSLATION


def intrinsics_usable(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) bool: which of the (N, 3, 3) intrinsics (pixels, at ``width`` x ``height``) a shard can hold:
    finite, positive focal lengths, the principal point inside the image (pixel centres at integers)."""
    K = np.asarray(K, dtype=np.float64).reshape(-1, 3, 3)
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(K), axis=(1, 2)) & (fx > 0) & (fy > 0) & (cx >= -0.5) & (cx <= width - 0.5)
                & (cy >= -0.5) & (cy <= height - 0.5))


def pose_problems(cam_to_world: np.ndarray, max_translation: float) -> np.ndarray:
    """(N,) str: why each (N, 4, 4) camera-to-world pose cannot be a valid pose of a shard ("" when it can):
    "not finite", "not rigid" (rotation not orthonormal within 1e-2, determinant not 1, last row not
    (0, 0, 0, 1)) or a translation above ``max_translation`` metres from the world origin."""
    T = np.asarray(cam_to_world, dtype=np.float64).reshape(-1, 4, 4)
    n = len(T)
    finite = np.all(np.isfinite(T), axis=(1, 2))
    R = np.where(finite[:, None, None], T, np.eye(4))[:, :3, :3]
    with np.errstate(invalid="ignore", over="ignore"):
        ortho = np.abs(np.einsum("nij,nkj->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if n else np.zeros(0)
        rigid = finite & (ortho < 1e-2) & (np.abs(np.linalg.det(R) - 1) < 1e-2) if n else np.zeros(0, bool)
        last_row = np.all(np.abs(np.where(finite[:, None], T[:, 3], 0) - [0, 0, 0, 1]) < 1e-2, axis=1)
        distance = np.linalg.norm(np.where(finite[:, None], T[:, :3, 3], 0), axis=1)
    why = np.full(n, "", dtype=object)
    far = finite & rigid & last_row & (distance > max_translation)
    for i in np.flatnonzero(far):
        why[i] = f"translation {distance[i]:.3g} m above {max_translation:g} m"
    why[finite & ~(rigid & last_row)] = "not rigid"
    why[~finite] = "not finite"
    return why
