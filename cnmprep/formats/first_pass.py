"""What a scan-scope :class:`~cnmprep.formats.writer.ShardWriter` keeps of its first pass until the second pass
has rewritten each frame's planes: the frames as stored (depth, normal codes, planes) in memory within a budget,
the planes of the other frames in a scratch file beside the temporary shard (HDF5 does not reclaim the space of
rewritten chunks and heap objects: rewriting the shard's own datasets left 17 KiB a 640x480 frame of dead space).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from cnmprep.formats.compress import write_frame

__all__ = ["PLANE_FIELDS", "SECOND_PASS_MEMORY", "FirstPass"]

SECOND_PASS_MEMORY = 256 << 20
"""Default memory budget (bytes) of a scan-scope writer for the frames its second pass reads back: the first
frames' stored depth, normal codes and planes stay in memory (2.4 MB a 640x480 frame: about 110 frames) instead
of being read back from the file; the others are read back as before. Each scan task holds up to this much on
top of the job's own memory (a 1 GiB budget raised a 500-frame scan's peak by 140 MiB and gained a few ms a
frame only on the frames it held), so it is kept small for dask workers running several scans."""

PLANE_FIELDS = ("plane", "plane_params", "plane_normals")
"""The per-frame plane fields a second pass replaces."""


class FirstPass:
    """The first pass's frames of a scan-scope shard being written.

    Args:
        scratch_path: where the scratch file of the planes goes (removed by :meth:`close`).
        height, width: frame size in pixels.
        budget: bytes of memory the held frames may take (0: none held).
    """

    def __init__(self, scratch_path: Path, height: int, width: int, budget: int) -> None:
        self.budget = int(budget)
        # frame -> its stored arrays: "depth" (uint16) and "normal" (codes) until its planes are rewritten,
        # the PLANE_FIELDS until the commit
        self.held: dict[int, dict[str, np.ndarray]] = {}
        self.held_bytes = 0
        self.rewritten: set[int] = set()
        h, w = height, width
        self._file: h5py.File | None = h5py.File(scratch_path, "w", rdcc_nbytes=0)
        self._path = Path(scratch_path)
        self._datasets = {"plane": self._file.create_dataset("plane", (0, h, w), dtype=np.uint16,
                                                             maxshape=(None, h, w), chunks=(1, h, w),
                                                             compression="lzf")}
        for name in PLANE_FIELDS[1:]:
            self._datasets[name] = self._file.create_dataset(name, (0,), dtype=h5py.vlen_dtype(np.float32),
                                                             maxshape=(None,), chunks=(64,))

    def add(self, i: int, stored: dict[str, np.ndarray]) -> None:
        """Frame ``i`` as the shard stores it: ``depth`` (H, W) uint16, ``normal`` (H, W, 2) uint16 codes (both
        already in the shard), ``plane`` (H, W) uint16, ``plane_params`` and ``plane_normals`` flat float32 (not
        in the shard). Held in memory when it fits the budget, else its planes go to the scratch file."""
        for dataset in self._datasets.values():
            dataset.resize(i + 1, axis=0)
        size = sum(v.nbytes for v in stored.values())
        if self.held_bytes + size <= self.budget:
            self.held[i] = {k: v.copy() if k in PLANE_FIELDS[1:] else v for k, v in stored.items()}
            self.held_bytes += size
            return
        write_frame(self._datasets["plane"], i, stored["plane"])
        for name in PLANE_FIELDS[1:]:
            self._datasets[name][i] = stored[name]

    def get(self, i: int, name: str, shard: dict[str, h5py.Dataset]) -> np.ndarray:
        """Frame ``i``'s stored ``name``: from memory, else its planes from the scratch file and its depth and
        normal codes from the ``shard``'s datasets."""
        held = self.held.get(i, {})
        if name in held:
            return held[name]
        return (self._datasets if name in PLANE_FIELDS else shard)[name][i]

    def mark_rewritten(self, i: int) -> None:
        """Frame ``i``'s planes are final in the shard: its depth and codes are read from there from now on."""
        self.rewritten.add(i)
        held = self.held.get(i)
        if held is not None and "depth" in held:
            self.held_bytes -= held.pop("depth").nbytes + held.pop("normal").nbytes

    def not_rewritten(self, num_frames: int):
        """(i, plane, plane_params, plane_normals) of the frames whose planes were never rewritten."""
        for i in sorted(set(range(num_frames)) - self.rewritten):
            yield (i, *(self.get(i, name, {}) for name in PLANE_FIELDS))

    def close(self) -> None:
        """Forget the held frames, close and delete the scratch file (also after a failure)."""
        self.held.clear()
        self.held_bytes = 0
        if self._file is not None:
            try:
                if self._file.id.valid:
                    self._file.close()
            finally:
                self._path.unlink(missing_ok=True)
                self._file = None
