"""Conversion throughput per dataset layout against the floor of decoding the source images, and shard size.

For each raw layout written by the synthetic scene generator at 640x480 (ScanNet ``.sens``, ScanNet export,
7-Scenes, SUN3D), the same frames are
  * decoded only: every source colour image and depth image of the scan decoded with OpenCV (``.sens``:
    every frame's JPEG and zlib depth stream), nothing else: the floor of any converter;
  * converted by ``convert_scan`` in this process (one core): read, resample, encode, compress, write,
    fsync, rename.
The dataset reader alone (decode plus parsing, timestamps, checks) is shown in between, and the
"decode + encode" floor adds what any lossless shard writer must do (JPEG of the colour, shuffle + deflate
of the depth; see :func:`encode_frame`) without HDF5 or the pipeline. The ratio
floor / convert is the share of the conversion spent decoding; ``overhead`` = convert / floor - 1 is what the
pipeline adds (target: under 30 %). The real 7-Scenes frames of ``../shared/data`` are measured too when
present. Bytes per frame compare the shards at 320x256 and at the native size with the raw files of the scan.
"""

from __future__ import annotations

import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

from cnmprep.convert import ConvertConfig, ScanTask, convert_scan, open_reader
from cnmprep.datasets.imageio import encode_jpeg
from cnmprep.datasets.scannet import _FRAME_HEADER, read_sens_header
from cnmprep.formats.schema import quantize_depth
from cnmprep.synth import SynthConfig, generate_sequence, write_layout

LAYOUTS = ("scannet-sens", "scannet", "7scenes", "sun3d")
DATASET_OF = {"scannet-sens": "scannet", "scannet": "scannet", "7scenes": "7scenes", "sun3d": "sun3d"}
FRAMES = 20
REAL_SEVENSCENES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "7scenes" / "redkitchen" / "seq-01"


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


def encode_frame(color: np.ndarray, depth: np.ndarray) -> int:
    """What any lossless shard writer must do to a native-size frame, without HDF5: JPEG q95 of the
    colour (at the depth size), and the shard's depth filter (byte shuffle + deflate level 1) of the
    uint16 millimetres."""
    jpeg = encode_jpeg(color, 95)
    stored = quantize_depth(depth)
    shuffled = np.ascontiguousarray(stored.view(np.uint8).reshape(-1, 2).T)
    return len(jpeg) + len(zlib.compress(shuffled.tobytes(), 1))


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


def _measure(label: str, scan: Path, dataset: str, tmp: Path, repeats: int) -> tuple[str, str]:
    """One throughput row and one size row for the scan at ``scan``."""
    reader = open_reader(ScanTask(source=str(scan), dataset=dataset, scan="", out_dir=str(tmp)))
    frames = len(reader)
    floor = _best_time(lambda: decode_sens(scan) if scan.is_file() else decode_folder_images(scan), repeats)
    read = _best_time(lambda: sum(1 for _ in reader.frames()), repeats)
    # the colour a shard stores is at the depth camera's size (ScanNet's 1296x968 is resampled first)
    decoded = [(cv2.resize(f.color, f.depth.shape[::-1], interpolation=cv2.INTER_AREA), f.depth)
               for f in reader.frames()]
    encode = _best_time(lambda: [encode_frame(c, d) for c, d in decoded], repeats)
    results = {}
    for size_label, size in (("native", None), ("320x256", (320, 256))):
        out = tmp / "shards" / label / size_label
        task = ScanTask(source=str(scan), dataset=dataset, scan=reader.name, out_dir=str(out),
                        config=ConvertConfig(size=size))
        seconds = _best_time(lambda t=task: convert_scan(t), repeats)
        results[size_label] = (seconds, (out / f"{reader.name}.h5").stat().st_size / frames)
    convert_s = results["native"][0]
    both = floor + encode
    row = (f"| {label} | {frames} | {frames / floor:.1f} | {frames / both:.1f} | {frames / read:.1f} | "
           f"{frames / convert_s:.1f} | {frames / results['320x256'][0]:.1f} | {floor / convert_s:.2f} | "
           f"{100 * (convert_s / floor - 1):+.0f} % | {100 * (convert_s / both - 1):+.0f} % |")
    raw = _raw_bytes(scan) / frames
    size_row = (f"| {label} | {raw / 1024:.0f} | {results['native'][1] / 1024:.0f} | "
                f"{results['320x256'][1] / 1024:.0f} | {results['native'][1] / raw:.2f} | "
                f"{results['320x256'][1] / raw:.2f} |")
    return row, size_row


def run(quick: bool = False) -> str:
    """Measure every layout (and the real 7-Scenes frames when present); returns markdown tables."""
    repeats = 1 if quick else 3
    seq = generate_sequence(SynthConfig(seed=0, num_frames=FRAMES, width=640, height=480))
    rows, size_rows = [], []
    with tempfile.TemporaryDirectory(prefix="bench_convert_") as tmp:
        tmp = Path(tmp)
        for layout in LAYOUTS:
            scan = Path(write_layout(seq, tmp / "raw" / layout, layout=layout))
            row, size_row = _measure(f"{layout} (synthetic)", scan, DATASET_OF[layout], tmp, repeats)
            rows.append(row)
            size_rows.append(size_row)
        if REAL_SEVENSCENES.is_dir():
            row, size_row = _measure("7scenes (real RedKitchen)", REAL_SEVENSCENES, "7scenes", tmp, repeats)
            rows.append(row)
            size_rows.append(size_row)
    lines = [
        f"### Conversion throughput at 640x480 input, one process (frames/s per core; best of {repeats}; "
        "2-core machine shared with other jobs, so absolute numbers are noisy)",
        "",
        "| source | frames | decode only (floor) | decode + encode floor | dataset reader | convert native "
        "| convert 320x256 | floor / convert | overhead vs decode | overhead vs decode + encode |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
        "### Bytes per frame (KiB): raw files vs shards (JPEG q95 colour, gzip-1 + shuffle uint16 depth)",
        "",
        "| source | raw files | shard native | shard 320x256 | native / raw | 320x256 / raw |",
        "| --- | --- | --- | --- | --- | --- |",
        *size_rows,
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
