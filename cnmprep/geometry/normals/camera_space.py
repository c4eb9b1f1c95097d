"""Camera-space plane fits of fixed windows: integral images of the 10 point moments (float64), the
centred covariance, and three solvers: ``release`` (the release's ``n . X = 1`` least squares), ``ray``
(``n ~ C^-1 mu``, maximum likelihood for noise along the ray) and ``pca`` (total least squares)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from cnmprep.geometry.normals.gate import _gate_threshold, _needs_gate
from cnmprep.geometry.normals.primitives import _adjugate, _face_camera, _matvec, _normalise, _rays, _take, _valid_depth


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


