"""Cost of the input checks (docs/reliability.md), each against the same work without it, side by side.

- JPEG decode of a ScanNet-size colour frame (1296x968) with libjpeg's warnings captured
  (``decode_color_bytes``) against a bare ``cv2.imdecode`` + colour conversion;
- the checks every frame passes (``ScanReader.checked_frames``: intrinsics, pose, sizes, ids) against
  ``ScanReader.frames`` on a 640x480 ``.sens``;
- the capped, streamed zlib inflation of a depth record against ``zlib.decompress``: time on a real-size
  frame, peak memory on a zlib bomb (400 MiB of zeros in a 64x48 frame's record);
- the shard writer without HDF5's chunk cache (so the free-space check sees the file's size) against the
  default cache;
- the value checks ``open_shard`` runs on 5,000 frames of metadata.
"""

from __future__ import annotations

import tempfile
import time
import tracemalloc
import zlib
from pathlib import Path

import cv2
import h5py
import numpy as np

import cnmprep.formats.writer as shard_writer
from cnmprep.datasets.imageio import decode_color_bytes, depth_to_mm, encode_jpeg
from cnmprep.datasets.scannet import ScanNetReader, SensHeader, _decode_sens_depth, write_sens
from cnmprep.formats.reader import shard_value_problems
from cnmprep.formats.writer import ShardWriter
from cnmprep.synth import SynthConfig, generate_sequence


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _row(what: str, ours: float, base: float, unit: str = "ms") -> str:
    scale = 1e3 if unit == "ms" else 1.0
    return f"| {what} | {ours * scale:.3f} {unit} | {base * scale:.3f} {unit} | {ours / base:.3f} |"


def run(quick: bool = False) -> str:
    repeat = 3 if quick else 7
    rows = []
    seq = generate_sequence(SynthConfig(seed=0, num_frames=4, width=640, height=480))
    jpeg = np.frombuffer(encode_jpeg(seq.render_color_camera(0)), np.uint8)
    n = 20

    def plain():
        for _ in range(n):
            cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def checked():
        for _ in range(n):
            decode_color_bytes(jpeg, "bench")

    rows.append(_row("JPEG 1296x968 decode, warnings captured (per image)", _best(checked, repeat) / n,
                     _best(plain, repeat) / n))

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sens = tmp / "scene0000_00.sens"
        records = [(f.cam_to_world, encode_jpeg(seq.render_color_camera(i % 4)), depth_to_mm(f.depth), i, i)
                   for i, f in enumerate(seq.frames)] * 5
        write_sens(sens, records, K_color=seq.K_color, K_depth=seq.K, color_size=(1296, 968), depth_size=(640, 480))
        reader = ScanNetReader(sens)
        frames = len(reader)
        rows.append(_row(f".sens read with the frame checks (per frame, {frames} frames)",
                         _best(lambda: list(reader.checked_frames()), repeat) / frames,
                         _best(lambda: list(reader.frames()), repeat) / frames))

        header = SensHeader(version=4, sensor_name="", intrinsic_color=np.eye(4), extrinsic_color=np.eye(4),
                            intrinsic_depth=np.eye(4), extrinsic_depth=np.eye(4), color_compression=2,
                            depth_compression=1, color_width=640, color_height=480, depth_width=640,
                            depth_height=480, depth_shift=1000.0, num_frames=1, frames_offset=0)
        record = zlib.compress(depth_to_mm(seq.frames[0].depth).astype("<u2").tobytes(), 1)
        rows.append(_row("zlib depth 640x480, capped stream (per frame)",
                         _best(lambda: [_decode_sens_depth(record, header, sens, 0) for _ in range(n)], repeat) / n,
                         _best(lambda: [np.frombuffer(zlib.decompress(record), "<u2").astype(np.float32) / 1000
                                        for _ in range(n)], repeat) / n))

        small = SensHeader(**{**header.__dict__, "depth_width": 64, "depth_height": 48})
        bomb = zlib.compress(bytes(400 << 20), 9)
        tracemalloc.start()
        try:
            _decode_sens_depth(bomb, small, sens, 0)
        except Exception:  # noqa: BLE001 - the expected refusal
            pass
        capped = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        tracemalloc.start()
        zlib.decompress(bomb)
        unbounded = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        rows.append(f"| zlib bomb ({len(bomb)} bytes -> 400 MiB) into a 64x48 frame, peak traced memory | "
                    f"{capped / 2**20:.2f} MiB | {unbounded / 2**20:.1f} MiB | {capped / unbounded:.4f} |")

        colour = seq.render_color_camera(0)[::2, ::2][:480, :640].copy()
        depth = seq.frames[0].depth

        def write(cache_default: bool, name: str):
            original = shard_writer.h5py.File

            def file(*args, **kwargs):
                if cache_default:
                    kwargs.pop("rdcc_nbytes", None)
                return original(*args, **kwargs)

            shard_writer.h5py.File = file
            try:
                with ShardWriter(tmp / f"{name}.h5", scan=name, dataset="bench", width=640, height=480,
                                 color_encoding="raw") as writer:
                    for i in range(40):
                        writer.add_frame(frame_id=i, depth=depth, K=seq.K, cam_to_world=np.eye(4), color=colour)
            finally:
                shard_writer.h5py.File = original

        rows.append(_row("shard writer, 40 frames 640x480 raw colour, no chunk cache (whole shard)",
                         _best(lambda: write(False, "a"), repeat), _best(lambda: write(True, "b"), repeat), "s"))

    class Meta:
        width, height = 640, 480

        def __init__(self, n):
            self.K = np.tile(seq.K, (n, 1, 1))
            self.cam_to_world = np.tile(np.eye(4), (n, 1, 1))
            self.pose_valid = np.ones(n, bool)
            self.frame_ids = np.arange(n)

        def __len__(self):
            return len(self.frame_ids)

    meta = Meta(5000)
    with h5py.File("bench-meta.h5", "w", driver="core", backing_store=False) as f:  # in memory only
        f["K"], f["cam_to_world"] = meta.K, meta.cam_to_world
        base = _best(lambda: (f["K"][:], f["cam_to_world"][:]), repeat)
    rows.append(_row("open_shard value checks, 5000 frames (vs reading /K and /cam_to_world)",
                     _best(lambda: shard_value_problems(meta), repeat), base))
    head = ("## checks: cost of the input checks\n\n| what | with the check | without | ratio |\n"
            "| --- | --- | --- | --- |\n")
    return head + "\n".join(rows) + "\n"
