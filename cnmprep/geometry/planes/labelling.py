"""Labelling: candidate planes to per-pixel labels (guided by the proposers' coarse labels), 8-connected
components, the full-resolution labels at region boundaries, and the growth of rendered planes into the boundary
bands a normal gate leaves unlabelled (the filling of enclosed holes: :mod:`cnmprep.geometry.planes.filling`).

All in the camera frame, metres; plane rows ``(nx, ny, nz, d)`` with ``n . X = d`` and ``d < 0``.
"""

from __future__ import annotations

import cv2
import numpy as np

from cnmprep.errors import InputError, check_array
from cnmprep.geometry.camera import plane_pixel_coefficients
from cnmprep.geometry.noise import depth_sigma
from cnmprep.geometry.planes.config import PlaneConfig
from cnmprep.geometry.planes.frame import Frame

MIXED_CHUNK = 65536


def nearest_plane(points: np.ndarray, normals: np.ndarray, thresh: np.ndarray, planes: np.ndarray,
                  cos_max_angle: float | np.floating) -> np.ndarray:
    """Label each point with the plane it is an inlier of, the nearest in units of its threshold.

    Args:
        points: (3, N) float32 metres; normals: (3, N) float32; thresh: (N,) float32 metres (0 = never).
        planes: (P, 4) plane rows; cos_max_angle: cosine of the largest normal angle of an inlier.
    Returns:
        (N,) int32, 0 = inlier of no plane, else 1 + index into ``planes``.
    """
    n = planes[:, :3].astype(np.float32)
    d = planes[:, 3].astype(np.float32)
    chosen = np.zeros(points.shape[1], dtype=np.int32)
    for start in range(0, points.shape[1], MIXED_CHUNK):
        stop = start + MIXED_CHUNK
        dist = n @ points[:, start:stop]
        dist -= d[:, None]
        np.abs(dist, out=dist)
        with np.errstate(divide="ignore", invalid="ignore"):
            dist /= thresh[start:stop]
        np.putmask(dist, (n @ normals[:, start:stop]) < cos_max_angle, np.inf)
        best = dist.min(axis=0)
        part = chosen[start:stop]
        for plane in range(len(planes) - 1, -1, -1):
            np.putmask(part, dist[plane] == best, plane + 1)
        part[~(best <= 1.0)] = 0
    return chosen


