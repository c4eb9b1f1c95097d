"""Surface normals from a depth map: masked least-squares plane fits over image windows, in torch.

One implementation serves the ground truth (no gradients, adaptive window) and the training loss (with
gradients, fixed window). Window sums are never taken from an unfolded copy of the neighbourhoods:

* Fixed window, default ``fit="inverse_depth"``: on a plane the inverse depth ``1/z`` is affine in the
  pixel coordinates, so the plane is a 3-parameter linear regression of ``1/z`` on the pixel offsets from
  the window's centre. Under the Kinect noise model (``sigma_z = sigma0 z^2``) the noise of ``1/z`` is the
  constant ``sigma0``, so this is the maximum-likelihood fit. Its nine masked window sums are separable
  filters (kernels 1, d, d^2) computed as direct sums in the input's dtype (offsets are relative to each
  centre, so float32 loses nothing to cancellation): by shifted slices in torch where a gradient is needed
  or off the CPU, by OpenCV's separable correlation on CPU without gradients (the same sums, faster).
* ``fit="release"``: the release's ``n . X = 1`` least squares (identical values to
  :func:`normals_unfold_reference`); ``fit="ray"``: ``n ~ C^-1 mu`` from the centred covariance C of the
  points (ML for noise along the ray); ``fit="pca"``: total least squares, the smallest-eigenvalue
  eigenvector of C by closed-form inverse iteration with the adjugate (no batched LAPACK call).
* The camera-space fits and the adaptive window use float64 integral images (cumulative sums) of the 10
  point moments (1, x, y, z, xx, xy, xz, yy, yz, zz): one integral image serves every window size and
  offset; the adaptive window is chosen per pixel from the noise model and the fit residual.

Normals are oriented to face the camera (``n . X < 0`` for the pixel's own point).

Conventions (:mod:`cnmprep.geometry.camera`): camera x right, y down, z forward; pixel centres at integer
coordinates; depth in metres with 0 = invalid; undefined normals are (0, 0, 0) with ``valid = False``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from cnmprep.errors import InputError

KINECT_SIGMA0 = 1.425e-3
"""Kinect v1 axial depth noise: ``sigma(z) = KINECT_SIGMA0 * z**2`` metres (z in metres)."""

ADAPTIVE_WINDOWS = (5, 9, 15, 21, 31, 45)
"""Window sizes (pixels, odd) the adaptive estimator chooses from."""

_SHIFTED_WINDOWS = (9, 15)  # sizes also tried shifted off-centre (for pixels next to edges and creases)
_FIT_MODES = ("inverse_depth", "ray", "pca", "release")
_QUANTISATION_VAR = 1e-3 ** 2 / 12  # variance (m^2) of millimetre depth quantisation, the noise floor


# ----------------------------------------------------------------------------------------------- checks
def _check_inputs(depth: Tensor, K: Tensor, window: int) -> tuple[Tensor, Tensor, bool]:
    """Validate and bring ``depth`` to (B, H, W), ``K`` to (B, 3, 3); returns (depth, K, was_batched)."""
    if not isinstance(depth, Tensor):
        raise InputError(f"depth: expected a torch.Tensor, got {type(depth).__name__}")
    if not isinstance(K, Tensor):
        raise InputError(f"K: expected a torch.Tensor, got {type(K).__name__}")
    if depth.ndim not in (2, 3):
        raise InputError(f"depth: expected shape (H, W) or (B, H, W), got {tuple(depth.shape)}")
    if not depth.dtype.is_floating_point:
        raise InputError(f"depth: expected a floating-point tensor (metres), got {depth.dtype}")
    batched = depth.ndim == 3
    if not batched:
        depth = depth[None]
    b, h, w = depth.shape
    if h == 0 or w == 0 or b == 0:
        raise InputError(f"depth: expected a non-empty frame, got shape {tuple(depth.shape)}")
    if K.ndim == 2 and tuple(K.shape) == (3, 3):
        K = K[None].expand(b, 3, 3)
    if tuple(K.shape) != (b, 3, 3):
        raise InputError(f"K: expected shape (3, 3) or ({b}, 3, 3), got {tuple(K.shape)}")
    K = K.to(device=depth.device, dtype=K.dtype if K.dtype.is_floating_point else torch.float64)
    if not bool(torch.isfinite(K).all()):
        raise InputError("K: expected finite intrinsics, got NaN or infinite values")
    if bool((K[:, 0, 0] <= 0).any()) or bool((K[:, 1, 1] <= 0).any()):
        raise InputError(f"K: expected positive focal lengths, got fx={K[:, 0, 0].tolist()}, fy={K[:, 1, 1].tolist()}")
    if not isinstance(window, int) or window < 3 or window % 2 == 0:
        raise InputError(f"window: expected an odd integer >= 3, got {window!r}")
    return depth, K, batched


# ------------------------------------------------------------------------------------------ primitives
def _rays(K: Tensor, h: int, w: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor]:
    """Per-pixel ray components ``((u - cx) / fx, (v - cy) / fy)``, each (B, H, W) (z component is 1)."""
    K = K.to(device=device, dtype=dtype)
    u = torch.arange(w, device=device, dtype=dtype)
    v = torch.arange(h, device=device, dtype=dtype)
    ru = (u[None, None, :] - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None]
    rv = (v[None, :, None] - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None]
    return ru.expand(-1, h, w), rv.expand(-1, h, w)


def _moments(z: Tensor, ru: Tensor, rv: Tensor, weight: Tensor) -> Tensor:
    """(B, 10, H, W) weighted moments [1, x, y, z, xx, xy, xz, yy, yz, zz] of the back-projected points."""
    x, y = z * ru, z * rv
    wx, wy, wz = weight * x, weight * y, weight * z
    return torch.stack([weight, wx, wy, wz, wx * x, wx * y, wx * z, wy * y, wy * z, wz * z], dim=1)


def _integral(moments: Tensor, pad: int) -> Tensor:
    """Integral image (B, C, H + 2 pad + 1, W + 2 pad + 1) of the moments zero-padded by ``pad``."""
    padded = F.pad(moments, (pad + 1, pad, pad + 1, pad))
    return padded.cumsum(dim=-1).cumsum(dim=-2)


def _box(integral: Tensor, pad: int, h: int, w: int, size: int, oy: int = 0, ox: int = 0) -> Tensor:
    """(B, C, H, W) sums over the ``size`` x ``size`` window centred at (v + oy, u + ox) of every pixel."""
    r = size // 2
    y0, x0 = pad + oy - r, pad + ox - r
    y1, x1 = y0 + size, x0 + size
    return (integral[..., y1:y1 + h, x1:x1 + w] - integral[..., y0:y0 + h, x1:x1 + w]
            - integral[..., y1:y1 + h, x0:x0 + w] + integral[..., y0:y0 + h, x0:x0 + w])


def _covariance(sums: Tensor, min_points: int) -> tuple[Tensor, Tensor, tuple[Tensor, ...], Tensor]:
    """Count, mean (B, 3, H, W) and centred covariance entries (c00, c01, c02, c11, c12, c22) of window sums.

    Windows with fewer than ``min_points`` valid points get count 0 (and a harmless covariance)."""
    count = sums[:, 0]
    enough = count >= min_points
    safe = torch.where(enough, count, torch.ones_like(count))
    mean = sums[:, 1:4] / safe[:, None]
    second = sums[:, 4:10] / safe[:, None]
    mx, my, mz = mean[:, 0], mean[:, 1], mean[:, 2]
    cov = (second[:, 0] - mx * mx, second[:, 1] - mx * my, second[:, 2] - mx * mz,
           second[:, 3] - my * my, second[:, 4] - my * mz, second[:, 5] - mz * mz)
    return torch.where(enough, count, torch.zeros_like(count)), mean, cov, enough


def _adjugate(c: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
    """Adjugate (a00, a01, a02, a11, a12, a22) of symmetric 3x3 matrices given by their 6 entries."""
    c00, c01, c02, c11, c12, c22 = c
    return (c11 * c22 - c12 * c12, c02 * c12 - c01 * c22, c01 * c12 - c02 * c11,
            c00 * c22 - c02 * c02, c01 * c02 - c00 * c12, c00 * c11 - c01 * c01)


def _matvec(a: tuple[Tensor, ...], v: tuple[Tensor, Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    a00, a01, a02, a11, a12, a22 = a
    return (a00 * v[0] + a01 * v[1] + a02 * v[2],
            a01 * v[0] + a11 * v[1] + a12 * v[2],
            a02 * v[0] + a12 * v[1] + a22 * v[2])


def _normalise(v: tuple[Tensor, Tensor, Tensor], eps: float) -> tuple[tuple[Tensor, Tensor, Tensor], Tensor]:
    norm_sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    ok = norm_sq > eps
    inv = torch.rsqrt(torch.where(ok, norm_sq, torch.ones_like(norm_sq)))
    return (v[0] * inv, v[1] * inv, v[2] * inv), ok


def _smallest_eigvec(c: tuple[Tensor, ...], iterations: int = 12) -> tuple[Tensor, Tensor]:
    """Unit eigenvector (B, 3, H, W) of the smallest eigenvalue of symmetric PSD 3x3 matrices, and a mask
    of the well-defined ones.

    Inverse iteration with the adjugate ``adj(C) = det(C) C^-1`` (exact for rank-2 C, i.e. points on a
    plane): start from its column with the largest diagonal entry, then multiply ``iterations`` times. The
    error shrinks by ``lambda_min / lambda_mid`` per step. The covariance is scaled by its trace first so
    that the products stay well inside the float range.
    """
    trace = c[0] + c[3] + c[5]
    scale = 1.0 / torch.where(trace > 0, trace, torch.ones_like(trace))
    cs = tuple(e * scale for e in c)
    a = _adjugate(cs)
    d0, d1, d2 = a[0], a[3], a[5]
    use0 = (d0 >= d1) & (d0 >= d2)
    use1 = ~use0 & (d1 >= d2)
    col0, col1, col2 = (a[0], a[1], a[2]), (a[1], a[3], a[4]), (a[2], a[4], a[5])
    v = tuple(torch.where(use0, c0, torch.where(use1, c1, c2)) for c0, c1, c2 in zip(col0, col1, col2))
    # Degenerate (collinear or single-point) windows have adj(C) ~ 0: their plane is undefined.
    well_defined = (d0 + d1 + d2) > 1e-10
    eps = 1e-30
    v, _ = _normalise(v, eps)
    for _ in range(iterations):
        v, _ = _normalise(_matvec(a, v), eps)
    return torch.stack(v, dim=1), well_defined & (trace > 0)


def _release_direction(count: Tensor, mean: Tensor, c: tuple[Tensor, ...]) -> Tensor:
    """Direction of the release's solution ``n = (A^T A)^-1 A^T 1`` from centred statistics, (B, 3, H, W).

    ``A^T A = N (C + mu mu^T)`` and ``A^T 1 = N mu``, so by Sherman-Morrison ``n`` is parallel to
    ``adj(C) mu`` (positive factor), computed stably from the centred covariance. Where the release's
    ``det(A^T A) = N^3 (det C + mu^T adj(C) mu)`` is below 1e-5 it substitutes the identity for
    ``(A^T A)^-1``, giving ``n`` parallel to ``mu``; this reproduces that too.
    """
    a = _adjugate(c)
    mu = (mean[:, 0], mean[:, 1], mean[:, 2])
    adj_mu = _matvec(a, mu)
    det_c = c[0] * a[0] + c[1] * a[1] + c[2] * a[2]
    det_ata = count ** 3 * (det_c + mu[0] * adj_mu[0] + mu[1] * adj_mu[1] + mu[2] * adj_mu[2])
    singular = (det_ata < 1e-5)[:, None]
    return torch.where(singular, mean, torch.stack(adj_mu, dim=1))


def _ray_direction(mean: Tensor, c: tuple[Tensor, ...]) -> tuple[Tensor, Tensor]:
    """Unit plane normal (B, 3, H, W) minimising the residuals along the viewing ray, and a well-defined mask.

    When depth noise acts along the ray ``d`` (as for every depth sensor), the maximum-likelihood plane
    minimises ``n^T C n / (n . d)^2``, whose solution is ``n ~ C^-1 d``; with ``d ~ mu`` this is
    ``adj(C) mu`` (the direction of the release's algebraic fit), exact for noise-free planes. Total least
    squares (``fit="pca"``) instead assumes isotropic noise and is markedly worse on sensor depth.
    """
    trace = c[0] + c[3] + c[5]
    scale = 1.0 / torch.where(trace > 0, trace, torch.ones_like(trace))
    a = _adjugate(tuple(e * scale for e in c))
    mu = (mean[:, 0], mean[:, 1], mean[:, 2])
    mu_norm = torch.sqrt(mu[0] * mu[0] + mu[1] * mu[1] + mu[2] * mu[2]).clamp_min(1e-30)
    v, ok = _normalise(_matvec(a, tuple(m / mu_norm for m in mu)), 1e-20)
    return torch.stack(v, dim=1), ok & (trace > 0)


def _face_camera(normal: Tensor, ru: Tensor, rv: Tensor) -> Tensor:
    """Flip normals (B, 3, H, W) so that ``n . ray < 0`` (facing the camera along the pixel's own ray)."""
    facing = normal[:, 0] * ru + normal[:, 1] * rv + normal[:, 2]
    return torch.where((facing > 0)[:, None], -normal, normal)


def _valid_depth(depth: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """(depth > min_depth) & (depth < max_depth): false for NaN and infinite values too."""
    return (depth > min_depth) & (depth < max_depth)


def _take(flat: Tensor, index: Tensor) -> Tensor:
    """``flat[index]`` for a 1-D tensor (index_select is several times faster than advanced indexing)."""
    return flat.index_select(0, index.reshape(-1)).view(index.shape)


# ------------------------------------------------------------------------------------ depth-edge gate
def _gate_threshold(z_centre: Tensor, offset_px: Tensor | float, edge_threshold: float, noise_sigma0: float) -> Tensor:
    """Largest |z_nb - z_centre| (metres) that still counts a neighbour ``offset_px`` pixels away (Chebyshev)."""
    return edge_threshold * offset_px * z_centre + 3.0 * math.sqrt(2.0) * noise_sigma0 * z_centre * z_centre


def _gated_sums(z: Tensor, ru: Tensor, rv: Tensor, valid: Tensor, size: int, pixels: Tensor,
                edge_threshold: float, noise_sigma0: float, chunk: int = 4096) -> Tensor:
    """Exact gated window sums (N, 10) for the listed pixels (N, 3 = [b, v, u]), neighbour by neighbour.

    A neighbour counts if its depth is valid and within :func:`_gate_threshold` of the centre's depth."""
    b, h, w = z.shape
    r = size // 2
    zp = F.pad(z, (r, r, r, r))
    vp = F.pad(valid.to(z.dtype), (r, r, r, r))
    rup = F.pad(ru, (r, r, r, r))
    rvp = F.pad(rv, (r, r, r, r))
    hp, wp = h + 2 * r, w + 2 * r
    dy, dx = torch.meshgrid(torch.arange(-r, r + 1, device=z.device), torch.arange(-r, r + 1, device=z.device),
                            indexing="ij")
    offsets = (dy * wp + dx).reshape(-1)
    distance = torch.maximum(dy.abs(), dx.abs()).reshape(-1).to(z.dtype)
    flat = (zp.reshape(-1), vp.reshape(-1), rup.reshape(-1), rvp.reshape(-1))
    out = []
    for start in range(0, pixels.shape[0], chunk):
        px = pixels[start:start + chunk]
        centre = px[:, 0] * hp * wp + (px[:, 1] + r) * wp + (px[:, 2] + r)
        idx = centre[:, None] + offsets[None, :]
        z_nb, v_nb, ru_nb, rv_nb = (_take(t, idx) for t in flat)
        z_c = flat[0][centre][:, None]
        gate = (z_nb - z_c).abs() <= _gate_threshold(z_c, distance[None, :], edge_threshold, noise_sigma0)
        wgt = v_nb * gate.to(z.dtype)
        mom = _moments(z_nb[None], ru_nb[None], rv_nb[None], wgt[None])[0]  # (10, n, k*k)
        out.append(mom.sum(dim=-1).transpose(0, 1))
    return torch.cat(out, dim=0) if out else z.new_zeros((0, 10))


def _needs_gate(z: Tensor, valid: Tensor, size: int, edge_threshold: float, noise_sigma0: float) -> Tensor:
    """(B, H, W) bool: valid pixels whose window holds a valid neighbour that could fail the gate."""
    r = size // 2
    big = torch.finfo(z.dtype).max
    zmax = torch.where(valid, z, torch.full_like(z, -big))[:, None]
    zmin = torch.where(valid, -z, torch.full_like(z, -big))[:, None]
    zmax = F.max_pool2d(F.max_pool2d(zmax, (size, 1), 1, (r, 0)), (1, size), 1, (0, r))[:, 0]
    zmin = -F.max_pool2d(F.max_pool2d(zmin, (size, 1), 1, (r, 0)), (1, size), 1, (0, r))[:, 0]
    tau = _gate_threshold(z, 1.0, edge_threshold, noise_sigma0)
    return valid & ((zmax - z > tau) | (z - zmin > tau))


# --------------------------------------------------------------------- inverse-depth plane regression
def _regression_normals(alpha: Tensor, beta: Tensor, gamma: Tensor, fx: Tensor, fy: Tensor, cx: Tensor, cy: Tensor,
                        u_c: Tensor, v_c: Tensor, dim: int, ok: Tensor) -> Tensor:
    """Unit normals facing the camera of ``1/z = alpha (u - u_c) + beta (v - v_c) + gamma``, stacked on ``dim``,
    (0, 0, 0) where ``ok`` (bool, the shape of ``alpha``) is False.

    On a plane ``n . X = d`` the inverse depth is affine in the pixel coordinates:
    ``1/z = (n_x (u - cx)/fx + n_y (v - cy)/fy + n_z) / d``, so ``n / d = (alpha fx, beta fy,
    gamma + alpha (cx - u_c) + beta (cy - v_c))``; a plane in front of the camera facing it has ``d < 0``.
    """
    vx, vy = alpha * fx, beta * fy
    vz = torch.addcmul(torch.addcmul(gamma, alpha, cx - u_c), beta, cy - v_c)
    norm_sq = torch.addcmul(torch.addcmul(vx * vx, vy, vy), vz, vz)
    # the mask is applied to the finite -1/|v| (never 0 * inf in a gradient)
    neg_inv = torch.where(ok, torch.rsqrt(torch.where(norm_sq > 0, norm_sq, 1.0)), 0.0).neg_()
    return torch.stack([vx, vy, vz], dim=dim) * neg_inv.unsqueeze(dim)


def _neighbourhood_regression(rho: Tensor, z: Tensor, valid: Tensor, size: int, pixels: Tensor,
                              edge_threshold: float | None, noise_sigma0: float, min_points: int,
                              chunk: int = 8192) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Masked (and optionally gated) inverse-depth regression over the window of each listed pixel.

    Args:
        rho, z, valid: (B, H, W) inverse depth (0 where invalid), depth, validity.
        pixels: (N, 3) int64 [b, v, u] of the pixels to fit.
    Returns:
        alpha, beta, gamma (N,) with coordinates relative to the pixel itself, and ok (N,) bool (at least
        ``min_points`` neighbours, not all on one line).
    """
    b, h, w = rho.shape
    r = size // 2
    hp, wp = h + 2 * r, w + 2 * r
    flat_rho = F.pad(rho, (r, r, r, r)).reshape(-1)
    flat_z = F.pad(z, (r, r, r, r)).reshape(-1)
    flat_valid = F.pad(valid.to(rho.dtype), (r, r, r, r)).reshape(-1)
    dy, dx = torch.meshgrid(torch.arange(-r, r + 1, device=rho.device), torch.arange(-r, r + 1, device=rho.device),
                            indexing="ij")
    offsets = (dy * wp + dx).reshape(-1)
    du, dv = dx.reshape(-1).to(rho.dtype), dy.reshape(-1).to(rho.dtype)
    distance = torch.maximum(dy.abs(), dx.abs()).reshape(-1).to(rho.dtype)
    results = []
    for start in range(0, pixels.shape[0], chunk):
        px = pixels[start:start + chunk]
        centre = px[:, 0] * hp * wp + (px[:, 1] + r) * wp + (px[:, 2] + r)
        index = centre[:, None] + offsets[None, :]
        weight = _take(flat_valid, index)
        if edge_threshold is not None:
            z_c = flat_z[centre][:, None]
            tau = _gate_threshold(z_c, distance[None, :], edge_threshold, noise_sigma0)
            gate = (_take(flat_z, index) - z_c).abs() <= tau
            weight = weight * gate.to(rho.dtype)
        wr = weight * _take(flat_rho, index)
        s0, su, sv = weight.sum(1), weight @ du, weight @ dv
        suu, suv, svv = weight @ (du * du), weight @ (du * dv), weight @ (dv * dv)
        sr, sur, svr = wr.sum(1), wr @ du, wr @ dv
        # Normal equations [[s0, su, sv], [su, suu, suv], [sv, suv, svv]] (gamma, alpha, beta) = (sr, sur, svr).
        a = _adjugate((s0, su, sv, suu, suv, svv))
        det = s0 * a[0] + su * a[1] + sv * a[2]
        scale = (s0 * suu * svv).clamp_min(1e-30)
        ok = (s0 >= min_points) & (det > 1e-6 * scale)
        inv_det = 1.0 / torch.where(ok, det, torch.ones_like(det))
        gamma, alpha, beta = (t * inv_det for t in _matvec(a, (sr, sur, svr)))
        results.append((alpha, beta, gamma, ok))
    if not results:
        empty = rho.new_zeros(0)
        return empty, empty, empty, empty.bool()
    return tuple(torch.cat(parts) for parts in zip(*results))


def _offset_sums(x: Tensor, r: int, dim: int, power: int) -> Tensor:
    """``sum_{d=-r..r} d**power * x[i + d]`` along ``dim`` of ``x`` zero-padded by ``r`` on both sides there.

    Direct sums of 2r + 1 shifted slices (no running sums), so float32 keeps full relative precision.
    """
    n = x.shape[dim] - 2 * r
    out = x.narrow(dim, r, n).clone() if power == 0 else None
    for d in range(1, r + 1):
        after, before = x.narrow(dim, r + d, n), x.narrow(dim, r - d, n)
        weight = float(d ** power)
        out = after * weight if out is None else out.add_(after, alpha=weight)  # in place: no temporaries
        out.add_(before, alpha=-weight if power % 2 else weight)
    return out


def _regression_sums(weight: Tensor, rho: Tensor, r: int) -> tuple[Tensor, ...]:
    """The nine window sums of the inverse-depth regression, (B, H, W) each in the dtype of the inputs.

    ``sum w du^i dv^j`` for (i, j) = (0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2) and ``sum rho du^i dv^j``
    for (0, 0), (1, 0), (0, 1), in that order, over the (2r + 1)^2 window around each pixel (zero outside
    the image), du/dv the offsets from the centre. Two kernels compute the same direct sums: shifted
    slices in torch (differentiable, any device) and, on CPU when no gradient is needed, OpenCV's SIMD
    separable correlation (several times faster); ``tests/test_normals.py`` pins them equal.
    """
    if weight.device.type == "cpu" and not (torch.is_grad_enabled() and (weight.requires_grad or rho.requires_grad)):
        return _regression_sums_opencv(weight, rho, r)
    padded = F.pad(torch.stack([weight, rho], dim=1), (r, r, r, r))
    row_box = _offset_sums(padded, r, -1, 0)        # (B, 2, H + 2r, W)
    row_ramp = _offset_sums(padded, r, -1, 1)
    row_ramp2 = _offset_sums(padded[:, :1], r, -1, 2)
    s0, sr = _offset_sums(row_box, r, -2, 0).unbind(1)
    su, sur = _offset_sums(row_ramp, r, -2, 0).unbind(1)
    sv, svr = _offset_sums(row_box, r, -2, 1).unbind(1)
    suu = _offset_sums(row_ramp2, r, -2, 0)[:, 0]
    suv = _offset_sums(row_ramp[:, :1], r, -2, 1)[:, 0]
    svv = _offset_sums(row_box[:, :1], r, -2, 2)[:, 0]
    return s0, su, sv, suu, suv, svv, sr, sur, svr  # not stacked: a copy, and one more in the backward


def _regression_sums_opencv(weight: Tensor, rho: Tensor, r: int) -> tuple[Tensor, ...]:
    """:func:`_regression_sums` by OpenCV's correlation (CPU tensors, no gradient): five row passes (kernels
    1, d, d^2 on the validity, 1, d on rho) shared by the nine column passes."""
    import cv2

    w_np, rho_np = weight.detach().contiguous().numpy(), rho.detach().contiguous().numpy()
    powers = [np.arange(-r, r + 1, dtype=w_np.dtype) ** p for p in range(3)]
    one = np.ones(1, dtype=w_np.dtype)

    def correlate(image: np.ndarray, kernel: np.ndarray, along_rows: bool, dst: np.ndarray | None = None
                  ) -> np.ndarray:
        # dst(v, u) = sum_d kernel[d + r] * src(v, u + d) (along rows) or src(v + d, u), zeros outside.
        # filter2D is direct below 50 taps (OpenCV switches to a DFT for large kernels, not exact);
        # sepFilter2D with a unit kernel in the other direction always is.
        if len(kernel) < 50:
            shaped = kernel[None, :] if along_rows else kernel[:, None]
            return cv2.filter2D(image, -1, shaped, dst=dst, borderType=cv2.BORDER_CONSTANT)
        kx, ky = (kernel, one) if along_rows else (one, kernel)
        return cv2.sepFilter2D(image, -1, kx, ky, dst=dst, borderType=cv2.BORDER_CONSTANT)

    # (source image, row-kernel power) of the row passes, then (row pass, column-kernel power) per output
    row_jobs = [(w_np, 0), (w_np, 1), (w_np, 2), (rho_np, 0), (rho_np, 1)]
    column_jobs = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (4, 0), (3, 1)]
    out = np.empty((len(column_jobs),) + w_np.shape, dtype=w_np.dtype)
    for b in range(w_np.shape[0]):
        rows = [correlate(image[b], powers[p], along_rows=True) for image, p in row_jobs]
        for k, (row, p) in enumerate(column_jobs):
            correlate(rows[row], powers[p], along_rows=False, dst=out[k, b])
    return torch.from_numpy(out).unbind(0)


def _inverse_depth_normals(depth: Tensor, K: Tensor, window: int, min_depth: float, max_depth: float,
                           edge_threshold: float | None, noise_sigma0: float, min_points: int,
                           ) -> tuple[Tensor, Tensor]:
    """Fixed-window normals by least squares on inverse depth (see :func:`normals_from_depth`).

    The masked normal equations of ``1/z = alpha du + beta dv + gamma`` (du, dv: pixel offsets from the
    window's centre) need nine window sums: ``sum w du^i dv^j`` (i + j <= 2) of the validity ``w`` and
    ``sum rho du^i dv^j`` (i + j <= 1) of ``rho = w / z``. All are separable filters with the kernels
    1, d and d^2, computed as direct sums in the dtype of ``depth`` (:func:`_regression_sums`): the
    offsets are relative to each window's centre, so there is no cancellation and float32 is exact for
    the integer validity moments. Pixels whose window needs the depth-edge gate are refitted neighbour by neighbour.
    """
    b, h, w = depth.shape
    if depth.dtype not in (torch.float32, torch.float64):
        depth = depth.float()  # half precision cannot hold the window sums
    dtype = depth.dtype
    valid = _valid_depth(depth, min_depth, max_depth)
    weight = valid.to(dtype)
    rho = torch.where(valid, depth, 1.0).reciprocal() * weight  # 1/z, 0 where invalid (finite gradients)
    r = window // 2
    sums = _regression_sums(weight, rho, r)  # s0, su, sv, suu, suv, svv, sr, sur, svr
    # Normal equations [[s0, su, sv], [su, suu, suv], [sv, suv, svv]] (gamma, alpha, beta) = (sr, sur, svr).
    # A full window has su = sv = suv = 0 and known s0, suu = svv: the system is diagonal. The others
    # (holes, image borders) are solved in full.
    count, second = float(window * window), float(window * r * (r + 1) * (2 * r + 1) / 3)
    full = valid & (sums[0] == count)
    gamma, alpha, beta = sums[6] / count, sums[7] / second, sums[8] / second
    ok = full
    partial = (valid & ~full).reshape(-1).nonzero()[:, 0]
    if partial.numel():
        part = tuple(t.reshape(-1).index_select(0, partial) for t in sums)
        a = _adjugate(part[:6])
        det = part[0] * a[0] + part[1] * a[1] + part[2] * a[2]
        part_ok = (part[0] >= min_points) & (det > 1e-6 * (part[0] * part[3] * part[5]).clamp_min(1e-30))
        inv_det = 1.0 / torch.where(part_ok, det, torch.ones_like(det))
        pg, pa, pb = (t * inv_det for t in _matvec(a, part[6:]))
        for t, p in ((gamma, pg), (alpha, pa), (beta, pb)):  # in place: the quotients are fresh tensors
            t.view(-1).index_put_((partial,), p)
        ok.view(-1).index_put_((partial,), part_ok)
    u = torch.arange(w, dtype=dtype, device=depth.device)
    v = torch.arange(h, dtype=dtype, device=depth.device)[:, None]
    Kd = K.to(dtype)
    fx, fy = Kd[:, 0, 0, None, None], Kd[:, 1, 1, None, None]
    cx, cy = Kd[:, 0, 2, None, None], Kd[:, 1, 2, None, None]
    normals = _regression_normals(alpha, beta, gamma, fx, fy, cx, cy, u, v, dim=1, ok=ok)  # (B, 3, H, W)
    if edge_threshold is not None:
        z = torch.where(valid, depth, 0.0)
        gated = _needs_gate(z, valid, window, edge_threshold, noise_sigma0).nonzero()
        if gated.shape[0]:
            pa, pb, pg, pok = _neighbourhood_regression(rho, z, valid, window, gated, edge_threshold,
                                                        noise_sigma0, min_points)
            bi, vi, ui = gated.unbind(1)
            kp = Kd[bi]
            fitted = _regression_normals(pa, pb, pg, kp[:, 0, 0], kp[:, 1, 1], kp[:, 0, 2], kp[:, 1, 2],
                                         ui.to(dtype), vi.to(dtype), dim=1, ok=pok)
            channel = torch.arange(3, device=depth.device)
            normals = normals.index_put((bi[:, None], channel[None, :], vi[:, None], ui[:, None]), fitted)
            ok = ok.index_put((bi, vi, ui), pok)
    return normals, ok


# ------------------------------------------------------------------------------------------ public API
def normals_from_depth(depth: Tensor, K: Tensor, window: int = 9, *, adaptive: bool = False,
                       min_depth: float = 0.0, max_depth: float = 10.0, edge_threshold: float | None = None,
                       noise_sigma0: float = KINECT_SIGMA0, fit: str = "inverse_depth", min_points: int = 6,
                       windows: Sequence[int] = ADAPTIVE_WINDOWS, residual_factor: float = 2.0,
                       target_deg: float = 0.5) -> tuple[Tensor, Tensor]:
    """Unit surface normals of a depth map by least-squares plane fits over windows.

    Args:
        depth: (B, H, W) or (H, W) floating-point depth in metres (z along the optical axis); values
            outside (``min_depth``, ``max_depth``) or non-finite are invalid and ignored.
        K: (B, 3, 3) or (3, 3) intrinsics in pixels (pixel centres at integer coordinates).
        window: odd window size in pixels of the fixed-window fit (ignored when ``adaptive``).
        adaptive: choose the window per pixel for sensor depth (no gradients; slower): each pixel starts
            at the smallest size in ``windows`` whose predicted normal uncertainty under the noise model
            ``sigma(z) = noise_sigma0 z^2`` reaches ``target_deg`` and steps down to smaller windows while
            the fit residual says the window straddles an edge or crease (residual variance above
            ``residual_factor`` times the expected noise variance) or its plane misses the pixel's own
            point; pixels where no centred window qualifies try windows of 9 and 15 pixels shifted so the
            pixel sits at a corner; the rest use the smallest window with the depth-edge gate.
        edge_threshold: depth-discontinuity gate of the fixed-window fit, as relative depth change per pixel
            of offset: a neighbour ``d`` pixels away (Chebyshev) counts only if
            ``|z_nb - z| <= edge_threshold * d * z + 3 sqrt(2) sigma(z)``. None = no gate (the release's fit,
            fastest; the training loss uses it). The adaptive fallback uses 0.01 when None.
        noise_sigma0: depth noise coefficient (metres per metre squared).
        fit: ``"inverse_depth"`` (default: least squares on ``1/z`` as an affine function of the pixel
            coordinates, maximum likelihood under ``sigma_z ~ z^2`` noise), ``"ray"`` (``n ~ C^-1 mu`` with
            C the centred covariance and mu the mean point: maximum likelihood for noise along the ray),
            ``"pca"`` (total least squares, the smallest-eigenvalue eigenvector of C: it assumes isotropic
            noise and has about twice the error on sensor depth), or ``"release"`` (the release's
            algebraic fit ``n . X = 1`` including its identity substitution where ``det(A^T A) < 1e-5``:
            the values of :func:`normals_unfold_reference` at a fraction of the cost). The adaptive
            estimator fits in camera space: ``"inverse_depth"`` means ``"ray"`` there.
        min_points: fewest valid points a window needs.
        windows: odd window sizes of the adaptive estimator.
        residual_factor: how many times the expected noise variance a window's residual may reach.
        target_deg: adaptive estimator's target normal uncertainty (degrees, one sigma).

    Returns:
        normals: (B, 3, H, W) (or (3, H, W)) unit normals in the camera frame facing the camera
            (``n . X < 0``), dtype of ``depth`` (float32 for float32 input); (0, 0, 0) where undefined.
        valid: (B, H, W) (or (H, W)) bool: the pixel's depth is valid and its fit well defined.

    Differentiable with respect to ``depth`` where valid (fixed window). Works on CPU and CUDA. The
    inverse-depth fit computes in the dtype of ``depth``; the camera-space fits accumulate in float64.
    """
    depth, K, batched = _check_inputs(depth, K, window)
    if fit not in _FIT_MODES:
        raise InputError(f"fit: expected one of {_FIT_MODES}, got {fit!r}")
    if adaptive:
        sizes = sorted(set(int(s) for s in windows))
        if not sizes or any(s < 3 or s % 2 == 0 for s in sizes):
            raise InputError(f"windows: expected odd sizes >= 3, got {list(windows)}")
        if fit == "release":
            raise InputError("fit: the adaptive estimator supports 'inverse_depth', 'ray' and 'pca', got 'release'")
        fit = "ray" if fit == "inverse_depth" else fit  # the adaptive windows are fitted in camera space
        with torch.no_grad():
            normals, valid = _adaptive_normals(depth, K, sizes, min_depth, max_depth, noise_sigma0, min_points,
                                               residual_factor, 0.01 if edge_threshold is None else edge_threshold,
                                               fit, target_deg)
    elif fit == "inverse_depth":
        normals, valid = _inverse_depth_normals(depth, K, window, min_depth, max_depth, edge_threshold, noise_sigma0,
                                                min_points)
    else:
        normals, valid = _fixed_normals(depth, K, window, min_depth, max_depth, edge_threshold, noise_sigma0,
                                        fit, min_points)
    normals = normals.to(depth.dtype)
    if not batched:
        return normals[0], valid[0]
    return normals, valid


def _fixed_normals(depth: Tensor, K: Tensor, window: int, min_depth: float, max_depth: float,
                   edge_threshold: float | None, noise_sigma0: float, fit: str, min_points: int,
                   ) -> tuple[Tensor, Tensor]:
    b, h, w = depth.shape
    z = depth.to(torch.float64)
    valid_depth = _valid_depth(z, min_depth, max_depth)
    z = torch.where(valid_depth, z, torch.zeros_like(z))
    ru, rv = _rays(K, h, w, torch.float64, z.device)
    pad = window // 2
    integral = _integral(_moments(z, ru, rv, valid_depth.to(z.dtype)), pad)
    sums = _box(integral, pad, h, w, window)
    if edge_threshold is not None:
        gated = _needs_gate(z, valid_depth, window, edge_threshold, noise_sigma0)
        pixels = gated.nonzero()
        if pixels.shape[0]:
            new = _gated_sums(z, ru, rv, valid_depth, window, pixels, edge_threshold, noise_sigma0)
            sums = sums.permute(0, 2, 3, 1).index_put((pixels[:, 0], pixels[:, 1], pixels[:, 2]), new)
            sums = sums.permute(0, 3, 1, 2)
    count, mean, cov, enough = _covariance(sums, min_points)
    normal, ok = _solve(fit, count, mean, cov)
    valid = valid_depth & enough & ok
    normal = _face_camera(normal, ru, rv)
    normal = torch.where(valid[:, None], normal, torch.zeros_like(normal))
    return normal, valid


def _solve(fit: str, count: Tensor, mean: Tensor, cov: tuple[Tensor, ...]) -> tuple[Tensor, Tensor]:
    """Unit normal (B, 3, H, W) (orientation arbitrary) and well-defined mask for one fit mode."""
    if fit == "release":
        direction = _release_direction(count, mean, cov)
        v, ok = _normalise(tuple(direction.unbind(1)), 1e-300)
        return torch.stack(v, dim=1), ok
    if fit == "pca":
        return _smallest_eigvec(cov)
    return _ray_direction(mean, cov)


def _window_statistics(sums: Tensor, fit: str, min_points: int, point: Tensor, ray: Tensor, noise_sigma0: float,
                       residual_factor: float) -> tuple[Tensor, Tensor, Tensor]:
    """Normal (N, 3), admissibility (N,) and predicted angular variance (N,) (rad^2) of windows' sums (N, 10).

    A window is admissible when its fit is defined, its residual variance along the normal is consistent
    with the noise model (it does not straddle an edge or crease) and its plane passes within 3 sigma of
    the pixel's own ``point`` (N, 3). ``ray`` (N, 3) is the pixel's unit viewing ray.
    """
    count, mean, cov, enough = _covariance(sums, min_points)
    normal, ok = _solve(fit, count, mean, cov)
    n0, n1, n2 = normal[:, 0], normal[:, 1], normal[:, 2]
    lam_min = (cov[0] * n0 * n0 + cov[3] * n1 * n1 + cov[5] * n2 * n2
               + 2 * (cov[1] * n0 * n1 + cov[2] * n0 * n2 + cov[4] * n1 * n2)).clamp_min(0)
    trace = cov[0] + cov[3] + cov[5]
    a = _adjugate(cov)
    # The two in-plane eigenvalues from their sum and product.
    s_in = (trace - lam_min).clamp_min(0)
    p_in = (a[0] + a[3] + a[5] - lam_min * s_in).clamp_min(0)
    lam_mid = 0.5 * (s_in - torch.sqrt((s_in * s_in - 4 * p_in).clamp_min(0)))
    lam_max = s_in - lam_mid
    # Noise along the normal: axial depth noise (along the ray) projected on the normal.
    cos_ray = (normal * ray).sum(dim=1).abs()
    sigma_n = noise_sigma0 * mean[:, 2] ** 2 * cos_ray
    noise_var = sigma_n * sigma_n + _QUANTISATION_VAR
    safe_count = count.clamp_min(1)
    planar = lam_min <= noise_var * (residual_factor + 3 * torch.sqrt(2 / safe_count))
    sigma_centre = noise_sigma0 * point[:, 2] ** 2 * cos_ray
    offset_sq = ((point - mean) * normal).sum(dim=1) ** 2
    through_centre = offset_sq <= 9 * (sigma_centre * sigma_centre + noise_var)
    variance = noise_var / safe_count * (1 / lam_mid.clamp_min(1e-30) + 1 / lam_max.clamp_min(1e-30))
    return normal, enough & ok & planar & through_centre, variance


def _adaptive_normals(depth: Tensor, K: Tensor, sizes: list[int], min_depth: float, max_depth: float,
                      noise_sigma0: float, min_points: int, residual_factor: float, edge_threshold: float,
                      fit: str, target_deg: float) -> tuple[Tensor, Tensor]:
    """Per-pixel window choice (see :func:`normals_from_depth`), evaluated on lists of undecided pixels.

    1. Each pixel starts at the smallest size whose predicted normal uncertainty on a fronto-parallel,
       fully valid window reaches ``target_deg`` (from ``sigma(z)``, the focal length and the size) and
       steps down through smaller sizes until a centred window is admissible.
    2. Pixels with no admissible centred window (next to edges and creases) try windows shifted
       diagonally so that the pixel sits at their corner, largest size first, taking the admissible one
       of lowest predicted variance.
    3. The rest (curved or tiny structures) use the smallest window with the depth-edge gate.
    """
    b, h, w = depth.shape
    z = depth.to(torch.float64)
    valid_depth = _valid_depth(z, min_depth, max_depth)
    z = torch.where(valid_depth, z, torch.zeros_like(z))
    ru, rv = _rays(K, h, w, torch.float64, z.device)
    shifted = [s for s in _SHIFTED_WINDOWS if s in sizes]
    pad = max([sizes[-1] // 2] + [2 * (s // 2) for s in shifted])
    integral = _integral(_moments(z, ru, rv, valid_depth.to(z.dtype)), pad)
    row = integral.shape[-1]
    plane_size = integral.shape[-2] * row
    table = integral.permute(0, 2, 3, 1).reshape(-1, 10)

    pixels = valid_depth.nonzero()  # (N, 3) [b, v, u]
    num = pixels.shape[0]
    flat = (pixels[:, 0] * h + pixels[:, 1]) * w + pixels[:, 2]
    base = pixels[:, 0] * plane_size + (pixels[:, 1] + pad) * row + (pixels[:, 2] + pad)
    zp = z.reshape(-1)[flat]
    rup, rvp = ru.reshape(-1)[flat], rv.reshape(-1)[flat]
    point = torch.stack([zp * rup, zp * rvp, zp], dim=1)
    ray = torch.stack([rup, rvp, torch.ones_like(rup)], dim=1)
    ray = ray / ray.norm(dim=1, keepdim=True)

    grid = table.view(b, -1, row, 10)  # the integral image, channels last

    def window_sums(index: Tensor, size: int, oy: int, ox: int) -> Tensor:
        r = size // 2
        if index.numel() > num // 4:  # most pixels: one dense box over the image, then one gather
            y0, x0 = pad + oy - r, pad + ox - r
            y1, x1 = y0 + size, x0 + size
            box = (grid[:, y1:y1 + h, x1:x1 + w] - grid[:, y0:y0 + h, x1:x1 + w]
                   - grid[:, y1:y1 + h, x0:x0 + w] + grid[:, y0:y0 + h, x0:x0 + w])
            return box.reshape(-1, 10).index_select(0, flat[index])
        corner = base[index] + (oy - r) * row + (ox - r)
        return (table.index_select(0, corner + size * row + size) - table.index_select(0, corner + size)
                - table.index_select(0, corner + size * row) + table.index_select(0, corner))

    out = torch.zeros((num, 3), dtype=torch.float64, device=z.device)
    decided = torch.zeros(num, dtype=torch.bool, device=z.device)
    # 1. centred windows, from the predicted size down.
    fx = K[pixels[:, 0], 0, 0].to(torch.float64)
    sigma = torch.sqrt((noise_sigma0 * zp * zp) ** 2 + _QUANTISATION_VAR)
    needed = torch.sqrt(sigma / zp.clamp_min(1e-6) * fx * math.sqrt(24.0) / math.radians(target_deg))
    size_t = torch.tensor(sizes, dtype=torch.float64, device=z.device)
    level = torch.searchsorted(size_t, needed).clamp_max(len(sizes) - 1)
    for i in range(len(sizes) - 1, -1, -1):
        index = ((level >= i) & ~decided).nonzero()[:, 0]
        if index.numel() == 0:
            continue
        normal, admissible, _ = _window_statistics(window_sums(index, sizes[i], 0, 0), fit, min_points,
                                                   point.index_select(0, index), ray.index_select(0, index),
                                                   noise_sigma0, residual_factor)
        take = index[admissible]
        out[take] = normal[admissible]
        decided[take] = True
    # 2. shifted windows for the pixels next to edges and creases.
    for size in sorted(shifted, reverse=True):
        index = (~decided).nonzero()[:, 0]
        if index.numel() == 0:
            break
        r = size // 2
        centre_point, centre_ray = point.index_select(0, index), ray.index_select(0, index)
        best = torch.full((index.numel(),), math.inf, dtype=torch.float64, device=z.device)
        best_normal = torch.zeros((index.numel(), 3), dtype=torch.float64, device=z.device)
        for oy, ox in ((-r, -r), (-r, r), (r, -r), (r, r)):
            normal, admissible, variance = _window_statistics(window_sums(index, size, oy, ox), fit, min_points,
                                                              centre_point, centre_ray, noise_sigma0, residual_factor)
            better = admissible & (variance < best)
            best = torch.where(better, variance, best)
            best_normal = torch.where(better[:, None], normal, best_normal)
        found = torch.isfinite(best)
        out[index[found]] = best_normal[found]
        decided[index[found]] = True
    # 3. the smallest window with the depth-edge gate.
    index = (~decided).nonzero()[:, 0]
    if index.numel():
        sums = _gated_sums(z, ru, rv, valid_depth, sizes[0], pixels[index], edge_threshold, noise_sigma0)
        count, mean, cov, enough = _covariance(sums, min_points)
        normal, ok = _solve(fit, count, mean, cov)
        good = enough & ok
        out[index[good]] = normal[good]
        decided[index[good]] = True
    normals = torch.zeros((b * h * w, 3), dtype=torch.float64, device=z.device)
    normals[flat[decided]] = out[decided]
    normals = normals.view(b, h, w, 3).permute(0, 3, 1, 2)
    valid = torch.zeros(b * h * w, dtype=torch.bool, device=z.device)
    valid[flat[decided]] = True
    valid = valid.view(b, h, w)
    normals = _face_camera(normals, ru, rv)
    return torch.where(valid[:, None], normals, torch.zeros_like(normals)), valid


def estimate_normals(depth: np.ndarray, K: np.ndarray, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """numpy convenience for the data pipeline: :func:`normals_from_depth` without gradients.

    Args:
        depth: (H, W) float depth in metres, 0 = invalid.
        K: (3, 3) intrinsics in pixels.
        kwargs: as :func:`normals_from_depth` (e.g. ``window=9`` or ``adaptive=True``).
    Returns:
        normals (H, W, 3) float32 unit, camera frame, facing the camera, 0 where undefined; valid (H, W) bool.
    """
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise InputError(f"depth: expected an (H, W) numpy array, got {getattr(depth, 'shape', type(depth).__name__)}")
    if depth.dtype.kind != "f":
        raise InputError(f"depth: expected a floating-point array in metres, got dtype {depth.dtype}")
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise InputError(f"K: expected shape (3, 3), got {K.shape}")
    with torch.no_grad():
        normals, valid = normals_from_depth(torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
                                            torch.from_numpy(K.astype(np.float64)), **kwargs)
    return normals.permute(1, 2, 0).contiguous().numpy().astype(np.float32), valid.numpy()


def normals_unfold_reference(depth: Tensor, K: Tensor, window: int = 9) -> Tensor:
    """The release's unfold formulation, kept as the benchmark baseline and for equality tests.

    For every pixel the k x k neighbours are unfolded into A (k*k, 3) of back-projected points (rows of
    neighbours with depth outside (0, 10) m zeroed), ``n = (A^T A)^-1 A^T 1`` with the identity substituted
    for ``(A^T A)^-1`` where ``det(A^T A) < 1e-5``, then normalised. The release's ``n`` points away from
    the camera (``n . X = 1 > 0``); it is negated here to follow this project's convention (facing the
    camera), and is computed at every pixel, valid or not, as the release does.

    Args:
        depth: (B, H, W) float metres; K: (B, 3, 3) or (3, 3).
    Returns:
        (B, 3, H, W) float32 unit normals facing the camera (zero where every neighbour is invalid).
    """
    depth, K, _ = _check_inputs(depth, K, window)
    b, h, w = depth.shape
    z = depth.to(torch.float32)
    ru, rv = _rays(K, h, w, torch.float32, z.device)
    valid = ((z > 0) & (z < 10)).to(torch.float32)
    points = torch.stack([ru * z, rv * z, z], dim=1) * valid[:, None]
    pad = window // 2
    cols = F.unfold(points, window, padding=pad)  # (B, 3*k*k, H*W)
    a = cols.view(b, 3, window * window, h * w).permute(0, 3, 2, 1)  # (B, HW, kk, 3)
    ata = a.transpose(-1, -2) @ a
    atb = a.sum(dim=-2, keepdim=True).transpose(-1, -2)  # A^T 1 over the (zeroed) rows
    det = torch.linalg.det(ata)
    eye = torch.eye(3, dtype=ata.dtype, device=ata.device).expand_as(ata)
    ata_safe = torch.where((det < 1e-5)[..., None, None], eye, ata)
    n = torch.linalg.solve(ata_safe, atb)[..., 0]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return -n.permute(0, 2, 1).reshape(b, 3, h, w)
