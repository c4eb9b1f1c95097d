"""The Combined Normal Map (CNM): planar regions take their plane's normal, other pixels their local normal.

Frames and units: camera frame of :mod:`cnmprep.geometry.camera` (x right, y down, z forward), metres.
Normals are unit vectors facing the camera, (0, 0, 0) where undefined. Plane ids are int, 0 = not
planar, planes 1..P; plane parameters are rows ``(nx, ny, nz, d)`` with ``n . X = d``.
"""

from __future__ import annotations

import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.camera import plane_pixel_coefficients

CNM_MODES = ("mean", "fit")


def _check_frame(normals: np.ndarray, valid: np.ndarray, labels: np.ndarray) -> tuple[int, int]:
    check_array("normals", normals, ndim=3, dtype_kind="f")
    h, w = normals.shape[:2]
    if normals.shape[2] != 3:
        raise InputError(f"normals: expected shape (H, W, 3), got {normals.shape}")
    check_array("valid", valid, shape=(h, w), dtype_kind="b")
    check_array("labels", labels, shape=(h, w), dtype_kind="iu")
    if labels.size and labels.min() < 0:
        raise InputError(f"labels: expected plane ids >= 0, got minimum {labels.min()}")
    return h, w


def _check_params(params: np.ndarray | None, num_planes: int) -> np.ndarray | None:
    if params is None:
        return None
    check_array("params", params, ndim=2, dtype_kind="f")
    if params.shape[1] != 4 or params.shape[0] < num_planes:
        raise InputError(f"params: expected shape (P, 4) with P >= {num_planes} (the largest label), "
                         f"got {params.shape}")
    params = np.asarray(params, dtype=np.float64)
    if not np.all(np.isfinite(params[:num_planes])):
        raise InputError("params: expected finite plane parameters, got NaN or infinite values")
    return params


