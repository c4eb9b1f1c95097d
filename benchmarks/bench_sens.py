"""Peak memory of reading a ScanNet ``.sens`` file: the streaming reader against reading the file whole.

Two files of real ScanNet frame sizes (colour 1296x968 JPEG, depth 640x480 zlib), 20 and 80 frames, written
from synthetic frames. The streaming reader (``ScanNetReader.frames``) should stay flat in the file size;
the baseline (``Path.read_bytes`` then decoding every frame from memory) grows with it.
"""

from __future__ import annotations

import io
import tempfile
import time
import tracemalloc
from pathlib import Path

from cnmprep.datasets.imageio import depth_to_mm, encode_jpeg
from cnmprep.datasets.scannet import (
    _FRAME_HEADER,
    ScanNetReader,
    _decode_sens_color,
    _decode_sens_depth,
    read_sens_header,
    write_sens,
)
from cnmprep.synth import SynthConfig, generate_sequence

SIZES = (20, 80)
UNIQUE_FRAMES = 4  # rendered frames, repeated to fill the files (decoding cost is the same)


def _write_files(folder: Path) -> dict[int, Path]:
    seq = generate_sequence(SynthConfig(seed=0, num_frames=UNIQUE_FRAMES, width=640, height=480))
    encoded = [(f.cam_to_world, encode_jpeg(seq.render_color_camera(i)), depth_to_mm(f.depth))
               for i, f in enumerate(seq.frames)]
    paths = {}
    for count in SIZES:
        path = folder / f"scene{count:04d}_00.sens"
        records = ((*encoded[i % UNIQUE_FRAMES], i * 33333, i * 33333) for i in range(count))
        write_sens(path, records, K_color=seq.K_color, K_depth=seq.K, color_size=(1296, 968), depth_size=(640, 480))
        paths[count] = path
    return paths


def _stream(path: Path) -> int:
    checksum = 0
    for frame in ScanNetReader(path).frames():
        checksum += int(frame.depth.shape[0]) + int(frame.color[0, 0, 0])
    return checksum


def _whole_file(path: Path) -> int:
    data = path.read_bytes()
    fh = io.BytesIO(data)
    header = read_sens_header(fh, path)
    offset = header.frames_offset
    checksum = 0
    for index in range(header.num_frames):
        values = _FRAME_HEADER.unpack_from(data, offset)
        color_bytes, depth_bytes = values[18], values[19]
        offset += _FRAME_HEADER.size
        color = _decode_sens_color(data[offset:offset + color_bytes], header, path, index)
        offset += color_bytes
        depth = _decode_sens_depth(data[offset:offset + depth_bytes], header, path, index)
        offset += depth_bytes
        checksum += int(depth.shape[0]) + int(color[0, 0, 0])
    return checksum


def _measure(fn, path: Path, repeats: int) -> tuple[float, float]:
    """(peak traced MiB, seconds per call: the best of ``repeats``)."""
    tracemalloc.start()
    fn(path)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn(path)
        best = min(best, time.perf_counter() - start)
    return peak / 2**20, best


def run(quick: bool = False) -> str:
    """Markdown table: peak memory of streaming vs whole-file reading at two file sizes, with ratios."""
    repeats = 1 if quick else 3
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        paths = _write_files(Path(tmp))
        for count, path in paths.items():
            size_mib = path.stat().st_size / 2**20
            stream_peak, stream_s = _measure(_stream, path, repeats)
            whole_peak, whole_s = _measure(_whole_file, path, repeats)
            assert _stream(path) == _whole_file(path)
            rows.append((count, size_mib, stream_peak, whole_peak, stream_s / count * 1e3, whole_s / count * 1e3))
    lines = ["### .sens reading: peak memory (tracemalloc), streaming reader vs whole file in memory",
             "",
             "| frames | file MiB | streaming peak MiB | whole-file peak MiB | whole / streaming | "
             "streaming ms/frame | whole-file ms/frame |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for count, size, sp, wp, sms, wms in rows:
        lines.append(f"| {count} | {size:.1f} | {sp:.1f} | {wp:.1f} | {wp / sp:.1f}x | {sms:.1f} | {wms:.1f} |")
    growth_stream = rows[1][2] / rows[0][2]
    growth_whole = rows[1][3] / rows[0][3]
    lines += ["", f"Peak growth from {SIZES[0]} to {SIZES[1]} frames: streaming {growth_stream:.2f}x, "
              f"whole file {growth_whole:.2f}x (colour 1296x968 JPEG, depth 640x480 zlib)."]
    return "\n".join(lines)


if __name__ == "__main__":
    print(run())
