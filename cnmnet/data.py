"""Training and evaluation samples: a torch Dataset over a windows file and the shards it names.

A window (one line of the JSON Lines file written by ``cnmprep make-windows``) is a reference frame and
its source frames, by frame id, in one shard (``shard`` is relative to the windows file's folder). Source
order is the file's ([ref + i, ref - i, ref + 2i, ...] for a middle reference); the first ``num_sources``
are used.

Each sample is a dict of tensors at the network size (W, H):

* ``ref_image`` (3, H, W) float32 and ``src_images`` (S, 3, H, W) float32: RGB resized bilinearly, /255,
  normalised with the ImageNet mean and std;
* ``K`` (3, 3) float32: intrinsics of the resized images (exact pixel-centre scaling, or the release's
  ``sx``/``sy`` scaling when ``preprocessing == "release"``);
* ``src_from_ref`` (S, 4, 4) float32: takes reference-camera points into each source camera;
  ``ref_cam_to_world`` (4, 4) and ``src_cam_to_world`` (S, 4, 4) float64: the poses themselves;
* ``depth`` (H, W) float32 metres (nearest-neighbour resized under the pixel-centre convention of ``K``, or
  ``cv2.INTER_NEAREST`` with ``preprocessing == "release"``: :func:`resize_nearest`; 0 = invalid, optionally
  zeroed outside a training range) and ``depth_valid`` (H, W) bool; ``cnm`` and ``normal`` below are resized
  with the same pixels;
* with CNM shards (and ``load_cnm``): ``cnm`` and ``normal`` (3, H, W) float32 unit normals (camera
  frame, facing the camera) with ``cnm_valid`` / ``normal_valid`` (H, W) bool;
* with ``full_res=True``: ``depth_full`` (H0, W0) float32 and ``K_full`` (3, 3) float32 at the shard's size
  (the ground truth evaluation uses), and ``cnm_full`` (3, H0, W0) with CNM;
* ``index`` (position in the dataset), ``ref_id`` (frame id) and ``scan`` (str).

Shards are opened lazily in each process (h5py handles are never shared across fork or spawn).
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from cnmnet.preprocess import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    denormalize_image,
    nearest_indices,
    normalize_image,
    resize_nearest,
    resize_normals,
    scale_intrinsics_release,
)
from cnmprep.errors import DatasetError, InputError, ShardError
from cnmprep.formats.manifest import has_manifest, manifest_sha256_problem
from cnmprep.formats.reader import Shard, open_shard
from cnmprep.geometry.camera import scale_intrinsics
from cnmprep.windows import Window, read_windows

__all__ = [
    "batches_per_epoch", "denormalize_image", "EpochSampler", "IMAGENET_MEAN", "IMAGENET_STD", "make_loader",
    "nearest_indices", "normalize_image", "resize_nearest", "scale_intrinsics_release", "WindowDataset",
    "worker_context",
]

class WindowDataset(Dataset):
    """Samples of a windows file (see the module docstring for the keys, shapes and units).

    Args:
        windows: a windows file path, or a list of :class:`Window`.
        size: network input (width, height) in pixels.
        num_sources: sources per sample (the first ones of each window); every window must have them.
        preprocessing: "exact" or "release" (intrinsics scaling; images are resized bilinearly either way).
        depth_range: (min, max) metres; depth outside (min, max) is zeroed; None keeps every valid depth.
        load_cnm: also return ``cnm``/``normal`` (requires CNM shards); "auto" loads them when every
            shard has them.
        augment: "none" or "color_jitter" (one random brightness/contrast per window applied to every view).
        jitter_brightness, jitter_contrast: maximum relative changes of the jitter.
        seed: seeds the augmentation; a sample's jitter depends only on (seed, epoch, index).
        full_res: also return the ground truth at the shard's size (for evaluation).
        split: with a path, keep only windows of this split.
        verify: check every shard's sha256 against the ``manifest.json`` beside it when it is opened
            (reads each shard file once in full); shards in a folder without a manifest are listed in
            ``unverified``.
    Raises:
        DatasetError / ShardError naming the windows file and line when a shard is missing, a frame is not
        in its shard, a pose is invalid or a window has too few sources.
    """

    def __init__(self, windows: str | Path | Sequence[Window], *, size: tuple[int, int] = (256, 192),
                 num_sources: int = 2, preprocessing: str = "exact",
                 depth_range: tuple[float, float] | None = None, load_cnm: bool | str = "auto",
                 augment: str = "none", jitter_brightness: float = 0.2, jitter_contrast: float = 0.2,
                 seed: int = 0, full_res: bool = False, split: str | None = None, verify: bool = False) -> None:
        if preprocessing not in ("exact", "release"):
            raise InputError(f"preprocessing must be 'exact' or 'release', got {preprocessing!r}")
        if augment not in ("none", "color_jitter"):
            raise InputError(f"augment must be 'none' or 'color_jitter', got {augment!r}")
        if len(size) != 2 or min(size) <= 0:
            raise InputError(f"size must be (width, height) with positive values, got {size}")
        if num_sources < 1:
            raise InputError(f"num_sources must be >= 1, got {num_sources}")
        if depth_range is not None and (len(depth_range) != 2 or not 0 <= depth_range[0] < depth_range[1]):
            raise InputError(f"depth_range must be (min, max) with 0 <= min < max, got {depth_range}")
        self.source = str(windows) if isinstance(windows, (str, Path)) else "<windows>"
        self.windows = read_windows(windows, split) if isinstance(windows, (str, Path)) else list(windows)
        self.size = (int(size[0]), int(size[1]))
        self.num_sources = int(num_sources)
        self.preprocessing = preprocessing
        self.depth_range = None if depth_range is None else (float(depth_range[0]), float(depth_range[1]))
        self.augment = augment
        self.jitter_brightness = float(jitter_brightness)
        self.jitter_contrast = float(jitter_contrast)
        self.seed = int(seed)
        self.full_res = full_res
        self.verify = bool(verify)
        self.unverified: list[Path] = []  # shards with no manifest to verify against (``verify``)
        self.shards: dict[Path, Shard] = {}
        self._positions: list[tuple[Path, int, tuple[int, ...]]] = []
        for w in self.windows:
            self._positions.append(self._check_window(w))
        has_cnm = all(s.has_cnm for s in self.shards.values()) if self.shards else False
        if load_cnm == "auto":
            load_cnm = has_cnm
        elif load_cnm and not has_cnm:
            missing = sorted(str(p) for p, s in self.shards.items() if not s.has_cnm)
            raise ShardError(missing[0] if missing else None, "shard has no CNM fields (run `cnmprep build-cnm`)")
        self.load_cnm = bool(load_cnm)
        self.epoch = 0

    def _check_window(self, w: Window) -> tuple[Path, int, tuple[int, ...]]:
        where = f"{self.source} line {w.line}"
        if w.shard not in self.shards:
            try:
                self.shards[w.shard] = open_shard(w.shard)
            except ShardError as exc:
                raise ShardError(w.shard, f"{exc.problem} (named by {where})") from exc
            if self.verify:
                if not has_manifest(w.shard):
                    self.unverified.append(w.shard)
                problem = manifest_sha256_problem(w.shard)
                if problem is not None:
                    raise ShardError(None, f"{problem} (named by {where}; --no-verify skips this check)")
        shard = self.shards[w.shard]
        if w.scan != shard.scan:
            raise DatasetError(self.source, f"line {w.line}: window of scan {w.scan!r} names the shard {w.shard} of "
                                            f"scan {shard.scan!r}")
        if len(w.sources) < self.num_sources:
            raise DatasetError(self.source, f"line {w.line}: window has {len(w.sources)} sources, "
                                            f"{self.num_sources} requested")
        ids = (w.ref, *w.sources[: self.num_sources])
        positions = []
        for fid in ids:
            try:
                pos = shard.index_of(fid)
            except KeyError:
                raise DatasetError(self.source, f"line {w.line}: frame {fid} is not in {w.shard}") from None
            if not shard.pose_valid[pos]:
                raise DatasetError(self.source, f"line {w.line}: frame {fid} of {w.scan} has an invalid pose")
            positions.append(pos)
        return w.shard, positions[0], tuple(positions[1:])

    def __len__(self) -> int:
        return len(self.windows)

    def set_epoch(self, epoch: int) -> None:
        """Epoch used by the augmentation when an index is given without one."""
        self.epoch = int(epoch)

    def _jitter(self, index: int, epoch: int) -> tuple[float, float] | None:
        if self.augment == "none":
            return None
        rng = np.random.default_rng([self.seed, epoch, index])
        b = 1.0 + rng.uniform(-self.jitter_brightness, self.jitter_brightness)
        c = 1.0 + rng.uniform(-self.jitter_contrast, self.jitter_contrast)
        return float(b), float(c)

    def _image(self, rgb: np.ndarray, jitter: tuple[float, float] | None) -> np.ndarray:
        if rgb.shape[1::-1] != self.size:
            rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_LINEAR)
        if jitter is not None:
            b, c = jitter
            f = (rgb.astype(np.float32) * b - 127.5) * c + 127.5  # the same affine map on every view
            rgb = np.clip(np.round(f), 0, 255).astype(np.uint8)
        return normalize_image(rgb)

    def _scale_K(self, K: np.ndarray, shard_size: tuple[int, int]) -> np.ndarray:
        if self.preprocessing == "release":
            return scale_intrinsics_release(K, shard_size, self.size)
        return scale_intrinsics(K, shard_size, self.size)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        """Sample ``key`` = index, or (index, epoch) as yielded by :class:`EpochSampler`."""
        index, epoch = (key if isinstance(key, tuple) else (key, self.epoch))
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"window {index} out of range for {len(self)} windows")
        w = self.windows[index]
        path, ref_pos, src_pos = self._positions[index]
        shard = self.shards[path]
        shard_size = (shard.width, shard.height)
        fields = ["color", "depth"] + (["normal", "cnm"] if self.load_cnm else [])
        ref = shard.read(ref_pos, fields=fields)
        jitter = self._jitter(index, int(epoch))
        src_images = [self._image(shard.read(p, fields=["color"])["color"], jitter) for p in src_pos]
        ref_pose = ref["pose"]
        src_from_ref = np.stack([np.linalg.inv(shard.cam_to_world[p]) @ ref_pose for p in src_pos])
        depth_full = ref["depth"]
        depth = resize_nearest(depth_full, self.size, self.preprocessing)
        if self.depth_range is not None:
            lo, hi = self.depth_range
            depth = np.where((depth > lo) & (depth < hi), depth, 0.0).astype(np.float32)
        sample: dict[str, Any] = {
            "ref_image": torch.from_numpy(self._image(ref["color"], jitter)),
            "src_images": torch.from_numpy(np.stack(src_images)),
            "K": torch.from_numpy(self._scale_K(ref["K"], shard_size).astype(np.float32)),
            "src_from_ref": torch.from_numpy(src_from_ref.astype(np.float32)),
            "ref_cam_to_world": torch.from_numpy(ref_pose.astype(np.float64)),
            "src_cam_to_world": torch.from_numpy(np.stack([shard.cam_to_world[p] for p in src_pos])),
            "depth": torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)),
            "depth_valid": torch.from_numpy(np.isfinite(depth) & (depth > 0)),
            "index": index,
            "ref_id": int(w.ref),
            "scan": w.scan,
        }
        if self.load_cnm:
            for name in ("cnm", "normal"):
                normals, valid = resize_normals(ref[name], self.size, self.preprocessing)
                sample[name] = torch.from_numpy(normals)
                sample[f"{name}_valid"] = torch.from_numpy(valid)
        if self.full_res:
            sample["depth_full"] = torch.from_numpy(np.ascontiguousarray(depth_full, dtype=np.float32))
            sample["K_full"] = torch.from_numpy(ref["K"].astype(np.float32))
            if self.load_cnm:
                sample["cnm_full"] = torch.from_numpy(np.ascontiguousarray(ref["cnm"].transpose(2, 0, 1)))
        return sample

    def depth_median(self, max_windows: int = 200) -> float:
        """Median of the valid training-size reference depth over (at most ``max_windows``, evenly spaced)
        windows, in metres: the constant-median baseline."""
        if len(self) == 0:
            raise InputError("depth_median: the dataset has no windows")
        picks = np.unique(np.linspace(0, len(self) - 1, num=min(max_windows, len(self))).round().astype(int))
        values = []
        for i in picks:
            path, ref_pos, _ = self._positions[int(i)]
            d = self.shards[path].read(ref_pos, fields=["depth"])["depth"]
            if self.depth_range is not None:
                d = d[(d > self.depth_range[0]) & (d < self.depth_range[1])]
            values.append(d[np.isfinite(d) & (d > 0)])
        all_values = np.concatenate(values)
        if all_values.size == 0:
            raise InputError("depth_median: no valid depth in the sampled windows")
        return float(np.median(all_values))


class EpochSampler(Sampler):
    """Deterministic order: a permutation of the dataset drawn from (seed, epoch), shuffling across shards.

    Yields ``(index, epoch)`` keys (so the augmentation depends on the epoch even in persistent workers).
    Under distributed training each rank takes every ``world_size``-th item of the same permutation (padded
    by wrapping so ranks get equal counts). ``start`` skips the first items of this rank's order: resuming
    mid-epoch continues with exactly the windows a straight run would have seen.
    """

    def __init__(self, length: int, *, seed: int = 0, epoch: int = 0, shuffle: bool = True, rank: int = 0,
                 world_size: int = 1, start: int = 0) -> None:
        if length < 0 or world_size < 1 or not 0 <= rank < world_size or start < 0:
            raise InputError(f"EpochSampler: bad arguments length={length}, rank={rank}, world_size={world_size}, "
                             f"start={start}")
        self.length, self.seed, self.epoch, self.shuffle = length, seed, epoch, shuffle
        self.rank, self.world_size, self.start = rank, world_size, start

    def order(self) -> np.ndarray:
        """(M,) int64 window indices of this rank for this epoch (before ``start``)."""
        if self.shuffle:
            perm = np.random.default_rng([self.seed, self.epoch]).permutation(self.length)
        else:
            perm = np.arange(self.length)
        per_rank = -(-self.length // self.world_size) if self.length else 0
        total = per_rank * self.world_size
        if total > self.length and self.length:
            perm = np.resize(perm, total)  # wraps as often as needed (world_size may exceed 2 * length)
        return perm[self.rank:total:self.world_size]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for i in self.order()[self.start:]:
            yield int(i), self.epoch

    def __len__(self) -> int:
        return max(len(self.order()) - self.start, 0)


def _worker_init(worker_id: int) -> None:
    torch.set_num_threads(1)


def worker_context(name: str | None = None) -> multiprocessing.context.BaseContext:
    """Start method of DataLoader workers: ``name`` ("fork", "spawn", "forkserver"), or by default
    "forkserver" where available (else "spawn").

    Plain fork copies whatever threads hold at that instant: a process that has run thread pools
    (OpenMP, OpenCV, open3d, a dask client) can fork workers that hang on a lock held by a thread that does not
    exist in the child. The fork server is a clean single-threaded process (with torch and this module
    preloaded), so workers forked from it start fast and safely.
    """
    if name:
        return multiprocessing.get_context(name)
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["torch", "cnmnet.data"])
        return ctx
    return multiprocessing.get_context("spawn")


def make_loader(dataset: WindowDataset, *, batch_size: int, seed: int = 0, epoch: int = 0, shuffle: bool = True,
                start_batch: int = 0, num_workers: int = 0, multiprocessing_context: str | None = None,
                rank: int = 0, world_size: int = 1, drop_last: bool = True, pin_memory: bool = False) -> DataLoader:
    """DataLoader over ``dataset`` for one epoch with :class:`EpochSampler` order.

    Args:
        batch_size: windows per batch; ``drop_last`` drops a final short batch (training).
        seed, epoch, shuffle: the order (same for any ``num_workers``).
        start_batch: batches of this epoch already consumed (resume).
        num_workers, multiprocessing_context: worker processes and their start method ("fork", "spawn",
            "forkserver", or None for :func:`worker_context`'s safe default).
        rank, world_size: this process's share under DistributedDataParallel.
    """
    if batch_size < 1:
        raise InputError(f"batch_size must be >= 1, got {batch_size}")
    if num_workers < 0:
        raise InputError(f"num_workers must be >= 0, got {num_workers}")
    sampler = EpochSampler(len(dataset), seed=seed, epoch=epoch, shuffle=shuffle, rank=rank, world_size=world_size,
                           start=start_batch * batch_size)
    kwargs: dict[str, Any] = {}
    if num_workers > 0:
        kwargs["worker_init_fn"] = _worker_init
        kwargs["multiprocessing_context"] = worker_context(multiprocessing_context)
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      drop_last=drop_last, pin_memory=pin_memory, **kwargs)


def batches_per_epoch(num_windows: int, batch_size: int, world_size: int = 1, drop_last: bool = True) -> int:
    """Number of batches one rank sees in an epoch."""
    per_rank = -(-num_windows // world_size) if num_windows else 0
    return per_rank // batch_size if drop_last else -(-per_rank // batch_size)