def plane_mean_normals(normals: np.ndarray, valid: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Renormalised mean local normal of every plane.

    Args:
        normals: (H, W, 3) float unit local normals, 0 where undefined. valid: (H, W) bool.
        labels: (H, W) int plane ids, 0 = not planar.
    Returns:
        (P, 3) float64 unit mean normals of planes 1..P (P = largest label) and (P,) bool: the plane has at
        least one valid local normal with a non-zero sum (rows of the others are 0).
    """
    _check_frame(normals, valid, labels)
    num_planes = int(labels.max()) if labels.size else 0
    use = valid & (labels > 0)
    ids = labels[use].astype(np.int64) - 1
    sums = np.zeros((num_planes, 3), dtype=np.float64)
    for axis in range(3):
        sums[:, axis] = np.bincount(ids, weights=normals[..., axis][use].astype(np.float64), minlength=num_planes)
    norm = np.linalg.norm(sums, axis=1)
    defined = norm > 1e-12
    sums[defined] /= norm[defined, None]
    sums[~defined] = 0
    return sums, defined


def cnm_plane_normals(normals: np.ndarray, valid: np.ndarray, labels: np.ndarray, params: np.ndarray | None = None,
                      mode: str = "mean") -> np.ndarray:
    """The CNM normal of every plane: (P, 3) float32, row i for plane i + 1 (P = largest label); a row of
    zeros for a plane whose normal cannot be determined (its pixels keep their local normals).

    Args and modes as :func:`combine_normals` (which applies this table with :func:`apply_plane_normals`).
    """
    _check_frame(normals, valid, labels)
    if mode not in CNM_MODES:
        raise InputError(f"mode: expected one of {CNM_MODES}, got {mode!r}")
    num_planes = int(labels.max()) if labels.size else 0
    params = _check_params(params, num_planes)
    if mode == "fit" and params is None:
        raise InputError("params: mode 'fit' needs the plane parameters (P, 4), got None")
    plane_normals = np.zeros((num_planes, 3), dtype=np.float64)
    if num_planes == 0:
        return plane_normals.astype(np.float32)
    if params is not None:
        fitted = params[:num_planes, :3]
        fitted = fitted * np.where(params[:num_planes, 3:4] > 0, -1.0, 1.0)
        norm = np.linalg.norm(fitted, axis=1)
        ok = norm > 1e-12
        plane_normals[ok] = fitted[ok] / norm[ok, None]
    if mode == "mean":
        means, has_mean = plane_mean_normals(normals, valid, labels)
        plane_normals[has_mean] = means[has_mean]
    return plane_normals.astype(np.float32)


def apply_plane_normals(normals: np.ndarray, valid: np.ndarray, labels: np.ndarray,
                        plane_normals: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 CNM: the non-zero rows of ``plane_normals`` (P, 3) on their planes' pixels, the
    local normals (H, W, 3) elsewhere where ``valid`` (H, W), 0 at the other pixels."""
    out = np.array(normals, dtype=np.float32)
    out[~valid] = 0
    num = plane_normals.shape[0]
    if num == 0:
        return out
    lut = np.zeros((max(num, int(labels.max())) + 1, 3), dtype=np.float32)
    lut[1:num + 1] = plane_normals
    take = np.take(np.any(lut != 0, axis=1), labels)
    out[take] = np.take(lut, labels[take], axis=0)
    return out


def combine_normals(normals: np.ndarray, valid: np.ndarray, labels: np.ndarray, params: np.ndarray | None = None,
                    mode: str = "mean") -> np.ndarray:
    """The Combined Normal Map of one frame.

    Args:
        normals: (H, W, 3) float unit local normals in the camera frame facing the camera, 0 where undefined.
        valid: (H, W) bool, pixels whose local normal is defined.
        labels: (H, W) int plane ids, 0 = not planar, planes 1..P.
        params: (P, 4) float ``(nx, ny, nz, d)`` rows with ``n . X = d`` (row i = plane i + 1); required
            for ``mode="fit"``; with ``mode="mean"`` it is the fallback for a plane without any valid
            local normal.
        mode: ``"mean"``: each plane's pixels get the renormalised mean of its valid local normals (the
            paper's CNM, renormalised); ``"fit"``: they get the fitted plane normal, oriented to face the
            camera (flipped together with d when ``d > 0``, so that ``n . X = d < 0`` on the plane).
    Returns:
        (H, W, 3) float32: every labelled pixel carries its plane's unit normal (also a labelled pixel
        without depth, e.g. a filled hole: the plane defines its normal there), every other valid pixel
        its local normal, every other pixel 0. A plane whose normal cannot be determined (mode "mean",
        no valid local normal and no params) leaves its pixels' local normals.
    """
    table = cnm_plane_normals(normals, valid, labels, params, mode)
    return apply_plane_normals(normals, valid, labels, table)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.clip(np.sum(a.astype(np.float64) * b.astype(np.float64), axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def cnm_statistics(normals: np.ndarray, valid: np.ndarray, labels: np.ndarray, cnm: np.ndarray | None,
                   depth: np.ndarray | None = None, K: np.ndarray | None = None,
                   params: np.ndarray | None = None, plane_normals: np.ndarray | None = None) -> dict[str, float]:
    """Per-frame statistics of a CNM (the keys are the same for every frame).

    Args:
        normals, valid, labels: as :func:`combine_normals`; cnm: its (H, W, 3) result, or None with
            ``plane_normals``: the (P, 3) table of :func:`cnm_plane_normals` it was made of (faster).
        depth: (H, W) float metres (0 = invalid), K: (3, 3) intrinsics and params: (P, 4) plane
            parameters, for the plane-fit residual (NaN without them).
    Returns:
        ``planar_coverage``: fraction of the valid pixels that are labelled planar (0 without valid pixels);
        ``num_planes``: P; ``plane_residual_m``: mean over planes of the mean absolute point-to-plane
        distance (metres) of their valid-depth pixels (NaN without planes); ``cnm_local_angle_deg``: mean
        angle (degrees) between the CNM and the local normal over valid planar pixels (NaN if none).
    Computed in float32 per pixel (sums in float64): the figures are summaries, not ground truth.
    """
    h, w = _check_frame(normals, valid, labels)
    if cnm is None and plane_normals is None:
        raise InputError("cnm_statistics: give the CNM (H, W, 3) or its plane_normals (P, 3)")
    if cnm is not None:
        check_array("cnm", cnm, shape=(h, w, 3), dtype_kind="f")
    num_planes = int(labels.max()) if labels.size else 0
    num_valid = int(np.count_nonzero(valid))
    planar = valid & (labels > 0)
    num_planar = int(np.count_nonzero(planar))
    stats = {
        "planar_coverage": float(num_planar / num_valid) if num_valid else 0.0,
        "num_planes": float(num_planes),
        "plane_residual_m": float("nan"),
        "cnm_local_angle_deg": float("nan"),
    }
    if num_planar:
        # on the planar pixels only, gathered once in raster order (the sums' order is the pixels' order;
        # np.take along axis 0 gathers rows several times faster than fancy indexing)
        at = np.flatnonzero(planar)
        ids = np.take(labels.ravel(), at).astype(np.intp)
        b = np.take(np.asarray(normals, dtype=np.float32).reshape(-1, 3), at, axis=0)
        if cnm is not None:
            cos = np.einsum("ij,ij->i", np.take(np.asarray(cnm, dtype=np.float32).reshape(-1, 3), at, axis=0), b)
        else:  # per-pixel dot product with the plane's normal, by component
            table = np.asarray(plane_normals, dtype=np.float32).reshape(-1, 3)
            lut = np.zeros((max(num_planes, table.shape[0]) + 1, 3), dtype=np.float32)
            lut[1:table.shape[0] + 1] = table
            undefined = ~np.any(lut != 0, axis=1)
            lut[undefined] = np.nan  # the CNM is the local normal there: angle 0
            cos = np.take(lut[:, 0], ids) * b[:, 0]
            for axis in (1, 2):
                cos += np.take(lut[:, axis], ids) * b[:, axis]
            np.nan_to_num(cos, copy=False, nan=1.0)
        angles = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        stats["cnm_local_angle_deg"] = float(np.sum(angles, dtype=np.float64) / num_planar)
    if depth is not None and K is not None and params is not None and num_planes:
        check_array("depth", depth, shape=(h, w), dtype_kind="fiu")
        check_array("K", K, shape=(3, 3), dtype_kind="fiu")
        params = _check_params(params, num_planes)
        if params is None:  # for the type checker: params was given
            raise InputError("params: expected (P, 4) plane parameters")
        z = np.asarray(depth, dtype=np.float32).ravel()
        # n . X - d per pixel as (a u + b v + c) z - d
        coef = plane_pixel_coefficients(params[:num_planes], K).astype(np.float32)
        at = np.flatnonzero(np.isfinite(z) & (z > 0) & (labels.ravel() > 0))
        ids = np.take(labels.ravel(), at).astype(np.intp)
        v, u = np.divmod(at, w)
        c = [np.take(coef[:, j], ids) for j in range(4)]  # per-pixel plane coefficients
        distance = np.abs((c[0] * u.astype(np.float32) + c[1] * v.astype(np.float32) + c[2]) * np.take(z, at) - c[3])
        totals = np.bincount(ids, weights=distance, minlength=num_planes + 1)[1:]
        counts = np.bincount(ids, minlength=num_planes + 1)[1:]
        has = counts > 0
        if has.any():
            stats["plane_residual_m"] = float(np.mean(totals[has] / counts[has]))
    return stats