def assign_pixels(frame: Frame, planes: np.ndarray, coarse: np.ndarray, step: int, cos_max_angle: float | np.floating,
                  spacing: int = 1) -> np.ndarray:
    """Per-pixel labels from candidate planes, guided by a coarse labelling.

    A pixel is an inlier of a plane when its point-to-plane distance is within its threshold and its
    normal within the angle; it takes the inlier plane nearest in units of its threshold. Pixels whose
    3 x 3 coarse neighbourhood holds a single plane are tested against that plane only, pixels whose
    neighbourhood holds no plane stay 0, the others (region boundaries, unknown) against all planes.

    Args:
        frame: prepared inputs; planes: (C, 4) plane rows.
        coarse: (Hc, Wc) int32 coarse labels, cell (i, j) covering pixels [i*step, (i+1)*step) x
            [j*step, (j+1)*step): 1..C = that candidate, 0 = no plane, -1 = unknown.
        step: coarse cell size in full-resolution pixels; cos_max_angle: cosine of the normal angle.
        spacing: pixel (r, c) of ``frame`` is full-resolution pixel (r * spacing, c * spacing).
    Returns:
        (H, W) int32 labels, 0 = no plane, else 1 + index into ``planes``.
    """
    h, w = frame.shape
    if len(planes) == 0:
        return np.zeros((h, w), dtype=np.int32)
    gh, gw = -(-h * spacing // step), -(-w * spacing // step)
    padded = np.full((gh, gw), -1, dtype=np.int32)
    padded[: coarse.shape[0], : coarse.shape[1]] = coarse[:gh, :gw]
    kernel = np.ones((3, 3), np.uint8)
    as_float = padded.astype(np.float32)
    lo = cv2.erode(as_float, kernel, borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(as_float, kernel, borderType=cv2.BORDER_REPLICATE)
    uniform = np.where(lo == hi, padded, -1)
    rows = np.minimum(np.arange(h) * spacing // step, gh - 1)
    cols = np.minimum(np.arange(w) * spacing // step, gw - 1)
    fine = uniform[rows[:, None], cols[None, :]].ravel()
    usable = frame.usable.ravel()
    xyz = frame.xyz.reshape(3, -1)
    nrm = frame.nrm.reshape(3, -1)
    thresh = frame.thresh.ravel()
    # pixels with a single candidate: elementwise over the image with that plane's parameters
    table = np.concatenate([np.zeros((1, 4), np.float32), planes.astype(np.float32)]).T.copy()
    which = np.maximum(fine, 0)
    nx, ny, nz, offset = (column[which] for column in table)
    dist = xyz[0] * nx
    dist += xyz[1] * ny
    dist += xyz[2] * nz
    dist -= offset
    agree = nrm[0] * nx
    agree += nrm[1] * ny
    agree += nrm[2] * nz
    inlier = (np.abs(dist) <= thresh) & (agree >= cos_max_angle) & (fine > 0) & usable
    labels = np.where(inlier, which, 0).astype(np.int32)
    mixed = np.flatnonzero((fine < 0) & usable)
    if len(mixed):
        labels[mixed] = nearest_plane(xyz[:, mixed], nrm[:, mixed], thresh[mixed], planes, cos_max_angle)
    return labels.reshape(h, w)


def label_bounding_boxes(labels: np.ndarray, num_labels: int) -> np.ndarray:
    """(num_labels + 1, 4) int64 rows ``(row0, row1, col0, col1)`` (half open) of each label of an
    (H, W) int label image; labels absent give an empty box (0, 0, 0, 0)."""
    h, w = labels.shape
    rows = np.bincount((labels * h + np.arange(h)[:, None]).ravel(), minlength=(num_labels + 1) * h)
    cols = np.bincount((labels * w + np.arange(w)[None, :]).ravel(), minlength=(num_labels + 1) * w)
    in_row = rows.reshape(num_labels + 1, h) > 0
    in_col = cols.reshape(num_labels + 1, w) > 0
    boxes = np.zeros((num_labels + 1, 4), dtype=np.int64)
    present = in_row.any(axis=1)
    boxes[present, 0] = np.argmax(in_row[present], axis=1)
    boxes[present, 1] = h - np.argmax(in_row[present, ::-1], axis=1)
    boxes[present, 2] = np.argmax(in_col[present], axis=1)
    boxes[present, 3] = w - np.argmax(in_col[present, ::-1], axis=1)
    return boxes


def split_components(labels: np.ndarray, num_labels: int, min_pixels: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split every label of an (H, W) int32 image into its 8-connected components.

    Components under ``min_pixels`` become 0. Components are searched inside each label's bounding box
    on the every-2nd-pixel grid grown by 2 pixels (a 4x cheaper box; only pixels of a label farther than
    that from its grid pixels, i.e. tiny specks, can be left out). Returns ``(new labels (H, W) int32
    numbered 1..M, parent (M,) int64 = the input label each component came from, boxes (M, 4) int64 rows
    (row0, row1, col0, col1), half open)``.
    """
    h, w = labels.shape
    out = np.zeros_like(labels, dtype=np.int32)
    parents: list[int] = []
    comp_boxes: list[np.ndarray] = []
    boxes = label_bounding_boxes(labels[::2, ::2], num_labels) * 2
    present = boxes[:, 1] > boxes[:, 0]
    boxes[:, [0, 2]] = np.maximum(boxes[:, [0, 2]] - 2, 0)
    boxes[:, 1] = np.minimum(boxes[:, 1] + 2, h)
    boxes[:, 3] = np.minimum(boxes[:, 3] + 2, w)
    boxes[~present] = 0
    next_id = 1
    for label in range(1, num_labels + 1):
        r0, r1, c0, c1 = boxes[label]
        if r1 <= r0:
            continue
        crop = labels[r0:r1, c0:c1] == label
        count, comp, stats, _ = cv2.connectedComponentsWithStats(crop.view(np.uint8), connectivity=8)
        keep = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_pixels) + 1
        if len(keep) == 0:
            continue
        remap = np.zeros(count, dtype=np.int32)
        remap[keep] = np.arange(next_id, next_id + len(keep), dtype=np.int32)
        np.copyto(out[r0:r1, c0:c1], remap[comp], where=crop)
        parents.extend([label] * len(keep))
        st = stats[keep]
        top, left = st[:, cv2.CC_STAT_TOP] + r0, st[:, cv2.CC_STAT_LEFT] + c0
        comp_boxes.append(np.stack([top, top + st[:, cv2.CC_STAT_HEIGHT], left, left + st[:, cv2.CC_STAT_WIDTH]],
                                   axis=1))
        next_id += len(keep)
    boxes_out = np.concatenate(comp_boxes).astype(np.int64) if comp_boxes else np.zeros((0, 4), np.int64)
    return out, np.asarray(parents, dtype=np.int64), boxes_out


def refine_boundaries(frame: Frame, low_labels: np.ndarray, params: np.ndarray, cos_max_angle: float | np.floating,
                      step: int) -> np.ndarray:
    """Full-resolution labels from labels on every ``step``-th pixel.

    A pixel whose 3 x 3 neighbourhood on the coarse grid holds one label takes it. Any other pixel with
    valid depth and normal takes the nearer (in units of its threshold) of the two plane labels of that
    neighbourhood (smallest and largest) it is an inlier of (distance and ``cos_max_angle``), else 0;
    unusable boundary pixels keep the coarse label.

    Args:
        frame: full-resolution inputs; low_labels: (ceil(H/step), ceil(W/step)) int labels 0..P;
        params: (P, 4) plane rows, P <= ``MAX_PLANES_LIMIT``.
    Returns:
        (H, W) uint8 labels.
    """
    h, w = frame.shape
    hl, wl = low_labels.shape
    low = low_labels.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(low, kernel, borderType=cv2.BORDER_REPLICATE)
    lo_nonzero = cv2.erode(np.where(low > 0, low, np.uint8(255)), kernel, borderType=cv2.BORDER_REPLICATE)
    mixed = (cv2.erode(low, kernel, borderType=cv2.BORDER_REPLICATE) != hi).view(np.uint8)

    def up(image: np.ndarray) -> np.ndarray:  # nearest-neighbour x step (OpenCV: floor(x / step))
        return cv2.resize(image, (wl * step, hl * step), interpolation=cv2.INTER_NEAREST)[:h, :w]

    labels = np.ascontiguousarray(up(low))
    boundary = np.flatnonzero(up(mixed).view(bool).ravel() & frame.usable.ravel())
    if len(boundary) == 0 or len(params) == 0:
        return labels
    low_index = (boundary // w) // step * wl + (boundary % w) // step
    xyz = np.take(frame.xyz.reshape(3, -1), boundary, axis=1)  # np.take: several times faster than [:, index]
    nrm = np.take(frame.nrm.reshape(3, -1), boundary, axis=1)
    thresh = np.take(frame.thresh.ravel(), boundary)
    table = np.concatenate([np.zeros((1, 4), np.float32), params.astype(np.float32)]).T.copy()
    best_cost = np.full(len(boundary), np.inf, dtype=np.float32)
    best = np.zeros(len(boundary), dtype=np.uint8)
    for option in (hi.ravel()[low_index], lo_nonzero.ravel()[low_index]):
        option = np.where(option <= len(params), option, 0).astype(np.intp)
        nx, ny, nz, offset = (column[option] for column in table)
        cost = np.abs(xyz[0] * nx + xyz[1] * ny + xyz[2] * nz - offset) / thresh
        agree = nrm[0] * nx + nrm[1] * ny + nrm[2] * nz
        ok = (option > 0) & (agree >= cos_max_angle) & (cost <= 1.0) & (cost < best_cost)
        best_cost = np.where(ok, cost, best_cost)
        best = np.where(ok, option, best).astype(np.uint8)
    labels.ravel()[boundary] = best
    return labels


def check_rendered_labels(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, params: np.ndarray,
                          max_id: int | None = None) -> tuple[np.ndarray, int]:
    """The input checks of a label image over its frame (:func:`grow_into_boundaries`,
    :func:`~cnmprep.geometry.planes.filling.fill_enclosed_inliers`): ``labels`` (H, W) int ids 0..P' (and at most
    ``max_id``), ``depth`` (H, W) float, ``K`` (3, 3), ``params`` (P', 4) camera-frame rows. Returns ``(params``
    as (P', 4) float64, the largest id``)``; raises InputError."""
    check_array("labels", labels, ndim=2, dtype_kind="iu")
    check_array("depth", depth, shape=tuple(labels.shape), dtype_kind="f")
    check_array("K", K, shape=(3, 3), dtype_kind="fiu")
    params = np.asarray(params, dtype=np.float64).reshape(-1, 4)
    top = int(labels.max()) if labels.size else 0
    limit = len(params) if max_id is None else min(len(params), max_id)
    if top > limit or (labels.size and int(labels.min()) < 0):
        raise InputError(f"labels: expected ids 0..{limit}, got {int(labels.min())}..{top}")
    return params, top


def check_count(name: str, value: object) -> None:
    """Raise InputError unless ``value`` is an integer >= 0 (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise InputError(f"{name}: expected an integer >= 0, got {value!r}")


def grow_into_boundaries(labels: np.ndarray, depth: np.ndarray, K: np.ndarray, params: np.ndarray,
                         config: PlaneConfig, reach_px: int, normals: np.ndarray | None = None,
                         max_angle_deg: float = 90.0, front_sigmas: float | None = None,
                         only: np.ndarray | None = None) -> np.ndarray:
    """Unlabelled pixels near a plane's region take that plane where their point is its inlier by distance.

    A rendering or a labelling that gates on the local normal leaves a band of a few pixels unlabelled along every
    plane's boundary, where the normal windows straddle the edge; thin planes (a table's front edge, a shelf board)
    lose much of their width to it, and PlaneRCNN's width rule then drops them. A pixel with valid depth and no
    label within ``reach_px`` pixels (Chebyshev) of a pixel of plane ``l`` takes ``l`` when its point-to-plane
    distance is within ``config``'s inlier threshold (``inlier_sigmas * sigma(z) + inlier_floor_m``) and (with
    ``normals``) its local normal within the loose ``max_angle_deg`` of the plane's; of the largest and the smallest
    id within its reach (the two faces of a crease), the nearer in units of the threshold (the smaller id on a
    tie), so that a pixel of one face is not given to the other because that one's region came closer. With
    ``front_sigmas`` a pixel's point may lie at most that many noise widths in front of the plane (toward the
    camera): a surface standing or lying on the plane rises from it in front of it, so the growth stops where it
    leaves the noise, while the plane's own pixels scatter on both sides. Pixels without depth, or with ``normals``
    an undefined (zero) one, stay unlabelled.

    Args:
        labels: (H, W) int plane ids, 0 = none, 1..P indexing ``params``.
        depth: (H, W) float metres, 0 (or non-finite) = invalid.
        K: (3, 3) intrinsics in pixels.
        params: (P', 4) float camera-frame rows ``(n, d)`` with ``n . X = d`` (P' >= the largest id).
        config: the noise model and inlier threshold.
        reach_px: how far (pixels) from a plane's region its pixels are taken (0: none).
        normals: optional (H, W, 3) float camera-frame unit local normals (0 = undefined).
        max_angle_deg: with ``normals``, the largest angle (degrees, in (0, 90]) between a pixel's normal and the
            plane's, either orientation.
        front_sigmas: optional bound (>= 0) on the signed distance toward the camera, in noise widths ``sigma(z)``.
        only: optional (H, W) bool: only these pixels may be taken (the others' outcome is not computed).
    Returns:
        (H, W) labels of ``labels``' dtype (a new array).
    Raises:
        InputError: shapes or values out of range.
    """
    params, top = check_rendered_labels(labels, depth, K, params, (1 << 16) - 1)
    h, w = labels.shape
    check_count("reach_px", reach_px)
    if normals is not None:
        check_array("normals", normals, shape=(h, w, 3), dtype_kind="f")
    if not 0 < max_angle_deg <= 90:
        raise InputError(f"max_angle_deg: expected in (0, 90] degrees, got {max_angle_deg!r}")
    if front_sigmas is not None and not front_sigmas >= 0:
        raise InputError(f"front_sigmas: expected >= 0 or None, got {front_sigmas!r}")
    if only is not None:
        check_array("only", only, shape=(h, w), dtype_kind="b")
    out = np.array(labels, copy=True)
    if reach_px == 0 or top == 0:
        return out
    ids = out.astype(np.uint16)
    labelled = ids > 0
    window = np.ones((2 * reach_px + 1, 2 * reach_px + 1), np.uint8)
    largest = cv2.dilate(ids, window)
    candidates = (largest > 0) & ~labelled & np.greater(depth, 0)  # False for NaN depth
    if only is not None:
        candidates &= only
    at = np.flatnonzero(candidates)
    if len(at) == 0:
        return out
    ids[~labelled] = 0xFFFF
    smallest = np.take(cv2.erode(ids, window).ravel(), at).astype(np.intp)
    largest = np.take(largest.ravel(), at).astype(np.intp)
    z = np.take(np.asarray(depth).ravel(), at).astype(np.float64)
    keep = np.isfinite(z)
    if normals is not None:
        nrm = np.take(np.asarray(normals).reshape(-1, 3), at, axis=0).astype(np.float64)
        keep &= np.any(nrm != 0, axis=1)
        nrm = nrm[keep]
    at, z, smallest, largest = at[keep], z[keep], smallest[keep], largest[keep]
    sigma = depth_sigma(z, config.noise_coeff)
    thresh = config.inlier_threshold(sigma)
    v, u = np.divmod(at, w)
    coef = plane_pixel_coefficients(params[:top], K)  # per id: n . X - d = (a u + b v + c) z - d
    cos_min = np.cos(np.deg2rad(max_angle_deg))
    best = np.zeros(len(at), np.intp)
    best_cost = np.full(len(at), np.inf)
    for candidate in (smallest, largest):
        c = coef[candidate]
        signed = (c[:, 0] * u + c[:, 1] * v + c[:, 2]) * z - c[:, 3]  # > 0: in front of the plane
        cost = np.abs(signed) / thresh
        take = (cost <= 1.0) & (cost < best_cost)
        if front_sigmas is not None:
            take &= signed <= front_sigmas * sigma
        if normals is not None:
            take &= np.abs(np.einsum("ij,ij->i", nrm, params[candidate - 1, :3])) >= cos_min
        best[take], best_cost[take] = candidate[take], cost[take]
    won = best > 0
    out.ravel()[at[won]] = best[won]
    return out


def drop_specks(labels: np.ndarray, min_pixels: int) -> np.ndarray:
    """Labels with each plane's specks removed: the 4-connected pieces of one label (pixels joined only through
    pixels of the same label) under ``min_pixels`` become 0; larger pieces keep their label.

    One pass over the whole image: the labels on a twice-as-fine grid whose in-between cells join two 4-neighbours
    of the same label, so that the components of one binary image are the pieces of every label at once.

    Args:
        labels: (H, W) int plane ids, 0 = none.
        min_pixels: the least piece kept (pixels); 0 or 1 keeps everything.
    Returns:
        (H, W) labels of ``labels``' dtype (a new array).
    Raises:
        InputError: a label image that is not 2-D integer, or a negative or non-integer ``min_pixels``.
    """
    check_array("labels", labels, ndim=2, dtype_kind="iu")
    check_count("min_pixels", min_pixels)
    labels = np.asarray(labels)
    h, w = labels.shape
    if min_pixels <= 1 or labels.size == 0:
        return labels.copy()
    labelled = labels > 0
    fine = np.zeros((2 * h - 1, 2 * w - 1), dtype=np.uint8)
    fine[::2, ::2] = labelled
    np.logical_and(labels[:, :-1] == labels[:, 1:], labelled[:, 1:], out=fine[::2, 1::2].view(bool))
    np.logical_and(labels[:-1, :] == labels[1:, :], labelled[1:, :], out=fine[1::2, ::2].view(bool))
    count, components = cv2.connectedComponents(fine, connectivity=4, ltype=cv2.CV_32S)
    piece = np.asarray(components[::2, ::2], dtype=np.int32)
    size = np.bincount(piece.ravel(), minlength=count)
    keep = size >= min_pixels
    keep[0] = False
    return np.where(keep[piece], labels, 0).astype(labels.dtype, copy=False)
