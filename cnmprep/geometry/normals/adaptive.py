"""The adaptive-window normals of sensor depth (the ground truth of ``build-cnm``), in inverse depth.

Every window is the same regression as the fixed-window default: ``1/z = gamma + alpha du + beta dv`` over
the valid pixels, du and dv the offsets from the window's centre, the maximum-likelihood plane under the
noise model of :mod:`cnmprep.geometry.noise` (the noise of ``1/z`` is the constant ``sigma0`` plus the
quantisation). A window is admissible when its fit is defined, its residual variance is at most
``residual_factor`` (plus a 3-sigma allowance for the sample size) times the noise variance of ``1/z``
(it does not straddle an edge or crease), and its plane passes within 3 sigma of the pixel's own ``1/z``.

How the work stays small (measured in ``benchmarks/bench_normals.py``):

* Windows whose size is an odd multiple of 3 (9, 15, 21, 27, 45) are centred on the centres of the 3x3
  pixel cells: one fit per cell and size (1/9 of the pixels), from an integral image sampled at the cell
  corners; a pixel at most one pixel away from its cell's centre is then tested against that plane at its
  own position. Other sizes (5) are fitted per pixel, for the pixels that reach them only.
* The ten window sums (count, the validity moments of du and dv to second order, and ``1/z``, ``du/z``,
  ``dv/z``, ``1/z^2``) come from one float64 integral image per channel (OpenCV on CPU, cumulative sums on
  CUDA) with coordinates centred in the image; the moments relative to each window's centre are formed in
  float64, where they are exact, and so is the residual ``sum rho^2 - theta . X^T rho``
  (:mod:`cnmprep.geometry.normals.window_fits`).
* The per-pixel bookkeeping (which pixel still looks for a window, which plane it took) runs in float32 in
  cell-major layout (the 9 pixels of every cell on 9 planes, so that a cell's fit broadcasts over them with
  contiguous loops), the shifted windows reuse the cell fits of sizes 9 and 15, and only the few pixels left
  (curved or tiny structures) get the neighbour-by-neighbour gated fit of the smallest window.

The same code runs on CPU and CUDA tensors. On CPU the element-wise work runs on numpy views of the same
memory (OpenCV for the integral images): torch's CPU kernels for these small float64 vectors, masks and
broadcasts are several times slower. Code written with operators only runs on either
(:func:`~cnmprep.geometry.normals.window_fits._array`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from cnmprep.geometry.noise import QUANTISATION_VAR
from cnmprep.geometry.normals.config import NormalConfig
from cnmprep.geometry.normals.inverse_depth import _neighbourhood_regression, _regression_normals
from cnmprep.geometry.normals.primitives import _valid_depth
from cnmprep.geometry.normals.window_fits import (
    _any,
    _arange,
    _array,
    _CellWindows,
    _fit,
    _fit_cells,
    _flat_nonzero,
    _float32,
    _inverse_depth,
    _levels,
    _mostly_partial,
    _tensor,
    _tile,
    _where,
    _Windows,
)

SHIFTED_WINDOWS = (9, 15)
"""Sizes also tried shifted off-centre (for pixels next to edges and creases)."""
GRID_STRIDE = 3
"""Cell size (pixels): a pixel's window is centred on its cell's centre, at most one pixel away."""
GRID_MIN_SIZE = 9
"""Windows of at least this size that are odd multiples of :data:`GRID_STRIDE` are centred on cells."""
_CORNERS_Y, _CORNERS_X = (-1, -1, 1, 1), (-1, 1, -1, 1)


def adaptive_normals(depth: Tensor, K: Tensor, config: NormalConfig) -> tuple[Tensor, Tensor]:
    """Adaptive-window normals (see the module docstring and :class:`NormalConfig`), frame by frame.

    Args:
        depth: (B, H, W) float depth in metres (invalid outside (min_depth, max_depth) or non-finite).
        K: (B, 3, 3) intrinsics in pixels, same device.
        config: the settings (``config.adaptive`` is not consulted).
    Returns:
        (B, 3, H, W) float32 unit normals in the camera frame facing the camera, 0 where undefined, and
        (B, H, W) bool: the pixel's depth is valid and a window's fit was taken.
    """
    edge = 0.01 if config.edge_threshold is None else config.edge_threshold
    outs = [_adaptive_frame(depth[i], K[i], list(config.windows), config.min_depth, config.max_depth,
                            config.noise_sigma0, config.min_points, config.residual_factor, edge, config.target_deg)
            for i in range(depth.shape[0])]
    if len(outs) == 1:
        return outs[0][0][None], outs[0][1][None]
    return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])


PENDING_CELLS_FULL = 0.85
"""Above this share of cells with a pending pixel, a size is fitted on every cell (no gather and scatter)."""


def _fit_pending_cells(sums: Tensor, pending: Any, cell_u: Tensor, cell_v: Tensor, size: int, min_points: int,
                       noise_sigma0: float, residual_factor: float
                       ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, tuple[Tensor, Tensor]]:
    """:func:`_fit_cells` of the cells with a pending pixel (``pending`` (N,) bool), the others inadmissible
    (0, not admitted): the same values as fitting every cell, on the cells that use them."""
    index = _flat_nonzero(_tensor(pending))
    if index.numel() >= PENDING_CELLS_FULL * sums.shape[1]:
        return _fit_cells(sums, cell_u, cell_v, size, min_points, noise_sigma0, residual_factor)
    general = _mostly_partial(_array(sums[0]), size)  # decided on every cell, as the full fit would
    part = _fit_cells(sums[:, index], cell_u[index], cell_v[index], size, min_points, noise_sigma0, residual_factor,
                      general=general)
    out = []
    for values in (*part[:5], *part[5]):
        full = values.new_zeros(sums.shape[1])
        full[index] = values
        out.append(full)
    return out[0], out[1], out[2], out[3], out[4], (out[5], out[6])


def _adaptive_frame(depth: Tensor, K: Tensor, sizes: list[int], min_depth: float, max_depth: float,
                    noise_sigma0: float, min_points: int, residual_factor: float, edge_threshold: float,
                    target_deg: float) -> tuple[Tensor, Tensor]:
    h0, w0 = depth.shape
    dev = depth.device
    f64, f32 = torch.float64, torch.float32
    st = GRID_STRIDE
    # padded with invalid depth to a multiple of the cell size
    depth = F.pad(depth.to(f32), (0, -w0 % st, 0, -h0 % st))
    h, w = depth.shape
    hg, wg = h // st, w // st
    valid = _valid_depth(depth, min_depth, max_depth)
    rho = _inverse_depth(depth, valid)
    u = torch.arange(w, dtype=f32, device=dev) - (w - 1) / 2  # centred coordinates: smaller sums
    v = torch.arange(h, dtype=f32, device=dev)[:, None] - (h - 1) / 2
    channels = torch.empty((10, h, w), dtype=f32, device=dev)
    ch = channels.unbind(0)
    ch[0].copy_(valid)
    ch[1].copy_(rho)
    torch.mul(rho, u, out=ch[2])
    torch.mul(rho, v, out=ch[3])
    torch.mul(rho, rho, out=ch[4])
    torch.mul(ch[0], u, out=ch[5])
    torch.mul(ch[0], v, out=ch[6])
    torch.mul(ch[5], u, out=ch[7])
    torch.mul(ch[5], v, out=ch[8])
    torch.mul(ch[6], v, out=ch[9])
    on_cells = [s for s in sizes if s >= GRID_MIN_SIZE and s % (2 * st) == st]
    shifted = [s for s in SHIFTED_WINDOWS if s in on_cells]
    listed = [s for s in sizes if s not in on_cells]
    pad_cells = max([s // st // 2 for s in on_cells], default=0)
    windows = _Windows(channels, max([s // 2 + 1 for s in listed] + [st * pad_cells]))
    cells = _CellWindows(windows, st, pad_cells, h, w)
    u64, v64 = u.to(f64), v.to(f64)
    cell_u = u64[st // 2::st].repeat(hg)  # centred coordinates of the cell centres, flattened
    cell_v = v64[st // 2::st, 0].repeat_interleave(wg)
    Kd = K.to(f64)
    fx, fy, cx, cy = (float(x) for x in (Kd[0, 0], Kd[1, 1], Kd[0, 2], Kd[1, 2]))

    # The per-pixel state lives in cell-major layout: (stride^2, Hc, Wc), plane q holding the pixels at
    # offset (q // stride, q % stride) in their cells, so that a cell's value broadcasts over the planes
    # with contiguous inner loops (torch's and numpy's kernels for (Hc, stride, Wc, stride) views are slow).
    ncell = hg * wg

    def to_cells(t: Tensor) -> Tensor:
        return t.view(hg, st, wg, st).permute(1, 3, 0, 2).reshape(st * st, hg, wg)

    def from_cells(t: Tensor) -> Tensor:
        return t.view(st, st, hg, wg).permute(2, 0, 3, 1).reshape(h, w)

    def pixel_of(index: Tensor) -> tuple[Tensor, Tensor]:  # cell-major flat index -> (row, column)
        q, c = index // ncell, index % ncell
        return (c // wg) * st + q // st, (c % wg) * st + q % st

    rho_c, pending = to_cells(rho), to_cells(valid)
    rho_sq = _array(rho_c) ** 2
    var9_c = _tensor(rho_sq * rho_sq * np.float32(9 * QUANTISATION_VAR) + np.float32(9 * noise_sigma0 ** 2))
    # predicted size for target_deg: size^2 = sigma(z) / z * fx sqrt(24) / target (fronto-parallel, full window),
    # compared in squares: (sigma(z) / z)^2 = sigma0^2 / rho^2 + q rho^2
    spread_sq = np.float32(noise_sigma0 ** 2) / rho_sq.clip(min=1e-12) + np.float32(QUANTISATION_VAR) * rho_sq
    bounds = [s * s / (fx * math.sqrt(24.0) / math.radians(target_deg)) for s in sizes[:-1]]
    level_c = _array(_levels(_tensor(spread_sq), [b * b for b in bounds]))
    # the plane each pixel takes, as 1/z = gamma + alpha (u' - u) + beta (v' - v) around the pixel (u, v)
    gamma = torch.zeros((st * st, hg, wg), dtype=f32, device=dev)
    alpha, beta = torch.zeros_like(gamma), torch.zeros_like(gamma)
    offsets = torch.arange(st * st, device=dev)
    off_u = _array((offsets % st - st // 2).to(f32).view(-1, 1, 1))  # a pixel minus its cell's centre
    off_v = _array((offsets // st - st // 2).to(f32).view(-1, 1, 1))
    rho_a, var9_a = _array(rho_c), _array(var9_c)
    gamma_a, alpha_a, beta_a = _array(gamma), _array(alpha), _array(beta)
    corners_y, corners_x = (_array(torch.tensor(c, device=dev)) for c in (_CORNERS_Y, _CORNERS_X))
    pending_a = _array(pending)
    kept: dict[int, tuple[Any, ...]] = {}  # cell fits (g, a, b, adm, var, iuu, ivv) of the sizes also tried shifted
    # 1. centred windows, from the predicted size down
    for i in range(len(sizes) - 1, -1, -1):
        size = sizes[i]
        cand = pending if i == 0 else _tensor(level_c >= i).logical_and_(pending)
        if size in on_cells:
            if not _any(cand) and size not in shifted:
                continue
            sums = cells.grid(size).reshape(10, -1)
            if size in shifted:  # every cell's fit is kept for the shifted windows
                fitted = _fit_cells(sums, cell_u, cell_v, size, min_points, noise_sigma0, residual_factor)
            else:
                fitted = _fit_pending_cells(sums, _array(cand).any(0).reshape(-1), cell_u, cell_v, size, min_points,
                                            noise_sigma0, residual_factor)
            if size in shifted:
                kept[size] = tuple(_array(t) for t in (*fitted[:5], *fitted[5]))
            if not _any(cand):
                continue
            g, a, b, var9_w, adm = (_array(t.view(hg, wg)) for t in
                                    (fitted[0].to(f32), fitted[1].to(f32), fitted[2].to(f32),
                                     (9 * fitted[4]).to(f32), fitted[3]))
            # the cell's plane at each of its pixels, tested against the pixel's own 1/z (numpy arrays on
            # CPU, where torch's broadcasting kernels are several times slower, tensors on CUDA)
            plane = b * off_v + a * off_u + g
            take = ((rho_a - plane) ** 2 <= var9_w + var9_a) & adm & _array(cand)
            # a pixel takes a plane once, while pending, and its entries are 0 until then: adding the masked
            # (finite) values is exact, and an order of magnitude faster than masked copies
            for target, vals in ((gamma_a, plane), (alpha_a, a), (beta_a, b)):
                target += take * vals
            pending_a &= ~take
            continue
        index = _flat_nonzero(cand)
        if index.numel() == 0:
            continue
        pv, pu = pixel_of(index)
        fitted = _fit(windows.at(pv, pu, size), u64[pu], v64[pv, 0], min_points, noise_sigma0, residual_factor)
        g, a, b, adm, var_w = (_array(t) for t in fitted[:5])
        index = _array(index)
        adm &= (rho_a.reshape(-1)[index] - g) ** 2 <= var9_a.reshape(-1)[index] + 9 * var_w
        sel = index[adm]
        for target, vals in ((gamma_a, g), (alpha_a, a), (beta_a, b)):
            target.reshape(-1)[sel] = _float32(vals[adm])
        pending_a.reshape(-1)[sel] = False
    # 2. windows shifted so that the pixel sits near a corner (the cell window centred within a pixel of
    # the pixel plus (+-(r - 1), +-(r - 1))), for pixels next to edges and creases
    for size in sorted(kept, reverse=True):
        # numpy arrays on CPU (these few thousand entries are dominated by torch's per-call cost), tensors on CUDA
        p_idx = _array(_flat_nonzero(pending))
        n = len(p_idx)
        if n == 0:
            break
        g_c, a_c, b_c, adm_c, var_c, iuu_c, ivv_c = kept[size]
        ppv, ppu = pixel_of(p_idx)
        r = size // 2
        k = len(_CORNERS_Y)
        sy, sx = corners_y[:, None], corners_x[:, None]  # (k, 1): the four corners, then the pixels
        # the nearest cell centre (3 j + 1) at or beyond p + r (sign +1) or at or before p - r (sign -1): the
        # window then lies wholly on that side of the pixel, which is at its corner or up to 2 pixels off it
        row = ((ppv[None, :] + sy * r - (st // 2) + (sy > 0) * (st - 1)) // st).reshape(-1)
        col = ((ppu[None, :] + sx * r - (st // 2) + (sx > 0) * (st - 1)) // st).reshape(-1)
        inside = (row >= 0) & (row < h // st) & (col >= 0) & (col < wg)
        qc = row.clip(0, h // st - 1) * wg + col.clip(0, wg - 1)
        g, a, b, var_w = g_c[qc], a_c[qc], b_c[qc], var_c[qc]
        wv, wu = (qc // wg) * st + st // 2, (qc % wg) * st + st // 2  # the window's centre
        pu, pv = _tile(ppu, k), _tile(ppv, k)
        at_pixel = g + a * (pu - wu) + b * (pv - wv)  # the window's plane at the pixel
        miss4 = _tile(rho_a.reshape(-1)[p_idx], k) - at_pixel
        adm = adm_c[qc] & inside & (miss4 * miss4 <= _tile(var9_a.reshape(-1)[p_idx], k) + 9 * var_w)
        vx, vy = a * fx, b * fy
        vz = g + a * (cx - wu) + b * (cy - wv)
        variance = var_w * (iuu_c[qc] * fx * fx + ivv_c[qc] * fy * fy)
        variance = variance / (vx * vx + vy * vy + vz * vz).clip(min=1e-30)
        variance = _where(adm, variance, math.inf).reshape(k, n)
        which = variance.argmin(0)
        pick = which * n + _arange(which, n)
        found = variance.reshape(-1)[pick] < math.inf
        pick, sel = pick[found], p_idx[found]
        for target, vals in ((gamma_a, at_pixel), (alpha_a, a), (beta_a, b)):
            target.reshape(-1)[sel] = _float32(vals[pick])
        pending_a.reshape(-1)[sel] = False
    # 3. the rest (curved or tiny structures): the smallest window with the depth-edge gate
    p_idx = _flat_nonzero(pending)
    if p_idx.numel():
        prow, pcol = pixel_of(p_idx)
        px = torch.stack([torch.zeros_like(p_idx), prow, pcol], dim=1)
        # the depth as given: an invalid neighbour's weight is 0 whatever its depth (the gate only thins the valid)
        pa, pb, pg, pok = _neighbourhood_regression(rho[None], depth[None], valid[None], sizes[0], px, edge_threshold,
                                                    noise_sigma0, min_points)
        good = pok & (pg > 0)
        sel = p_idx[good]
        for target, vals in ((gamma, pg), (alpha, pa), (beta, pb)):
            target.view(-1).index_copy_(0, sel, vals[good].to(f32))
        pending.view(-1).index_fill_(0, sel, False)
    gamma, alpha, beta, pending = (from_cells(t) for t in (gamma, alpha, beta, pending))
    ok = valid.logical_and_(pending.logical_not_())
    pixel_u = torch.arange(w, dtype=f32, device=dev)[None, :]
    pixel_v = torch.arange(h, dtype=f32, device=dev)[:, None]
    normals = _regression_normals(alpha, beta, gamma, fx, fy, cx, cy, pixel_u, pixel_v, dim=0, ok=ok)
    return normals[:, :h0, :w0], ok[:h0, :w0]
