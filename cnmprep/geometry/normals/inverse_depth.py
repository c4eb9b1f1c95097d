"""Plane fits as linear regressions of inverse depth on pixel offsets (the maximum-likelihood fit under
``sigma_z = sigma0 z^2``), fixed windows: separable window sums (OpenCV on CPU without gradients, shifted
torch slices otherwise) and the gated neighbour-by-neighbour refit near depth edges."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from cnmprep.geometry.normals.gate import _gate_threshold, _needs_gate
from cnmprep.geometry.normals.primitives import _adjugate, _matvec, _take, _valid_depth


def _regression_normals(alpha: Tensor, beta: Tensor, gamma: Tensor, fx: Tensor | float, fy: Tensor | float,
                        cx: Tensor | float, cy: Tensor | float,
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
    # the mask is applied to the finite -1/|v| (never 0 * inf in a gradient). Kept in this form: the training
    # loss differentiates it, and another order of the same products changes its gradients in the last bit
    # (enough to move a short training run, such as the demo's, to another result).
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
    alphas, betas, gammas, oks = zip(*results)
    return torch.cat(alphas), torch.cat(betas), torch.cat(gammas), torch.cat(oks)


def _offset_sums(x: Tensor, r: int, dim: int, power: int) -> Tensor:
    """``sum_{d=-r..r} d**power * x[i + d]`` along ``dim`` of ``x`` zero-padded by ``r`` on both sides there.

    Direct sums of 2r + 1 shifted slices (no running sums), so float32 keeps full relative precision.
    """
    n = x.shape[dim] - 2 * r
    out: Tensor | None = x.narrow(dim, r, n).clone() if power == 0 else None
    for d in range(1, r + 1):
        after, before = x.narrow(dim, r + d, n), x.narrow(dim, r - d, n)
        weight = float(d ** power)
        out = after * weight if out is None else out.add_(after, alpha=weight)  # in place: no temporaries
        out.add_(before, alpha=-weight if power % 2 else weight)
    if out is None:  # r == 0 and an odd power: the sum of nothing
        return torch.zeros_like(x.narrow(dim, r, n))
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


