"""A frame's depth as a shard stores it, compressed (:class:`StoredChunk`): what ``build-cnm`` hands from its
input shard to the writer of its output, which stores those bytes as they are (an HDF5 direct chunk write)
instead of compressing the same depth again, when both shards store depth the same way."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np

from cnmprep.errors import InputError
from cnmprep.formats.compress import filter_pipeline, inflate_frame

__all__ = ["StoredChunk", "chunk_layout"]


def chunk_layout(dataset: h5py.Dataset) -> tuple:
    """What decides the bytes of a chunk of ``dataset``: dtype, chunk shape and filter pipeline (each filter's
    id, flags and parameters, in order). Two datasets of the same layout can exchange compressed chunks."""
    return dataset.dtype.str, dataset.chunks, filter_pipeline(dataset)


@dataclasses.dataclass(frozen=True, eq=False)
class StoredChunk:
    """One frame's chunk of a shard's ``/depth`` (one frame per chunk), compressed, with its decoded values.

    Attributes:
        layout: :func:`chunk_layout` of the dataset it was read from.
        filter_mask: HDF5's mask of the filters skipped for this chunk (0: all applied).
        data: the chunk's bytes as stored.
        values: (H, W) uint16, the chunk decoded (by HDF5, from the same file), i.e. depth / depth_scale.
    """

    layout: tuple
    filter_mask: int
    data: bytes
    values: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.data, bytes) or not isinstance(self.values, np.ndarray) or self.values.ndim != 2 \
                or self.values.dtype != np.uint16:
            raise InputError("StoredChunk: expected bytes and an (H, W) uint16 array of their decoded values, got "
                             f"{type(self.data).__name__} and {getattr(self.values, 'shape', None)} "
                             f"{getattr(self.values, 'dtype', None)}")

    @staticmethod
    def reusable(dataset: h5py.Dataset) -> bool:
        """Whether ``dataset``'s chunks can be handed on: (N, H, W) uint16 chunked one frame per chunk (a shard
        may store depth otherwise, e.g. uint32 or several frames per chunk; its frames are then read and
        compressed again)."""
        return (dataset.ndim == 3 and dataset.dtype == np.uint16 and dataset.chunks is not None
                and dataset.chunks[0] == 1 and tuple(dataset.chunks[1:]) == dataset.shape[1:])

    @classmethod
    def read(cls, dataset: h5py.Dataset, i: int) -> StoredChunk:
        """Frame ``i``'s chunk of ``dataset`` (:meth:`reusable`: (N, H, W) uint16, one frame per chunk)."""
        if not cls.reusable(dataset):
            raise InputError(f"{dataset.name}: expected (N, H, W) uint16 chunked one frame per chunk, got "
                             f"{dataset.shape} {dataset.dtype} chunks {dataset.chunks}")
        filter_mask, data = dataset.id.read_direct_chunk((int(i),) + (0,) * (dataset.ndim - 1))
        values = inflate_frame(dataset, data, int(filter_mask))  # decoded from these bytes, not read again
        return cls(layout=chunk_layout(dataset), filter_mask=int(filter_mask), data=bytes(data),
                   values=dataset[int(i)] if values is None else values)
