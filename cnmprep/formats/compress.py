"""Writing a frame's chunk through a dataset's shuffle + gzip filters, faster than HDF5 does it.

HDF5's gzip filter compresses with zlib; libdeflate (the ``deflate`` package) writes the same format (a zlib
stream, which HDF5's filter and every other reader inflate as usual) several times faster at the same size. For a
dataset chunked one frame per chunk whose filters are exactly shuffle then gzip, :func:`write_frame` shuffles the
frame's bytes as HDF5's shuffle filter does, compresses them with libdeflate at the dataset's gzip level and
stores the chunk directly; for any other dataset, or without the ``deflate`` package, it writes through h5py (the
same values; the compressed bytes differ). Measured on real 7-Scenes octahedral normals (10 frames, 640x480,
KiB / ms per frame, one core): zlib level 6 176.6 / 20.6, libdeflate level 6 177.0 / 7.9.
"""

from __future__ import annotations

import importlib.util
import zlib
from types import ModuleType

import h5py
import numpy as np

from cnmprep.errors import InputError

# optional speed-up: HDF5's own filter without it
_libdeflate: ModuleType | None = (importlib.import_module("deflate") if importlib.util.find_spec("deflate")
                                  else None)

__all__ = ["FAST_DEFLATE", "filter_pipeline", "inflate_frame", "shuffle_bytes", "write_frame"]

FAST_DEFLATE = _libdeflate is not None
"""Whether libdeflate is there to compress the chunks of :func:`write_frame`."""


def filter_pipeline(dataset: h5py.Dataset) -> tuple[tuple[int, int, tuple[int, ...]], ...]:
    """The filters of ``dataset`` in order: each filter's id, flags and parameters."""
    plist = dataset.id.get_create_plist()
    return tuple((code, flags, tuple(int(v) for v in values))
                 for code, flags, values, _ in (plist.get_filter(k) for k in range(plist.get_nfilters())))


def _shuffle_deflate_level(dataset: h5py.Dataset) -> int | None:
    """The gzip level of a dataset whose filter pipeline is exactly shuffle then gzip, else None."""
    filters = filter_pipeline(dataset)
    if len(filters) != 2 or filters[0][0] != h5py.h5z.FILTER_SHUFFLE or filters[1][0] != h5py.h5z.FILTER_DEFLATE:
        return None
    values = filters[1][2]
    return int(values[0]) if len(values) == 1 else None


def shuffle_bytes(array: np.ndarray) -> np.ndarray:
    """The bytes of ``array`` (C order) as HDF5's shuffle filter orders them: the first byte of every element,
    then the second, ... (uint8, ``array.nbytes`` long)."""
    flat = np.ascontiguousarray(array).reshape(-1)
    size = flat.dtype.itemsize
    raw = flat.view(np.uint8)
    if size == 1:
        return raw
    out = np.empty(raw.size, dtype=np.uint8)
    n = flat.size
    for k in range(size):
        out[k * n:(k + 1) * n] = raw[k::size]
    return out


def inflate_frame(dataset: h5py.Dataset, data: bytes, filter_mask: int) -> np.ndarray | None:
    """One frame's chunk of ``dataset`` (chunked one frame per chunk) decoded from its stored bytes ``data``, as
    HDF5 would (inflate, then undo the shuffle), or None when the dataset's filters are not shuffle + gzip or some
    were skipped for this chunk (``filter_mask``): then read it through h5py. Raises ValueError for bytes that do
    not inflate to one frame."""
    if filter_mask != 0 or _shuffle_deflate_level(dataset) is None:
        return None
    shape, dtype = tuple(dataset.shape[1:]), dataset.dtype
    size = int(np.prod(shape)) * dtype.itemsize
    try:
        if _libdeflate is not None:
            raw = _libdeflate.zlib_decompress(data, size)  # fails rather than write past one frame
        else:  # at most one byte more than a frame, so that corrupt bytes cannot inflate without bound
            stream = zlib.decompressobj()
            raw = stream.decompress(data, size + 1)
            if len(raw) <= size and not stream.eof:
                raise zlib.error("the stream is truncated")
    except Exception as exc:  # zlib.error or libdeflate's DeflateError: the bytes are corrupt
        raise ValueError(f"{dataset.name}: the compressed chunk does not inflate ({exc})") from None
    if len(raw) > size:
        raise ValueError(f"{dataset.name}: the chunk inflates to more than the {size} bytes of a frame")
    if len(raw) != size:
        raise ValueError(f"{dataset.name}: the chunk inflates to {len(raw)} bytes, expected {size}")
    shuffled = np.frombuffer(raw, dtype=np.uint8)
    k = dtype.itemsize
    if k == 1:
        return shuffled.reshape(shape).copy() if isinstance(raw, bytes) else shuffled.reshape(shape)
    out = np.empty(size, dtype=np.uint8)
    n = size // k
    for j in range(k):
        out[j::k] = shuffled[j * n:(j + 1) * n]
    return out.view(dtype).reshape(shape)


def write_frame(dataset: h5py.Dataset, i: int, value: np.ndarray, *, fast: bool | None = None) -> None:
    """``dataset[i] = value`` for a dataset of shape (N, ...) chunked one frame per chunk; through libdeflate
    (module docstring) when the dataset's filters are shuffle + gzip and ``fast`` (None: :data:`FAST_DEFLATE`).

    Args:
        dataset: (N, ...) h5py dataset with chunks (1, ...) = one frame; ``i`` < N.
        value: the frame, of shape ``dataset.shape[1:]``, cast to the dataset's dtype.
    """
    if dataset.chunks is None or dataset.chunks[0] != 1 or tuple(dataset.chunks[1:]) != dataset.shape[1:]:
        raise InputError(f"{dataset.name}: expected one frame per chunk, got chunks {dataset.chunks}")
    if value.shape != dataset.shape[1:]:
        raise InputError(f"{dataset.name}: expected a frame of shape {dataset.shape[1:]}, got {value.shape}")
    level = _shuffle_deflate_level(dataset) if (FAST_DEFLATE if fast is None else fast) else None
    if level is None or _libdeflate is None:
        dataset[i] = value
        return
    data = shuffle_bytes(np.ascontiguousarray(value, dtype=dataset.dtype))
    # libdeflate's levels run 1-12; 1-9 match zlib's in intent (measured above: same size at the same level)
    dataset.id.write_direct_chunk((int(i),) + (0,) * (dataset.ndim - 1),
                                  _libdeflate.zlib_compress(data.tobytes(), max(1, level)), 0)
