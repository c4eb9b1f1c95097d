"""Bad input through `cnmprep convert`, one test per case: one clear line naming the file and the problem,
exit status 1, no partial shard under a final name, the other scans of the run still converted, and the
summary at the end. Raw layouts are written here at 64x48 (ScanNet colour 96x72)."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from cnmprep.cli.main import cli
from cnmprep.datasets.scannet import write_sens
from cnmprep.formats.manifest import load_manifest
from cnmprep.formats.reader import open_shard
from cnmprep.geometry.camera import intrinsics_matrix

W, H = 64, 48
K_DEPTH = intrinsics_matrix(57.8, 57.8, 31.5, 23.5)
K_COLOR = intrinsics_matrix(87.8, 87.8, 47.6, 35.6)  # 96x72 colour camera of the ScanNet layouts


def _images(i: int, size=(W, H)):
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([(xx * 4 + i) % 256, (yy * 5) % 256, np.full_like(xx, 90)], -1).astype(np.uint8)
    depth_mm = (800 + 3 * xx + 2 * yy + i).astype(np.uint16)
    return rgb, depth_mm


def _pose(i: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = [0.01 * i, 0.0, 0.0]
    return pose


def _write_pose(path: Path, pose: np.ndarray) -> None:
    path.write_text("\n".join("\t".join(f"{v:.7e}" for v in row) for row in pose) + "\n")


def write_sevenscenes(folder: Path, n: int = 3) -> Path:
    folder.mkdir(parents=True)
    for i in range(n):
        rgb, mm = _images(i)
        cv2.imwrite(str(folder / f"frame-{i:06d}.color.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / f"frame-{i:06d}.depth.png"), mm)
        _write_pose(folder / f"frame-{i:06d}.pose.txt", _pose(i))
    return folder


def write_sens_file(path: Path, n: int = 3) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)

    def frames():
        for i in range(n):
            rgb, mm = _images(i, (96, 72))
            _, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            yield _pose(i), jpeg.tobytes(), _images(i)[1], 1000 * i, 1000 * i

    write_sens(path, frames(), K_color=K_COLOR, K_depth=K_DEPTH, color_size=(96, 72), depth_size=(W, H))
    return path


def write_scannet_export(folder: Path, n: int = 3) -> Path:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True)
    for name, K in (("intrinsic_color", K_COLOR), ("intrinsic_depth", K_DEPTH)):
        m = np.eye(4)
        m[:3, :3] = K
        np.savetxt(folder / "intrinsic" / f"{name}.txt", m)
    for i in range(n):
        rgb, mm = _images(i, (96, 72))
        cv2.imwrite(str(folder / "color" / f"{i}.jpg"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / "depth" / f"{i}.png"), _images(i)[1])
        np.savetxt(folder / "pose" / f"{i}.txt", _pose(i))
    return folder


@pytest.fixture
def good(tmp_path) -> Path:
    """A healthy 7-Scenes sequence converted alongside every bad one (scan chess_seq-01)."""
    return write_sevenscenes(tmp_path / "7scenes" / "chess" / "seq-01")


def convert(*sources, out, extra=()):
    return CliRunner().invoke(cli, ["convert", *map(str, sources), "-o", str(out), "--workers", "1", *extra])


def assert_fault(result, out: Path, scan: str, file: Path, problem: str, converted=("chess_seq-01",)):
    """Exit 1; exactly one error line for ``scan``, naming ``file`` and matching ``problem``; the other
    scans converted; no partial or temporary shard; the summary printed last-but-one."""
    assert result.exit_code == 1, result.output
    lines = result.output.splitlines()
    errors = [line for line in lines if line.startswith(f"error {scan}: ")]
    assert len(errors) == 1, result.output
    message = errors[0][len(f"error {scan}: "):]
    assert message.startswith(f"{file}: "), message
    assert re.search(problem, message), message
    assert "\n" not in message and "Traceback" not in result.output
    assert f"FAILED {scan}: {message}" in lines
    assert lines[-2] == (f"summary: {len(converted)} written, 0 already complete, 1 failed; "
                         f"{3 * len(converted)} frames written, 0 with invalid poses")
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{s}.h5" for s in converted] + ["manifest.json"])
    for s in converted:
        with open_shard(out / f"{s}.h5") as shard:
            assert len(shard) == 3
    manifest = load_manifest(out)
    assert sorted(manifest["shards"]) == sorted(converted) and message in next(iter(manifest["failures"].values()))


def test_truncated_sens(tmp_path, good):
    sens = write_sens_file(tmp_path / "scannet" / "scene0001_00" / "scene0001_00.sens")
    data = sens.read_bytes()
    sens.write_bytes(data[: len(data) - 300])  # cut inside the last frame
    out = tmp_path / "out"
    assert_fault(convert(sens, good, out=out), out, "scene0001_00", sens, "truncated")


def test_corrupt_sens_depth_stream(tmp_path, good):
    sens = write_sens_file(tmp_path / "scannet" / "scene0002_00" / "scene0002_00.sens")
    data = bytearray(sens.read_bytes())
    data[-40:-20] = b"\x00" * 20  # inside the zlib depth stream of the last frame
    sens.write_bytes(bytes(data))
    out = tmp_path / "out"
    assert_fault(convert(sens, good, out=out), out, "scene0002_00", sens, "depth")


def test_sens_of_another_version(tmp_path, good):
    sens = write_sens_file(tmp_path / "scannet" / "scene0003_00.sens")
    data = bytearray(sens.read_bytes())
    data[0] = 3
    sens.write_bytes(bytes(data))
    out = tmp_path / "out"
    assert_fault(convert(sens, good, out=out), out, "scene0003_00", sens, "version")


def test_png_that_does_not_decode(tmp_path, good):
    seq = write_sevenscenes(tmp_path / "7scenes" / "fire" / "seq-02")
    bad = seq / "frame-000001.color.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    out = tmp_path / "out"
    assert_fault(convert(seq, good, out=out), out, "fire_seq-02", bad, "decode")


def test_jpeg_that_does_not_decode(tmp_path, good):
    scan = write_scannet_export(tmp_path / "scannet" / "scene0004_00")
    bad = scan / "color" / "2.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0" + b"\x13" * 50)
    out = tmp_path / "out"
    assert_fault(convert(scan, good, out=out), out, "scene0004_00", bad, "decode")


def test_missing_pose_file(tmp_path, good):
    seq = write_sevenscenes(tmp_path / "7scenes" / "heads" / "seq-01")
    (seq / "frame-000002.pose.txt").unlink()
    out = tmp_path / "out"
    assert_fault(convert(seq, good, out=out), out, "heads_seq-01", seq / "frame-000002.pose.txt",
                 "pose file is missing")


def test_pose_that_is_not_4x4(tmp_path, good):
    seq = write_sevenscenes(tmp_path / "7scenes" / "office" / "seq-01")
    bad = seq / "frame-000001.pose.txt"
    _write_pose(bad, _pose(1)[:, :3])  # 4x3 (a 3x4 [R|t] is accepted and completed by the reader)
    out = tmp_path / "out"
    assert_fault(convert(seq, good, out=out), out, "office_seq-01", bad, "4x4")


def test_frames_of_mismatched_size(tmp_path, good):
    seq = write_sevenscenes(tmp_path / "7scenes" / "stairs" / "seq-01")
    bad = seq / "frame-000002.depth.png"
    cv2.imwrite(str(bad), _images(2, (32, 24))[1])
    out = tmp_path / "out"
    assert_fault(convert(seq, good, out=out), out, "stairs_seq-01", bad, "32x24")


def test_empty_sequence(tmp_path, good):
    seq = tmp_path / "7scenes" / "pumpkin" / "seq-03"
    seq.mkdir(parents=True)
    out = tmp_path / "out"
    assert_fault(convert(seq, good, out=out), out, "pumpkin_seq-03", seq, "empty sequence")


def test_empty_sens(tmp_path, good):
    sens = write_sens_file(tmp_path / "scannet" / "scene0005_00.sens", n=0)
    out = tmp_path / "out"
    assert_fault(convert(sens, good, out=out), out, "scene0005_00", sens, "empty sequence")


def test_wrong_dataset(tmp_path, good):
    sens = write_sens_file(tmp_path / "scannet" / "scene0006_00.sens")
    out = tmp_path / "out"
    result = convert(good, sens, out=out, extra=["--dataset", "scannet"])
    assert_fault(result, out, str(good), good, "is not a scannet scan.*7scenes", converted=("scene0006_00",))
