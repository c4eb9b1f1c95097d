"""Window sums and plane fits of the adaptive normals (:mod:`cnmprep.geometry.normals.adaptive`), on CPU
or CUDA tensors.

* The ten window sums (count, the validity moments of du and dv to second order, and ``1/z``, ``du/z``,
  ``dv/z``, ``1/z^2``) come from one float64 integral image per channel (OpenCV on CPU, cumulative sums on
  CUDA) with coordinates centred in the image: :class:`_Windows` for windows centred on any pixel,
  :class:`_CellWindows` for windows of an odd multiple of the cell size centred on cell centres.
* :func:`_fit` is the inverse-depth regression of a window from those sums, its moments relative to the
  window's centre formed in float64 (where they are exact); :func:`_fit_cells` solves full windows in closed
  form.
* On CPU the element-wise work runs on numpy views of the same memory (:func:`_array`): torch's CPU kernels
  for these small float64 vectors, masks and broadcasts are several times slower. Code written with
  operators only runs on either.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from cnmprep.geometry.noise import QUANTISATION_VAR

CPU_SHORTCUTS = True
"""Use OpenCV and numpy (views of the same memory) for the integral images, the window fits, masks and levels
of CPU tensors (several times faster than torch's CPU kernels); False runs the torch code of CUDA on CPU too
(``tests/test_gpu.py`` compares the two paths on any machine)."""

def _cpu_shortcuts(x: Tensor) -> bool:
    return CPU_SHORTCUTS and x.device.type == "cpu"


def _integral_images(channels: Tensor, pad: int) -> Tensor:
    """(C, H + 2 pad + 1, W + 2 pad + 1) float64 integral images of zero-padded channels (C, H, W)."""
    if _cpu_shortcuts(channels):
        import cv2

        c, h, w = channels.shape
        out = np.empty((c, h + 2 * pad + 1, w + 2 * pad + 1), dtype=np.float64)  # np.zeros: a 30 MB memset
        src = channels.numpy()
        for k in range(c):
            inner = out[k, pad:pad + h + 1, pad:pad + w + 1]
            cv2.integral(src[k], inner, sdepth=cv2.CV_64F)  # written in place
            out[k, :pad] = 0
            out[k, pad:, :pad] = 0
            out[k, pad + h + 1:, pad:pad + w + 1] = inner[-1]
            out[k, :, pad + w + 1:] = out[k, :, pad + w:pad + w + 1]
        return torch.from_numpy(out)
    return F.pad(channels.double(), (pad + 1, pad, pad + 1, pad)).cumsum(-1).cumsum(-2)


class _Windows:
    """Window sums of the ten regression channels from their integral images."""

    def __init__(self, channels: Tensor, pad: int) -> None:
        self.pad = pad
        self.table = _integral_images(channels, pad)
        self.c, self.hp, self.wp = self.table.shape
        self.flat = self.table.reshape(self.c, -1)

    def at(self, v: Tensor, u: Tensor, size: int) -> Tensor:
        """(C, N) sums of windows centred at (v, u) (int64 (N,); centres may lie outside the image)."""
        r = size // 2
        y0, x0 = v + (self.pad - r), u + (self.pad - r)
        row, n = self.wp, v.numel()
        a = y0 * row + x0
        c = a + size * row
        corners = torch.cat([c + size, a + size, c, a])
        s = self.flat.new_empty((self.c, 4 * n))
        for channel, out in zip(self.flat, s):  # channel by channel: strided gathers are about twice as slow
            torch.index_select(channel, 0, corners, out=out)
        s = s.view(self.c, 4, n)
        return s[:, 0] - s[:, 1] - s[:, 2] + s[:, 3]


class _CellWindows:
    """Window sums over whole cells of ``stride`` x ``stride`` pixels: windows of an odd multiple of the
    stride centred on cell centres, from the integral image of the cell sums (1/stride^2 of the pixels)."""

    def __init__(self, windows: _Windows, stride: int, pad_cells: int, h: int, w: int) -> None:
        # the integral image at cell corners is the pixel integral image sampled every ``stride`` pixels
        start = windows.pad - stride * pad_cells
        if start < 0:
            raise ValueError("the pixel integral image is padded less than the cell windows need")
        self.pad, self.hg, self.wg, self.stride = pad_cells, h // stride, w // stride, stride
        corners = _array(windows.table)[:, start::stride, start::stride][:, :self.hg + 2 * pad_cells + 1,
                                                                          :self.wg + 2 * pad_cells + 1]
        self.table = _tensor(np.ascontiguousarray(corners)) if isinstance(corners, np.ndarray) else corners.contiguous()

    def grid(self, size: int) -> Tensor:
        """(C, H / stride, W / stride) sums of the windows of ``size`` (odd multiple of the stride)."""
        m = size // self.stride
        y0 = x0 = self.pad - m // 2
        y1, x1, h, w, t = y0 + m, x0 + m, self.hg, self.wg, _array(self.table)
        rows = t[:, y1:y1 + h] - t[:, y0:y0 + h]  # numpy on CPU: torch's kernels for slices are slower
        return _tensor(rows[:, :, x1:x1 + w] - rows[:, :, x0:x0 + w])


def _flat_nonzero(mask: Tensor) -> Tensor:
    """int64 indices of the True entries of ``mask`` flattened (numpy's is several times faster on CPU)."""
    if _cpu_shortcuts(mask):
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return mask.reshape(-1).nonzero()[:, 0]


def _fit(s: Tensor, uc: Tensor, vc: Tensor, min_points: int, noise_sigma0: float,
         residual_factor: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, tuple[Tensor, Tensor]]:
    """Inverse-depth regression of windows from absolute-coordinate sums ``s`` (10, ...) centred at (vc, uc).

    Returns gamma (1/z at the centre), alpha, beta (per pixel), window admissibility without the
    through-centre test, the window's noise variance of 1/z and the variance factor of the normal."""
    g, a, b, adm, var_w, (iuu, ivv) = _fit_arrays(_array(s), _array(uc), _array(vc), min_points, noise_sigma0,
                                                  residual_factor)
    return _tensor(g), _tensor(a), _tensor(b), _tensor(adm), _tensor(var_w), (_tensor(iuu), _tensor(ivv))


def _fit_arrays(s: Any, uc: Any, vc: Any, min_points: int, noise_sigma0: float, residual_factor: float
                ) -> tuple[Any, ...]:
    """:func:`_fit` on numpy arrays or tensors alike (operators only: numpy's kernels are about three times
    faster than torch's on CPU for these float64 vectors)."""
    xp: Any = np if isinstance(s, np.ndarray) else torch
    n, sr, sur, svr, srr, su_a, sv_a, suu_a, suv_a, svv_a = tuple(s)
    # moments relative to the window's centre (exact: integer and half-integer values in float64)
    su = su_a - uc * n
    sv = sv_a - vc * n
    suu = suu_a - uc * (2 * su_a - uc * n)
    svv = svv_a - vc * (2 * sv_a - vc * n)
    suv = suv_a - uc * sv_a - vc * su_a + uc * vc * n
    sur = sur - uc * sr
    svr = svr - vc * sr
    a00, a01, a02 = suu * svv - suv * suv, sv * suv - su * svv, su * suv - sv * suu
    a11, a12, a22 = n * svv - sv * sv, su * sv - n * suv, n * suu - su * su
    det = n * a00 + su * a01 + sv * a02
    ok = (n >= min_points) & (det > 1e-6 * (n * suu * svv).clip(min=1e-30))
    inv = 1.0 / xp.where(ok, det, 1.0)
    gamma = (a00 * sr + a01 * sur + a02 * svr) * inv
    alpha = (a01 * sr + a11 * sur + a12 * svr) * inv
    beta = (a02 * sr + a12 * sur + a22 * svr) * inv
    rss = srr - gamma * sr - alpha * sur - beta * svr
    var_w = noise_sigma0 ** 2 + QUANTISATION_VAR * gamma.clip(min=0) ** 4
    safe = n.clip(min=1)
    planar = rss <= safe * var_w * (residual_factor + 3 * xp.sqrt(2 / safe))
    return gamma, alpha, beta, ok & planar & (gamma > 0), var_w, (a11 * inv, a22 * inv)


def _mostly_partial(count: Any, size: int) -> bool:
    """True when more than 40 % of the windows (``count`` (N,) valid pixels of each) miss a pixel: then the
    general fit of all is cheaper than the closed form plus the general fit of the partial ones."""
    return bool((count < size * size - 0.5).sum() > 0.4 * count.shape[0])


def _fit_cells(s: Tensor, uc: Tensor, vc: Tensor, size: int, min_points: int, noise_sigma0: float,
               residual_factor: float, general: bool | None = None
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, tuple[Tensor, Tensor]]:
    """:func:`_fit` of many windows (10, N), most of them full (every pixel valid): those in closed form
    (their normal equations are diagonal with known entries), the partial ones by :func:`_fit`; ``general``:
    the general fit of all (True) or not (False) as decided for a larger set (None: :func:`_mostly_partial`
    of these), so that a subset's fits are those of the whole set to the last bit."""
    sa, ua, va = _array(s), _array(uc), _array(vc)
    n, sr = sa[0], sa[1]
    if _mostly_partial(n, size) if general is None else general:  # large windows near holes
        return _fit(s, uc, vc, min_points, noise_sigma0, residual_factor)
    partial = _array(_flat_nonzero(_tensor(n < size * size - 0.5)))
    sur, svr = sa[2] - ua * sr, sa[3] - va * sr
    r = size // 2
    count, second = float(size * size), size * r * (r + 1) * (2 * r + 1) / 3.0
    gamma, alpha, beta = sr / count, sur / second, svr / second
    rss = sa[4] - gamma * sr - (sur * sur + svr * svr) / second
    var_w = (gamma * gamma) ** 2 * QUANTISATION_VAR + noise_sigma0 ** 2
    adm = (rss <= var_w * (count * (residual_factor + 3 * math.sqrt(2 / count)))) & (gamma > 0) & (count >= min_points)
    iuu, ivv = gamma * 0 + 1.0 / second, gamma * 0 + 1.0 / second
    if len(partial):
        fitted = _fit_arrays(sa[:, partial], ua[partial], va[partial], min_points, noise_sigma0, residual_factor)
        pg, pa, pb, padm, pvar, (piuu, pivv) = fitted
        for t, p in ((gamma, pg), (alpha, pa), (beta, pb), (adm, padm), (var_w, pvar), (iuu, piuu), (ivv, pivv)):
            t[partial] = p
    return _tensor(gamma), _tensor(alpha), _tensor(beta), _tensor(adm), _tensor(var_w), (_tensor(iuu), _tensor(ivv))


def _any(mask: Tensor) -> bool:
    """``bool(mask.any())`` (numpy's is several hundred times faster on CPU: it stops at the first True)."""
    if _cpu_shortcuts(mask):
        return bool(mask.numpy().any())
    return bool(mask.any())


def _array(x: Tensor) -> Any:
    """The numpy view of a CPU tensor (when the CPU shortcuts are on), else the tensor itself: code written
    with operators only then runs on either."""
    return x.numpy() if _cpu_shortcuts(x) else x


def _tensor(x: Any) -> Tensor:
    """The inverse of :func:`_array` (zero-copy)."""
    return torch.from_numpy(x) if isinstance(x, np.ndarray) else x


def _levels(spread: Tensor, bounds: list[float]) -> Tensor:
    """int8 count of the (increasing) ``bounds`` strictly below each value (``torch.bucketize``; on CPU
    one comparison per bound in numpy, an order of magnitude faster for these few bounds)."""
    if _cpu_shortcuts(spread):
        values = spread.numpy()
        level = np.zeros(values.shape, dtype=np.int8)
        for bound in bounds:
            level += values > np.float32(bound)
        return torch.from_numpy(level)
    return torch.bucketize(spread, torch.tensor(bounds, dtype=spread.dtype, device=spread.device)).to(torch.int8)


def _inverse_depth(depth: Tensor, valid: Tensor) -> Tensor:
    """``1 / depth`` where ``valid``, 0 elsewhere (same shape and dtype as ``depth``)."""
    if _cpu_shortcuts(depth):
        rho = np.zeros(depth.shape, dtype=depth.numpy().dtype)
        np.divide(1.0, depth.numpy(), out=rho, where=valid.numpy())
        return torch.from_numpy(rho)
    return torch.where(valid, depth, 1.0).reciprocal_().mul_(valid)


def _where(mask: Any, a: Any, b: Any) -> Any:
    """``where`` of numpy arrays or tensors alike."""
    return np.where(mask, a, b) if isinstance(mask, np.ndarray) else torch.where(mask, a, b)


def _tile(x: Any, times: int) -> Any:
    """``x`` (N,) repeated ``times`` times end to end: (times N,), numpy arrays or tensors alike."""
    return np.tile(x, times) if isinstance(x, np.ndarray) else x.repeat(times)


def _arange(like: Any, n: int) -> Any:
    """0..n-1 as int64, numpy or a tensor on ``like``'s device."""
    return np.arange(n) if isinstance(like, np.ndarray) else torch.arange(n, device=like.device)


def _float32(x: Any) -> Any:
    """``x`` as float32, numpy arrays or tensors alike."""
    return x.astype(np.float32) if isinstance(x, np.ndarray) else x.float()
