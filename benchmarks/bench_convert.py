"""Conversion throughput per dataset layout against the floor of decoding the source images, and shard size.

For each raw layout written by the synthetic scene generator at 640x480 (ScanNet ``.sens``, ScanNet export,
7-Scenes, SUN3D), the same frames are
  * decoded only: every source colour image and depth image of the scan decoded with OpenCV (``.sens``:
    every frame's JPEG and zlib depth stream), nothing else: the floor of any converter;
  * converted by ``convert_scan`` in this process (one core): read, resample, encode, compress, write,
    fsync, rename.
The ratio floor / convert is the share of the conversion spent decoding; ``overhead`` = convert / floor - 1
is what the pipeline adds (target: under 30 %). Bytes per frame compare the shards at 320x256 and at the
native size with the raw files of the scan.
"""

from __future__ import annotations

import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

from cnmprep.convert import ConvertConfig, ScanTask, convert_scan, open_reader
from cnmprep.datasets.scannet import _FRAME_HEADER, read_sens_header
from cnmprep.synth import SynthConfig, generate_sequence, write_layout

LAYOUTS = ("scannet-sens", "scannet", "7scenes", "sun3d")
DATASET_OF = {"scannet-sens": "scannet", "scannet": "scannet", "7scenes": "7scenes", "sun3d": "sun3d"}
FRAMES = 20


def decode_folder_images(scan: Path) -> int:
    """Decode every .png/.jpg under ``scan`` (colour as 8-bit BGR, depth as uint16); returns the count."""
    count = 0
    for path in sorted(scan.rglob("*")):
        if path.suffix.lower() in (".png", ".jpg", ".jpeg"):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise RuntimeError(f"{path}: does not decode")
            count += 1
    return count


def decode_sens(path: Path) -> int:
    """Decode every frame's colour JPEG and zlib depth of a ``.sens`` file; returns the frame count."""
    with open(path, "rb") as fh:
        header = read_sens_header(fh, path)
        count = 0
        for _ in range(header.num_frames):
            *_pose, _t_color, _t_depth, color_bytes, depth_bytes = _FRAME_HEADER.unpack(fh.read(_FRAME_HEADER.size))
            color = cv2.imdecode(np.frombuffer(fh.read(color_bytes), np.uint8), cv2.IMREAD_COLOR)
            depth = np.frombuffer(zlib.decompress(fh.read(depth_bytes)), np.uint16)
            if color is None or depth.size != header.depth_width * header.depth_height:
                raise RuntimeError(f"{path}: frame {count} does not decode")
            count += 1
    return count


def _best_time(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _raw_bytes(scan: Path) -> int:
    if scan.is_file():
        return scan.stat().st_size
    return sum(p.stat().st_size for p in scan.rglob("*") if p.is_file())


def run(quick: bool = False) -> str:
    """Measure every layout; returns a markdown table (title line first)."""
    repeats = 1 if quick else 3
    seq = generate_sequence(SynthConfig(seed=0, num_frames=FRAMES, width=640, height=480))
    rows = []
    size_rows = []
    with tempfile.TemporaryDirectory(prefix="bench_convert_") as tmp:
        tmp = Path(tmp)
        for layout in LAYOUTS:
            scan = Path(write_layout(seq, tmp / "raw" / layout, layout=layout))
            sens = scan if scan.is_file() else None
            floor = _best_time(lambda s=scan, f=sens: decode_sens(f) if f else decode_folder_images(s), repeats)
            probe = ScanTask(source=str(scan), dataset=DATASET_OF[layout], scan="probe", out_dir=str(tmp))
            name = open_reader(probe).name
            results = {}
            for label, size in (("native", None), ("320x256", (320, 256))):
                out = tmp / "shards" / layout / label
                task = ScanTask(source=str(scan), dataset=DATASET_OF[layout], scan=name, out_dir=str(out),
                                config=ConvertConfig(size=size))
                seconds = _best_time(lambda t=task: convert_scan(t), repeats)
                shard = out / f"{name}.h5"
                results[label] = (seconds, shard.stat().st_size / FRAMES)
            convert_s = results["native"][0]
            rows.append(f"| {layout} | {FRAMES / floor:.1f} | {FRAMES / convert_s:.1f} | "
                        f"{FRAMES / results['320x256'][0]:.1f} | {floor / convert_s:.2f} | "
                        f"{100 * (convert_s / floor - 1):+.0f} % |")
            raw = _raw_bytes(scan) / FRAMES
            size_rows.append(f"| {layout} | {raw / 1024:.0f} | {results['native'][1] / 1024:.0f} | "
                             f"{results['320x256'][1] / 1024:.0f} | {results['native'][1] / raw:.2f} | "
                             f"{results['320x256'][1] / raw:.2f} |")
    lines = [
        f"### Conversion throughput, 640x480 synthetic input, {FRAMES} frames, one process (frames/s per core; "
        f"best of {repeats}; shared 2-core machine)",
        "",
        "| layout | decode only (floor) | convert native | convert 320x256 | floor / convert | overhead |",
        "| --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
        "### Bytes per frame (KiB): raw files vs shards (JPEG q95 colour, gzip uint16 depth)",
        "",
        "| layout | raw files | shard native | shard 320x256 | native / raw | 320x256 / raw |",
        "| --- | --- | --- | --- | --- | --- |",
        *size_rows,
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
