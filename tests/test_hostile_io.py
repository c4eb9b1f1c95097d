"""Hostile input, classes 5-7: read-only and full output folders, concurrent writers, oversized inputs,
unexpected failures and temporary files left by killed runs."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
from hostile_helpers import assert_one_line_error, cnmnet_cli, cnmprep_cli, good_shard, run

from cnmprep.datasets.imageio import decode_color_bytes, encode_jpeg, read_u16_png
from cnmprep.datasets.scannet import iter_sens, write_sens
from cnmprep.errors import DatasetError, LockError
from cnmprep.formats.manifest import load_manifest, write_manifest
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.locking import OutputLock, lock_path_for
from cnmprep.synth import SynthConfig, generate_sequence, write_layout

ROOT = Path(__file__).resolve().parents[1]


def _mount_tmpfs(path: Path, size: str, read_only: bool = False) -> None:
    path.mkdir(parents=True, exist_ok=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                      capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root and mount)")
    if read_only and subprocess.run(["mount", "-o", "remount,ro", str(path)], capture_output=True).returncode:
        subprocess.run(["umount", str(path)])
        pytest.skip("cannot remount a tmpfs read-only here")


@pytest.fixture
def read_only_dir(tmp_path):
    path = tmp_path / "ro"
    _mount_tmpfs(path, "1m", read_only=True)
    yield path
    subprocess.run(["umount", str(path)])


@pytest.fixture(scope="module")
def raw_scan(tmp_path_factory):
    seq = generate_sequence(SynthConfig(seed=5, num_frames=12, width=160, height=120, color_width=160,
                                        color_height=120))
    return write_layout(seq, tmp_path_factory.mktemp("raw"), "scannet-sens")


@pytest.fixture(scope="module")
def big_scan(tmp_path_factory):
    seq = generate_sequence(SynthConfig(seed=5, num_frames=40, width=320, height=240, color_width=320,
                                        color_height=240))
    return write_layout(seq, tmp_path_factory.mktemp("big"), "scannet-sens")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_data import write_toy_dataset

    return write_toy_dataset(tmp_path_factory.mktemp("toy"), scans=2, frames=5)


@pytest.fixture(scope="module")
def checkpoint(toy, tmp_path_factory):
    from test_train import small_config

    from cnmnet.train import train

    return train(small_config(toy, tmp_path_factory.mktemp("run") / "run", "train.max_steps=1")) / "joint.pt"


def test_every_command_on_a_read_only_output_folder_is_one_line(read_only_dir, raw_scan, toy, checkpoint, tmp_path):
    shard = good_shard(tmp_path / "in" / "room.h5", frames=3, with_cnm=True)
    out = read_only_dir / "out"
    commands = {
        "convert": (cnmprep_cli, ["convert", str(raw_scan), "-o", str(out), "--workers", "1"]),
        "build-cnm": (cnmprep_cli, ["build-cnm", str(shard), "-o", str(out), "--workers", "1"]),
        "qa": (cnmprep_cli, ["qa", str(shard), "-o", str(out)]),
        "make-windows": (cnmprep_cli, ["make-windows", str(shard.parent), "-o", str(out / "w.jsonl"), "--workers",
                                       "1"]),
        "train": (cnmnet_cli, ["train", "--preset", "demo", "--train-windows", str(toy), "-o", str(out)]),
        "infer": (cnmnet_cli, ["infer", "--checkpoint", str(checkpoint), "--windows", str(toy), "-o",
                               str(out / "p.h5")]),
        "evaluate": (cnmnet_cli, ["evaluate", "--checkpoint", str(checkpoint), "--windows", str(toy), "-o",
                                  str(out), "--max-windows", "1", "--no-normals"]),
    }
    for name, (cli, args) in commands.items():
        res = run(cli, args)
        assert_one_line_error(res, str(read_only_dir), "read-only file system")
        assert "internal error" not in res.output, (name, res.output)


@pytest.mark.parametrize("room", ["none", "half a shard"])
def test_a_full_disk_fails_the_scan_in_one_line_and_leaves_no_temporary_file(tmp_path, big_scan, room):
    from cnmprep.files import FREE_SPACE_MARGIN

    cmd = [sys.executable, "-m", "cnmprep.cli.main", "convert", str(big_scan), "--workers", "1", "--color", "raw"]
    subprocess.run([*cmd, "-o", str(tmp_path / "probe")], check=True, capture_output=True, cwd=ROOT)
    shard_bytes = next((tmp_path / "probe").glob("*.h5")).stat().st_size
    frame_bound = 320 * 240 * 5 + 4096
    assert shard_bytes > 2 * (FREE_SPACE_MARGIN + frame_bound)  # so that half a shard does fail mid-scan
    size = 64 << 10 if room == "none" else FREE_SPACE_MARGIN + frame_bound + shard_bytes // 2
    disk = tmp_path / "full"
    _mount_tmpfs(disk, str(size // 4096 * 4096))
    try:
        out = disk / "shards"
        proc = subprocess.run([*cmd, "-o", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)
        text = proc.stdout + proc.stderr
        assert proc.returncode == 1, text  # not 139 / -11 (HDF5 crashing on the full disk)
        assert "No space left on device" in text and "Traceback" not in text, text
        if room != "none":  # it failed mid-scan, after frames had been written
            assert re.search(r"frame [1-9]\d* may need", text), text
        assert not [p.name for p in out.rglob(".*") if p.is_file()], list(out.rglob("*"))  # no temp, no lock
        assert not list(out.glob("*.h5"))
        load_manifest(out)  # whatever the manifest says, it is whole JSON
    finally:
        subprocess.run(["umount", str(disk)])


def test_a_second_writer_refuses_while_the_first_is_alive(tmp_path, raw_scan):
    out = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out.mkdir()
        lock_path_for(out).write_text(json.dumps({"host": socket.gethostname(), "pid": holder.pid,
                                                  "command": "cnmprep convert", "started": "now"}))
        res = run(cnmprep_cli, ["convert", str(raw_scan), "-o", str(out), "--workers", "1"])
        assert_one_line_error(res, f"{out}: another writer is using it: cnmprep convert (pid {holder.pid}")
        assert not list(out.glob("*.h5"))
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone: its lock is stale and the next run takes it over
    res = run(cnmprep_cli, ["convert", str(raw_scan), "-o", str(out), "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert not lock_path_for(out).exists() and len(list(out.glob("*.h5"))) == 1


def test_two_concurrent_converts_into_one_folder_leave_a_consistent_manifest(tmp_path, raw_scan):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cnmprep.cli.main", "convert", str(raw_scan), "-o", str(out), "--workers", "1"]
    procs = [subprocess.Popen([*cmd, "--size", size], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              cwd=ROOT) for size in ("160x120", "80x60")]
    outputs = [p.communicate(timeout=300)[0] for p in procs]
    codes = sorted(p.returncode for p in procs)
    verify = run(cnmprep_cli, ["verify", str(out)])
    assert verify.exit_code == 0, (outputs, verify.output)
    # one of them wrote the shard; the other refused: the lock when they overlapped, else the settings of
    # the first (a shard made with another --size is never silently replaced)
    assert codes == [0, 1], outputs
    refused = outputs[[p.returncode for p in procs].index(1)]
    assert "another writer is using it" in refused or "already converted with settings" in refused, refused


def test_the_lock_waits_for_a_live_holder_when_asked(tmp_path):
    first = OutputLock(tmp_path / "o", "first").acquire()
    with pytest.raises(LockError, match="another writer is using it: first"):
        OutputLock(tmp_path / "o", "second", wait=0.3, poll=0.05).acquire()
    first.release()
    with OutputLock(tmp_path / "o", "second"):
        assert lock_path_for(tmp_path / "o").is_file()
    assert not lock_path_for(tmp_path / "o").exists()


def test_an_unexpected_failure_prints_internal_error_and_a_traceback_file(tmp_path, monkeypatch):
    import cnmprep.cli.info as info

    monkeypatch.setenv("CNMPREP_TRACEBACK_DIR", str(tmp_path / "tb"))

    def boom(shard):
        return [1 / 0]

    monkeypatch.setattr(info, "describe_shard", boom)
    res = run(cnmprep_cli, ["info", str(good_shard(tmp_path / "room.h5"))])
    assert res.exit_code == 1 and "Traceback" not in res.output
    line = res.output.strip().splitlines()[-1]
    assert line.startswith("Error: internal error: ZeroDivisionError: division by zero (traceback in "), line
    (file,) = (tmp_path / "tb").glob("cnmprep-internal-error-*.txt")
    assert "Traceback" in file.read_text() and "ZeroDivisionError" in file.read_text()


def test_size_is_bounded_before_anything_is_allocated(raw_scan, tmp_path):
    res = run(cnmprep_cli, ["convert", str(raw_scan), "-o", str(tmp_path / "o"), "--size", "40000x30000"])
    assert res.exit_code == 2 and "40000x30000 is above the limit of 8192 pixels per side" in res.output
    assert not (tmp_path / "o").exists()


def _png_header(width: int, height: int) -> bytes:
    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([16, 0, 0, 0, 0])
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + len(ihdr).to_bytes(4, "big") + chunk + zlib.crc32(chunk).to_bytes(4, "big")


def test_a_huge_png_or_jpeg_is_refused_from_its_header(tmp_path):
    png = tmp_path / "huge.png"
    png.write_bytes(_png_header(20000, 20000) + b"\x00" * 64)
    with pytest.raises(DatasetError, match=r"huge.png: depth image is 20000x20000 pixels, above the limit"):
        read_u16_png(png)
    jpeg = bytearray(encode_jpeg(np.zeros((8, 8, 3), np.uint8)))
    sof = jpeg.index(b"\xff\xc0")
    jpeg[sof + 5:sof + 9] = (30000).to_bytes(2, "big") + (30000).to_bytes(2, "big")
    with pytest.raises(DatasetError, match=r"src: colour image is 30000x30000 pixels, above the limit"):
        decode_color_bytes(bytes(jpeg), "src")


def test_a_zlib_bomb_in_a_sens_is_stopped_at_the_frame_size(tmp_path):
    K = intrinsics_matrix(60.0, 60.0, 31.5, 23.5)
    path = tmp_path / "bomb.sens"
    depth = np.full((48, 64), 1000, np.uint16)
    write_sens(path, [(np.eye(4), encode_jpeg(np.zeros((48, 64, 3), np.uint8)), depth, 0, 0)], K_color=K, K_depth=K,
               color_size=(64, 48), depth_size=(64, 48))
    data = path.read_bytes()
    good = zlib.compress(depth.tobytes(), 1)
    bomb = zlib.compress(bytes(400 << 20), 9)  # 400 MB of zeros in ~400 KB
    at = data.index(good)
    header_at = at - len(encode_jpeg(np.zeros((48, 64, 3), np.uint8))) - 8
    patched = data[:header_at] + len(bomb).to_bytes(8, "little") + data[header_at + 8:at] + bomb
    path.write_bytes(patched)
    tracemalloc.start()
    with pytest.raises(DatasetError, match=r"frame 0: depth stream inflates to more than the 6144 bytes"):
        list(iter_sens(path))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 16 << 20, peak  # far below the 400 MB the stream would give


def test_an_absurd_sens_header_is_refused_before_allocation(tmp_path):
    K = intrinsics_matrix(60.0, 60.0, 31.5, 23.5)
    path = tmp_path / "wide.sens"
    write_sens(path, [], K_color=K, K_depth=K, color_size=(100000, 100000), depth_size=(64, 48))
    with pytest.raises(DatasetError, match=r"the header's colour image is 100000x100000 pixels"):
        list(iter_sens(path))


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_temporaries_of_killed_runs_are_cleaned_by_the_next_run(tmp_path):
    from cnmnet.model import CNMNet, ModelConfig
    from cnmnet.official import save_checkpoint

    host, pid = socket.gethostname(), _dead_pid()
    stale_manifest = tmp_path / f".manifest.json.{host}.{pid}.tmp"
    stale_manifest.write_text("{")
    stale_ckpt = tmp_path / f".last.pt.{host}.{pid}.tmp"
    stale_ckpt.write_bytes(b"")
    write_manifest(tmp_path, {})
    config = ModelConfig(width=0.125, num_planes=8)
    save_checkpoint(tmp_path / "last.pt", CNMNet(config), config)
    assert not stale_manifest.exists() and not stale_ckpt.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
