"""Colour storage of lossless sources: bytes per frame and the effect on CNMNet's outputs, side by side.

Inputs: the 50 real 7-Scenes RedKitchen frames (PNG colour, 640 x 480) of ``../shared/data`` when present,
else 50 frames of a synthetic room (said in the table). Each storage is written through the real
:class:`~cnmprep.shards.ShardWriter` path, read back through :class:`~cnmprep.shards.Shard`:

* ``jpeg`` at quality 95 (the former default), ``png`` (lossless PNG bytes, zlib level
  :data:`~cnmprep.shards.PNG_COMPRESSION`) and ``raw`` (uint8 arrays, gzip 1 + shuffle);
* at the native 640 x 480 (the loader then resizes to the model's 256 x 192) and at 256 x 192 (the size the
  demo converts to).

Model: the release-structure CNMNet (full width: DepthNet 33.9 M, RefineNet 10.8 M parameters) at 256 x 192
with 2 sources (reference i, sources i + 10 and i - 10, i = 10, 13, ..., 37 as the release's evaluation),
weights from ``torch.manual_seed(0)`` with batch-norm statistics calibrated on these frames (a forward pass
in training mode with cumulative averaging, then eval mode), because the official weights are not
available offline. For each storage the difference of the final inverse depth (1/m) from the one computed
on the lossless source is reported (max and mean over pixels, worst window), with the relative depth change.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import torch

from cnmnet.model import CNMNet, ModelConfig, normalize_images
from cnmprep.geometry.camera import scale_intrinsics
from cnmprep.shards import ShardWriter, open_shard

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "7scenes" / "redkitchen" / "seq-01"
MODEL_SIZE = (256, 192)
K_NATIVE = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])


def _frames(count: int) -> tuple[list[np.ndarray], list[np.ndarray], str]:
    """(colours (480, 640, 3) uint8, poses (4, 4), label of the input)."""
    if REAL.is_dir():
        ids = sorted(int(p.name[6:12]) for p in REAL.glob("frame-*.color.png"))[:count]
        colours = [cv2.cvtColor(cv2.imread(str(REAL / f"frame-{i:06d}.color.png")), cv2.COLOR_BGR2RGB) for i in ids]
        poses = [np.loadtxt(REAL / f"frame-{i:06d}.pose.txt") for i in ids]
        return colours, poses, f"real 7-Scenes RedKitchen frames {ids[0]}-{ids[-1]} (PNG colour)"
    from cnmprep.synth import SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(seed=5, num_frames=count))
    return ([f.color for f in seq.frames], [f.cam_to_world for f in seq.frames],
            "synthetic room (real frames absent)")


def _store(colours: list[np.ndarray], encoding: str, size: tuple[int, int], path: Path) -> tuple[list, float, float]:
    """Write the colours into a shard with ``encoding`` at ``size``; (decoded colours, bytes/frame, ms/frame)."""
    resized = [cv2.resize(c, size, interpolation=cv2.INTER_AREA) if c.shape[1::-1] != size else c for c in colours]
    w, h = size
    start = time.perf_counter()
    with ShardWriter(path, scan="bench", dataset="bench", width=w, height=h, color_encoding=encoding,
                     jpeg_quality=95) as writer:
        for i, c in enumerate(resized):
            writer.add_frame(frame_id=i, depth=np.ones((h, w), np.float32), K=np.eye(3), cam_to_world=np.eye(4),
                             color=c)
    ms = 1000 * (time.perf_counter() - start) / len(colours)
    with h5py.File(path, "r") as f:
        ds = f["color"]
        nbytes = sum(len(x) for x in ds) if ds.dtype.kind == "O" else ds.id.get_storage_size()
    with open_shard(path) as shard:
        decoded = [shard.read(i, fields=("color",))["color"] for i in range(len(shard))]
    return decoded, nbytes / len(colours), ms


def _model_input(color: np.ndarray) -> torch.Tensor:
    """(1, 3, 192, 256) ImageNet-normalised tensor: bilinear resize to the model size, as the release."""
    if color.shape[1::-1] != MODEL_SIZE:
        color = cv2.resize(color, MODEL_SIZE, interpolation=cv2.INTER_LINEAR)
    return normalize_images(torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1)[None].float())


def _forward(model: CNMNet, colours: list[np.ndarray], poses: list[np.ndarray], ref: int) -> np.ndarray:
    K = torch.from_numpy(scale_intrinsics(K_NATIVE, (640, 480), MODEL_SIZE)).float()[None]
    src = [ref + 10, ref - 10]
    with torch.no_grad():
        out = model(_model_input(colours[ref]), torch.stack([_model_input(colours[s])[0] for s in src])[None], K,
                    torch.from_numpy(poses[ref]).float()[None],
                    torch.stack([torch.from_numpy(poses[s]).float() for s in src])[None])
    return out.idepth[0].numpy()


def _calibrated_model(colours: list[np.ndarray], poses: list[np.ndarray], refs: list[int]) -> CNMNet:
    torch.manual_seed(0)
    model = CNMNet(ModelConfig())
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # cumulative average over the calibration passes
    model.train()
    with torch.no_grad():
        for ref in refs[:2]:
            _forward(model, colours, poses, ref)
    return model.eval()


def run(quick: bool = False) -> str:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    colours, poses, label = _frames(50)
    out_dir = Path("bench_out") / "color"
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = ["## Colour storage of a lossless source\n", f"input: {label}; model: release-structure CNMNet, "
            "seed 0, batch norm calibrated on these frames (no official weights offline), 256x192, 2 sources\n",
            "| storage | bytes / frame | write ms / frame | max abs d(idepth) 1/m | mean abs d(idepth) 1/m | "
            "mean rel. depth change |", "| --- | --- | --- | --- | --- | --- |"]
    refs = list(range(10, 40, 3))[: 3 if quick else 10]
    model = _calibrated_model(colours, poses, refs)
    for size in ((640, 480), MODEL_SIZE):
        lossless = [cv2.resize(c, size, interpolation=cv2.INTER_AREA) if c.shape[1::-1] != size else c
                    for c in colours]
        base = {ref: _forward(model, lossless, poses, ref) for ref in refs}
        for encoding in ("jpeg", "png", "raw"):
            decoded, per_frame, ms = _store(colours, encoding, size, out_dir / f"{encoding}_{size[0]}.h5")
            if encoding == "jpeg":
                got = {ref: _forward(model, decoded, poses, ref) for ref in refs}
                d = [np.abs(got[r] - base[r]) for r in refs]
                rel = [np.mean(np.abs(base[r] / got[r] - 1.0)) for r in refs]  # depth = 1 / idepth
                cells = f"{max(x.max() for x in d):.2e} | {np.mean([x.mean() for x in d]):.2e} | {np.mean(rel):.2e}"
            else:
                assert all(np.array_equal(a, b) for a, b in zip(decoded, lossless)), f"{encoding} is not lossless"
                cells = "0 (bit-identical input) | 0 | 0"
            rows.append(f"| {encoding} {size[0]}x{size[1]} | {per_frame / 1024:.1f} KiB | {ms:.2f} | {cells} |")
    rows.append("\nEach row is compared with the model run on the lossless colour at the same storage size (640x480 "
                "rows: resized to 256x192 by the loader, bilinear; 256x192 rows: area-shrunk at conversion).")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    print(run())
