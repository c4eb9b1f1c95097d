"""The scan planes' voxels (packed codes of 8 cm cells, world frame) and the store of the points a scan's frames
leave unexplained (:class:`ResidualStore`), which the multi-view search
(:func:`~cnmprep.geometry.planes.scan_search.search_planes`) and the store's curvature test read.

World frame, metres.
"""

from __future__ import annotations

import numpy as np

from cnmprep.errors import InputError, check_array

VOXEL_BIAS = 1 << 20
"""Voxel indices are offset by this before packing (21 bits per axis): indices within +-2^20 voxels."""
_OFFSETS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)], dtype=np.int64)
NEIGHBOUR_CODES = (_OFFSETS[:, 0] << 42) + (_OFFSETS[:, 1] << 21) + _OFFSETS[:, 2]
"""(27,) int64: a packed voxel code plus one of these is the code of one of its 27 neighbours (itself included;
the fields are biased, so a signed offset moves one field)."""


def pack_voxels(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(...) int64 packed voxel codes of (..., 3) world points (voxel side ``voxel_m``; 21 bits per axis)."""
    ijk = np.floor(points / voxel_m).astype(np.int64) + VOXEL_BIAS
    return (ijk[..., 0] << 42) | (ijk[..., 1] << 21) | ijk[..., 2]


def unpack_voxels(codes: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel indices of (N,) codes of :func:`pack_voxels`."""
    return (np.stack([(codes >> 42) & 0x1FFFFF, (codes >> 21) & 0x1FFFFF, codes & 0x1FFFFF], axis=1)
            - VOXEL_BIAS)


def _mix(keys: np.ndarray) -> np.ndarray:
    """A fixed integer hash (splitmix64 finaliser) of uint64 keys: the store's deterministic sampling order."""
    x = keys.astype(np.uint64)
    with np.errstate(over="ignore"):
        x ^= x >> np.uint64(30)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(27)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return x


class ResidualStore:
    """World points of a scan that its frames' planes leave unexplained, at most ``per_voxel`` per voxel.

    Rows: ``(x, y, z)`` world metres, ``sigma`` (metres, the depth noise of the view), frame id, local normal
    (world frame, 0 = undefined). Per voxel the
    points with the smallest hash of (frame id, pixel index) are kept, so the kept set does not depend on the
    order of the frames' arrival beyond their ids, and every view of a voxel has the same chance.
    """

    def __init__(self, voxel_m: float, per_voxel: int) -> None:
        if not voxel_m > 0 or per_voxel < 1:
            raise InputError(f"ResidualStore: expected voxel_m > 0 and per_voxel >= 1, got {voxel_m}, {per_voxel}")
        self.voxel_m = voxel_m
        self.per_voxel = per_voxel
        self._codes = np.zeros(0, np.int64)
        self._keys = np.zeros(0, np.uint64)
        self._rows = np.zeros((0, 8))
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pending_rows = 0

    def add(self, points: np.ndarray, sigma: np.ndarray, normals: np.ndarray, pixel: np.ndarray,
            frame_id: int) -> None:
        """Add one view's points: (N, 3) world metres, (N,) noise sigma (metres), (N, 3) world local normals
        (0 = undefined), (N,) int pixel indices. Views are buffered and the per-voxel bound applied when the buffer
        outgrows the store (amortised: a long scan does not re-sort the store for every frame)."""
        check_array("points", points, shape=(None, 3), dtype_kind="f")
        n = len(points)
        check_array("sigma", sigma, shape=(n,), dtype_kind="f")
        check_array("normals", normals, shape=(n, 3), dtype_kind="f")
        check_array("pixel", pixel, shape=(n,), dtype_kind="iu")
        if n == 0:
            return
        codes = pack_voxels(points, self.voxel_m)
        keys = _mix((np.uint64(frame_id) << np.uint64(24)) ^ pixel.astype(np.uint64))
        rows = np.concatenate([points, sigma[:, None], np.full((len(points), 1), float(frame_id)), normals], axis=1)
        self._pending.append((codes, keys, rows))
        self._pending_rows += len(codes)
        if self._pending_rows > max(len(self._codes), 1 << 16):
            self._compact()

    def _compact(self) -> None:
        if not self._pending:
            return
        codes = np.concatenate([self._codes, *(p[0] for p in self._pending)])
        keys = np.concatenate([self._keys, *(p[1] for p in self._pending)])
        rows = np.concatenate([self._rows, *(p[2] for p in self._pending)])
        self._pending, self._pending_rows = [], 0
        order = np.lexsort((keys, codes))
        codes, keys, rows = codes[order], keys[order], rows[order]
        start = np.searchsorted(codes, codes, side="left")
        keep = np.arange(len(codes)) - start < self.per_voxel
        self._codes, self._keys, self._rows = codes[keep], keys[keep], rows[keep]

    @property
    def codes(self) -> np.ndarray:
        """(M,) int64 packed voxel codes of the kept points, ascending."""
        self._compact()
        return self._codes

    @property
    def keys(self) -> np.ndarray:
        """(M,) uint64 sampling keys of the kept points (ascending within a voxel)."""
        self._compact()
        return self._keys

    @property
    def rows(self) -> np.ndarray:
        """(M, 8) float64 rows of the kept points (class docstring)."""
        self._compact()
        return self._rows

    def __len__(self) -> int:
        return len(self.codes)
