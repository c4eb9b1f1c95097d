"""Plane fits: total least squares on points or on weighted moment sums (one plane or many at once), a test of
whether two point sets lie on one plane, the smallest eigenpair of a 3 x 3 covariance in closed form, per-label
moment sums and an in-plane basis.

Camera-frame rows ``(nx, ny, nz, d)`` with ``n . X = d``, ``n`` unit facing the camera (``d < 0``), metres.
"""

from __future__ import annotations

import math

import numpy as np

from cnmprep.errors import InputError, check_array


def orient_plane(normal: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    """Flip ``(n, d)`` so that the normal faces the camera (``d < 0``: the origin is on the side ``n``
    points to)."""
    if d > 0:
        return -normal, -d
    return normal, d


def fit_plane(points: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """Total least squares plane through ``points`` (N, 3) metres, optionally weighted (N,).

    Returns ``(n (3,) float64 unit facing the camera, d, weighted mean squared distance)``.
    """
    pts = np.asarray(points, dtype=np.float64)
    if weights is None:
        weights = np.ones(len(pts))
    wsum = float(weights.sum())
    centroid = weights @ pts / wsum
    centred = pts - centroid
    cov = (centred * weights[:, None]).T @ centred / wsum
    return plane_from_moments(wsum, centroid * wsum, cov * wsum + np.outer(centroid, centroid) * wsum)


def point_moments(points: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted moment sums of ``points`` (N, 3) float64 with ``weights`` (N,): ``(sum w, (3,) sum w X,
    (3, 3) sum w X X^T)``, as :func:`plane_from_moments` takes them."""
    return float(weights.sum()), weights @ points, (points * weights[:, None]).T @ points


_EXACT_M = 1e-7  # distances (metres) that count as zero in coplanarity_f


def coplanarity_f(points_a: np.ndarray, weights_a: np.ndarray, points_b: np.ndarray, weights_b: np.ndarray
                  ) -> float:
    """F statistic of the hypothesis that two weighted point sets lie on one plane.

    With ``RSS`` the weighted sum of squared distances to a total least squares plane (:func:`fit_plane`) of
    ``a``, of ``b`` and of both together: ``F = ((RSS_ab - RSS_a - RSS_b) / 3) / ((RSS_a + RSS_b) / (Na + Nb - 6))``,
    the rise of the residual when one plane replaces two, per the 3 parameters given up, over the two planes'
    residual per degree of freedom. For independent noise about one plane (weights proportional to the inverse noise
    variances) it follows about F(3, Na + Nb - 6), whose 99th percentile is 3.8 for large N. It is free of the noise's
    scale: noise stronger than the weights say does not make one plane look like two. Two faces a few degrees or a few
    noise standard deviations apart give F in the hundreds or more.

    Args:
        points_a: (Na, 3) float points, metres, any frame (the same for both); weights_a: (Na,) positive finite.
        points_b: (Nb, 3), weights_b: (Nb,) likewise; Na, Nb >= 3 and Na + Nb > 6.

    Returns:
        F (float, >= 0); 0 when both sets lie exactly on one plane (residuals under 0.1 um), ``inf`` when each is
        exactly planar and they are not one plane.
    """
    check_array("points_a", points_a, shape=(None, 3), dtype_kind="f")
    check_array("points_b", points_b, shape=(None, 3), dtype_kind="f")
    check_array("weights_a", weights_a, shape=(len(points_a),), dtype_kind="f")
    check_array("weights_b", weights_b, shape=(len(points_b),), dtype_kind="f")
    na, nb = len(points_a), len(points_b)
    if na < 3 or nb < 3 or na + nb <= 6:
        raise InputError(f"coplanarity_f: expected at least 3 points in each set and more than 6 in all, got {na} "
                         f"and {nb}")
    for name, w in (("weights_a", weights_a), ("weights_b", weights_b)):
        if not (np.all(np.isfinite(w)) and np.all(w > 0)):
            raise InputError(f"coplanarity_f: {name}: expected positive finite weights")

    def rss(wsum: float, first: np.ndarray, second: np.ndarray) -> float:
        return plane_from_moments(wsum, first, second)[2] * wsum

    centre = np.asarray(points_a, np.float64).mean(axis=0)  # the moments' round-off grows with the distance
    ma = point_moments(np.asarray(points_a, np.float64) - centre, np.asarray(weights_a, np.float64))
    mb = point_moments(np.asarray(points_b, np.float64) - centre, np.asarray(weights_b, np.float64))
    separate = rss(*ma) + rss(*mb)
    joint = rss(ma[0] + mb[0], ma[1] + mb[1], ma[2] + mb[2])
    exact = _EXACT_M ** 2 * (ma[0] + mb[0])  # residuals below this are the round-off of exact points
    if joint <= exact:
        return 0.0
    if separate <= exact:
        return math.inf
    return max(joint - separate, 0.0) / 3.0 / (separate / (na + nb - 6))


def axial_noise_moment(rays: np.ndarray, weights: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(3, 3) float64 ``sum w sigma^2 r r^T``: what axial depth noise adds in expectation to the second moment of
    :func:`point_moments`. A point ``X = z r`` seen along the ray ``r`` (its camera z component 1, so ``|r| >= 1``)
    moves along it by ``dz ~ N(0, sigma^2)``. Subtracted from the second moment, it removes the bias of the
    fitted normal away from the viewing directions (errors in variables), which planes not much wider than their
    noise suffer: a board 4 cm wide at 2 m, seen from 8 views, tilts 2-3 deg.

    Args:
        rays: (N, 3) float, the points' rays in the frame of the points (``(X - camera centre) / z``);
        weights: (N,) the moments' weights; sigma: (N,) axial noise standard deviation (metres).
    """
    check_array("rays", rays, shape=(None, 3), dtype_kind="f")
    check_array("weights", weights, shape=(len(rays),), dtype_kind="f")
    check_array("sigma", sigma, shape=(len(rays),), dtype_kind="f")
    scaled = rays * (weights * sigma * sigma)[:, None]
    return scaled.T @ rays


def in_plane_cells(points: np.ndarray, e1: np.ndarray, e2: np.ndarray, size_m: float) -> np.ndarray:
    """(N,) int64 code of the square in-plane cell of side ``size_m`` (metres) that holds each of ``points``
    (N, 3), on the plane axes ``e1``, ``e2`` (3,) unit: equal codes, equal cells."""
    cells = np.floor(np.stack([points @ e1, points @ e2], axis=1) / size_m).astype(np.int64)
    return cells[:, 0] * (1 << 32) + cells[:, 1]


def plane_from_moments(wsum: float, first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Plane from weighted moment sums: ``wsum = sum w``, ``first`` (3,) ``= sum w X``, ``second`` (3, 3)
    ``= sum w X X^T`` (float64). Returns ``(n, d, weighted mean squared distance)``, n facing the camera."""
    mean = first / wsum
    cov = second / wsum
    cov -= mean[:, None] * mean[None, :]
    n, smallest = smallest_eigenpair(cov)
    n, d = orient_plane(n, float(n @ mean))
    return n, d, max(smallest, 0.0)


def smallest_eigenpair(matrix: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit eigenvector (3,) float64 (sign arbitrary) and eigenvalue of the smallest eigenvalue of a
    symmetric (3, 3) matrix.

    Closed form (a single small matrix is dominated by the call overhead of ``np.linalg.eigh``): the
    eigenvalue by the trigonometric solution of the characteristic cubic, the eigenvector as the largest
    cross product of two rows of ``matrix - lambda I``. Falls back to ``eigh`` when those rows do not span
    a plane (the smallest eigenvalue is not simple: points on a line, or all the same).
    """
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = matrix.tolist()
    q = (a00 + a11 + a22) / 3.0
    off = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = math.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * off) / 6.0)
    if p > 0.0:
        det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
        r = min(1.0, max(-1.0, det / (2.0 * p * p * p)))
        smallest = q + 2.0 * p * math.cos(math.acos(r) / 3.0 + 2.0 * math.pi / 3.0)
        r0 = (a00 - smallest, a01, a02)
        r1 = (a01, a11 - smallest, a12)
        r2 = (a02, a12, a22 - smallest)
        best, best_norm = None, 0.0
        for x, y in ((r0, r1), (r0, r2), (r1, r2)):
            c = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
            norm = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
            if norm > best_norm:
                best, best_norm = c, norm
        if best is not None and best_norm > 1e-20 * (p * p) ** 2:
            scale = 1.0 / math.sqrt(best_norm)
            return np.array([best[0] * scale, best[1] * scale, best[2] * scale]), smallest
    evals, evecs = np.linalg.eigh(matrix)
    return evecs[:, 0].copy(), float(evals[0])


def planes_from_moments(wsum: np.ndarray, first: np.ndarray, second: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised :func:`plane_from_moments`: (G,), (G, 3), (G, 3, 3) -> normals (G, 3), d (G,), mse (G,).

    Groups with ``wsum <= 0`` give a zero normal, d = 0 and mse = inf.
    """
    ok = wsum > 0
    safe = np.where(ok, wsum, 1.0)
    mean = first / safe[:, None]
    cov = second / safe[:, None, None] - mean[:, :, None] * mean[:, None, :]
    cov[~ok] = np.eye(3)
    evals, evecs = np.linalg.eigh(cov)
    n = evecs[:, :, 0]
    d = np.einsum("gi,gi->g", n, mean)
    flip = d > 0
    n[flip] *= -1
    d[flip] *= -1
    mse = np.maximum(evals[:, 0], 0.0)
    n[~ok] = 0
    d[~ok] = 0
    mse[~ok] = np.inf
    return n, d, mse


def label_moments(labels: np.ndarray, points: np.ndarray, weights: np.ndarray, num_labels: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted moment sums of the points of each label.

    Args:
        labels: (N,) int in 0..num_labels (0 ignored); points: (3, N) metres; weights: (N,).
    Returns:
        ``count (L,), wsum (L,), first (L, 3), second (L, 3, 3)`` float64 for labels 1..L.
    """
    size = num_labels + 1
    count = np.bincount(labels, minlength=size)[1:].astype(np.float64)
    wsum = np.bincount(labels, weights=weights, minlength=size)[1:]
    first = np.empty((num_labels, 3))
    second = np.empty((num_labels, 3, 3))
    pts = np.asarray(points, dtype=np.float64)
    for i in range(3):
        wi = weights * pts[i]
        first[:, i] = np.bincount(labels, weights=wi, minlength=size)[1:]
        for j in range(i, 3):
            second[:, i, j] = second[:, j, i] = np.bincount(labels, weights=wi * pts[j], minlength=size)[1:]
    return count, wsum, first, second


def mean_oriented_normal(normals: np.ndarray, weights: np.ndarray, reference: np.ndarray) -> np.ndarray | None:
    """Unit weighted mean (3,) float64 of ``normals`` (N, 3) each flipped to the side of ``reference`` (3,), with
    ``weights`` (N,); zero rows (undefined normals) count for nothing. None when the mean is zero."""
    total = weights @ (normals * np.sign(normals @ reference)[:, None])
    norm = float(np.linalg.norm(total))
    return total / norm if norm > 0 else None


def median_normal_angle_deg(normals: np.ndarray, normal: np.ndarray) -> float | None:
    """Median angle (degrees, the sign ignored) between the defined rows of ``normals`` (N, 3) unit (zero rows:
    undefined) and the unit ``normal`` (3,); None when no row is defined."""
    defined = normals[np.any(normals != 0, axis=1)]
    if not len(defined):
        return None
    return float(np.degrees(np.median(np.arccos(np.clip(np.abs(defined @ normal), 0.0, 1.0)))))


def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (3,) float64 completing the unit ``normal`` (3,) to a right-handed orthonormal
    basis ``(e1, e2, normal)`` (written out: ``np.cross`` costs more than the rest of a small fit)."""
    nx, ny, nz = (float(c) for c in normal)
    ax, ay, az = abs(nx), abs(ny), abs(nz)
    if ax <= ay and ax <= az:  # e1 = normal x (the axis the normal is least aligned with)
        e1 = np.array([0.0, nz, -ny])
    elif ay <= az:
        e1 = np.array([-nz, 0.0, nx])
    else:
        e1 = np.array([ny, -nx, 0.0])
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([ny * e1[2] - nz * e1[1], nz * e1[0] - nx * e1[2], nx * e1[1] - ny * e1[0]])
    return e1, e2


def snap_normal(wsum: float, first: np.ndarray, second: np.ndarray, normal: np.ndarray, references: np.ndarray,
                max_deg: float, max_chi2_parallel: float, max_chi2_perpendicular: float) -> np.ndarray:
    """The normal of a plane fitted on weighted moments, constrained to be parallel or perpendicular to one of
    ``references`` when the data allow it: the constraint is tried only within ``max_deg`` of it, and kept when the
    weighted squared residual grows by at most ``max_chi2_parallel`` (2 constrained degrees of freedom) or
    ``max_chi2_perpendicular`` (1), in units of the weights (inverse noise variances: a chi-square increase).
    Parallel wins over perpendicular, then the smallest increase. A structural prior for the planes the data
    constrain weakly (a thin strip's tilt about its long axis), which a room's large planes give.

    Args:
        wsum, first (3,), second (3, 3): weighted moments ``sum w``, ``sum w X``, ``sum w X X^T`` (float64).
        normal: (3,) unit, the unconstrained fit; references: (R, 3) unit normals.
    Returns:
        (3,) float64 unit normal, on the side of ``normal``.
    """
    check_array("first", first, shape=(3,), dtype_kind="f")
    check_array("second", second, shape=(3, 3), dtype_kind="f")
    check_array("normal", normal, shape=(3,), dtype_kind="f")
    check_array("references", references, shape=(None, 3), dtype_kind="f")
    if not wsum > 0 or not 0 <= max_deg < 45:
        raise InputError(f"snap_normal: expected wsum > 0 and max_deg in [0, 45), got {wsum}, {max_deg}")
    mean = first / wsum
    cov = second / wsum - np.outer(mean, mean)
    base = float(normal @ cov @ normal)
    cos_par = np.cos(np.deg2rad(max_deg))
    sin_perp = np.sin(np.deg2rad(max_deg))
    best: tuple[int, float, np.ndarray] | None = None
    for m in np.asarray(references, np.float64).reshape(-1, 3):
        c = float(normal @ m)
        if abs(c) >= cos_par:
            cand, dof, limit = np.sign(c) * m, 0, max_chi2_parallel
        elif abs(c) <= sin_perp:
            e1, e2 = plane_basis(m)  # the smallest-variance direction within the plane perpendicular to m
            sub = np.array([[e1 @ cov @ e1, e1 @ cov @ e2], [e2 @ cov @ e1, e2 @ cov @ e2]])
            vals, vecs = np.linalg.eigh(sub)
            cand = vecs[0, 0] * e1 + vecs[1, 0] * e2
            cand /= np.linalg.norm(cand)
            if cand @ normal < 0:
                cand = -cand
            dof, limit = 1, max_chi2_perpendicular
        else:
            continue
        increase = wsum * (float(cand @ cov @ cand) - base)
        if increase <= limit and (best is None or (dof, increase) < (best[0], best[1])):
            best = (dof, increase, cand)
    return np.asarray(normal, np.float64) if best is None else best[2]
