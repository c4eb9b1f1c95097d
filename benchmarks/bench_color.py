"""Colour storage of lossless sources: bytes per frame and the effect on CNMNet's outputs, side by side.

Inputs: the 50 real 7-Scenes RedKitchen frames (PNG colour, 640 x 480) of ``../shared/data`` when present,
else 50 frames of a synthetic room (said in the table). Each storage is written through the real
:class:`~cnmprep.formats.writer.ShardWriter` path, read back through :class:`~cnmprep.formats.reader.Shard`:

* ``jpeg`` at quality 95 (the former default), ``png`` (lossless PNG bytes, zlib level
  :data:`~cnmprep.datasets.imageio.PNG_COMPRESSION`) and ``raw`` (uint8 arrays, gzip 1 + shuffle);
* at the native 640 x 480 (the loader then resizes to the model's 256 x 192) and at 256 x 192 (the size the
  demo converts to).

Model: the release-structure CNMNet (full width: DepthNet 33.9 M, RefineNet 10.8 M parameters) at 256 x 192
with 2 sources (reference i, sources i + 10 and i - 10, i = 10, 13, ..., 37 as the release's evaluation),
weights from ``torch.manual_seed(0)`` with batch-norm statistics calibrated on these frames (a forward pass
in training mode with cumulative averaging, then eval mode), because the official weights are not
available offline. For each storage the difference of the final inverse depth (1/m) from the one computed
on the lossless source is reported (max and mean over pixels, worst window), with the relative depth change
and the mean absolute colour difference of the stored images (8-bit levels).

``CNMPREP_BENCH_CHECKPOINT=run/last.pt`` measures a trained checkpoint instead (e.g. the model ``make demo``
trains: 1/8 width, 16 planes, 96 x 64), at the input size of its run config.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import torch

from cnmnet.model import CNMNet, ModelConfig, normalize_images
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import scale_intrinsics

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "7scenes" / "redkitchen" / "seq-01"
MODEL_SIZE = (256, 192)
K_NATIVE = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])


def _frames(count: int) -> tuple[list[np.ndarray], list[np.ndarray], list[bytes] | None, str]:
    """(colours (480, 640, 3) uint8, poses (4, 4), the source PNG files' bytes or None, label of the input)."""
    if REAL.is_dir():
        ids = sorted(int(p.name[6:12]) for p in REAL.glob("frame-*.color.png"))[:count]
        files = [(REAL / f"frame-{i:06d}.color.png").read_bytes() for i in ids]
        colours = [cv2.cvtColor(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                   for b in files]
        poses = [np.loadtxt(REAL / f"frame-{i:06d}.pose.txt") for i in ids]
        return colours, poses, files, f"real 7-Scenes RedKitchen frames {ids[0]}-{ids[-1]} (PNG colour)"
    from cnmprep.synth import SynthConfig, generate_sequence

    seq = generate_sequence(SynthConfig(seed=5, num_frames=count))
    return ([f.color for f in seq.frames], [f.cam_to_world for f in seq.frames], None,
            "synthetic room (real frames absent)")


def _store(colours: list[np.ndarray], encoding: str, size: tuple[int, int], path: Path,
           source_png: list[bytes] | None = None) -> tuple[list, float, float]:
    """Write the colours into a shard with ``encoding`` at ``size`` (``source_png``: the source files' bytes,
    passed through as ``convert`` does); (decoded colours, bytes/frame, ms/frame)."""
    resized = [cv2.resize(c, size, interpolation=cv2.INTER_AREA) if c.shape[1::-1] != size else c for c in colours]
    w, h = size
    start = time.perf_counter()
    with ShardWriter(path, scan="bench", dataset="bench", width=w, height=h, color_encoding=encoding,
                     jpeg_quality=95) as writer:
        for i, c in enumerate(resized):
            writer.add_frame(frame_id=i, depth=np.ones((h, w), np.float32), K=np.eye(3), cam_to_world=np.eye(4),
                             color=c, **({"color_png": source_png[i]} if source_png else {}))
    ms = 1000 * (time.perf_counter() - start) / len(colours)
    with h5py.File(path, "r") as f:
        ds = f["color"]
        nbytes = sum(len(x) for x in ds) if ds.dtype.kind == "O" else ds.id.get_storage_size()
    with open_shard(path) as shard:
        decoded = [shard.read(i, fields=("color",))["color"] for i in range(len(shard))]
    return decoded, nbytes / len(colours), ms


def _model_input(color: np.ndarray) -> torch.Tensor:
    """(1, 3, h, w) ImageNet-normalised tensor: bilinear resize to the model size, as the release."""
    if color.shape[1::-1] != MODEL_SIZE:
        color = cv2.resize(color, MODEL_SIZE, interpolation=cv2.INTER_LINEAR)
    return normalize_images(torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1)[None].float())


REFINE = True  # False for a checkpoint saved before its RefineNet stage (DepthNet's mean inverse depth then)


def _forward(model: CNMNet, colours: list[np.ndarray], poses: list[np.ndarray], ref: int) -> np.ndarray:
    K = torch.from_numpy(scale_intrinsics(K_NATIVE, (640, 480), MODEL_SIZE)).float()[None]
    src = [ref + 10, ref - 10]
    with torch.no_grad():
        out = model(_model_input(colours[ref]), torch.stack([_model_input(colours[s])[0] for s in src])[None], K,
                    torch.from_numpy(poses[ref]).float()[None],
                    torch.stack([torch.from_numpy(poses[s]).float() for s in src])[None], refine=REFINE)
    return out.idepth[0].numpy()


def _calibrated_model(colours: list[np.ndarray], poses: list[np.ndarray], refs: list[int]) -> tuple[CNMNet, str]:
    checkpoint = os.environ.get("CNMPREP_BENCH_CHECKPOINT")
    if checkpoint:
        global MODEL_SIZE, REFINE
        from cnmnet.official import load_checkpoint

        model, ckpt = load_checkpoint(checkpoint)
        data = ckpt.get("run_config", {}).get("data", {})
        MODEL_SIZE = (int(data.get("width", 256)), int(data.get("height", 192)))
        REFINE = ckpt.get("stage") != "depthnet"
        c = model.config
        return model.eval(), (f"trained checkpoint {checkpoint} (width {c.width}, {c.num_planes} planes, "
                              f"{MODEL_SIZE[0]}x{MODEL_SIZE[1]}, stage {ckpt.get('stage', '?')} step "
                              f"{ckpt.get('stage_step', '?')}" + ("" if REFINE else ": DepthNet only, its mean "
                                                                  "inverse depth over the 2 sources") + ")")
    torch.manual_seed(0)
    model = CNMNet(ModelConfig())
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # cumulative average over the calibration passes
    model.train()
    with torch.no_grad():
        for ref in refs[:2]:
            _forward(model, colours, poses, ref)
    return model.eval(), ("release-structure CNMNet (full width, 64 planes), seed 0, batch norm calibrated on "
                          "these frames (no official weights offline), 256x192")


def run(quick: bool = False) -> str:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    colours, poses, files, label = _frames(50)
    out_dir = Path("bench_out") / "color"
    out_dir.mkdir(parents=True, exist_ok=True)
    refs = list(range(10, 40, 3))[: 3 if quick else 10]
    model, model_label = _calibrated_model(colours, poses, refs)
    rows = ["## Colour storage of a lossless source\n", f"input: {label}; model: {model_label}; 2 sources, "
            f"{len(refs)} windows\n",
            "| storage | bytes / frame | write ms / frame | mean abs colour diff (levels) | max abs d(idepth) 1/m | "
            "mean abs d(idepth) 1/m | mean rel. depth change |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for size in ((640, 480), MODEL_SIZE):  # native, and the model's own input size
        lossless = [cv2.resize(c, size, interpolation=cv2.INTER_AREA) if c.shape[1::-1] != size else c
                    for c in colours]
        base = {ref: _forward(model, lossless, poses, ref) for ref in refs}
        variants = [("jpeg", None), ("png", None), ("raw", None)]
        if files is not None and size == (640, 480):  # what convert stores: the source PNG files, untouched
            variants.insert(2, ("png", files))
        for encoding, source in variants:
            decoded, per_frame, ms = _store(colours, encoding, size, out_dir / f"{encoding}_{size[0]}.h5", source)
            colour_diff = np.mean([np.abs(a.astype(np.int16) - b).mean() for a, b in zip(decoded, lossless)])
            if encoding == "jpeg":
                got = {ref: _forward(model, decoded, poses, ref) for ref in refs}
                d = [np.abs(got[r] - base[r]) for r in refs]
                rel = [np.mean(np.abs(base[r] / got[r] - 1.0)) for r in refs]  # depth = 1 / idepth
                cells = f"{max(x.max() for x in d):.2e} | {np.mean([x.mean() for x in d]):.2e} | {np.mean(rel):.2e}"
            else:
                assert all(np.array_equal(a, b) for a, b in zip(decoded, lossless)), f"{encoding} is not lossless"
                cells = "0 (bit-identical input) | 0 | 0"
            name = f"{encoding} {size[0]}x{size[1]}" + (" (source PNG bytes passed through)" if source else
                                                         " (encoded here)" if encoding == "png" else "")
            rows.append(f"| {name} | {per_frame / 1024:.1f} KiB | {ms:.2f} | "
                        f"{colour_diff:.2f} | {cells} |")
    rows.append("\nEach row is compared with the model run on the lossless colour at the same storage size (640x480 "
                f"rows: resized to {MODEL_SIZE[0]}x{MODEL_SIZE[1]} by the loader, bilinear; {MODEL_SIZE[0]}x"
                f"{MODEL_SIZE[1]} rows: area-shrunk at conversion).")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    print(run())
