"""SimpleRecon layout: export, read back, convert back (identical arrays and JPEG bytes), tuple files, faults."""

from __future__ import annotations

import json
import shutil

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cnmprep.cli.main import cli
from cnmprep.datasets import SimpleReconReader, detect_dataset, find_scans
from cnmprep.datasets.imageio import decode_jpeg, encode_jpeg, read_u16_png
from cnmprep.datasets.simplerecon import metadata_cameras, read_metadata, read_tuples, read_valid_frames, tuple_line
from cnmprep.errors import DatasetError, InputError
from cnmprep.export import MARKER
from cnmprep.formats.reader import open_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.synth import SynthConfig, generate_sequence

W, H = 64, 48


def run(*args):
    extra = ["--workers", "1"] if args[0] in ("export", "convert", "make-windows") and "--workers" not in args else []
    return CliRunner().invoke(cli, [str(a) for a in args] + extra)


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(SynthConfig(seed=3, num_frames=7, width=W, height=H, invalid_pose_frames=(3,)))


def _shard(seq, path, scan="scene0001_00", encoding="jpeg", every=2):
    """A shard of every ``every``-th frame of ``seq`` (ids 0, 2, 4, 6), colour as JPEG bytes or PNG."""
    with ShardWriter(path, scan=scan, dataset="synthetic", width=W, height=H, color_encoding=encoding) as writer:
        for f in seq.frames[::every]:
            colour = {"color_jpeg": encode_jpeg(f.color, 90)} if encoding == "jpeg" else {"color": f.color}
            writer.add_frame(frame_id=f.frame_id, depth=f.depth, K=seq.K, cam_to_world=f.cam_to_world, **colour)
    return path


def test_export_layout_round_trip_exact(seq, tmp_path):
    shard_path = _shard(seq, tmp_path / "shards" / "scene0001_00.h5")
    out = tmp_path / "sr"
    result = run("export", tmp_path / "shards", "-o", out, "--precache")
    assert result.exit_code == 0, result.output
    scan_dir = out / "scans" / "scene0001_00"
    assert detect_dataset(scan_dir) == "simplerecon"
    sensor = scan_dir / "sensor_data"
    names = sorted(p.name for p in sensor.iterdir())
    assert names[:6] == ["frame-000000.color.512.png", "frame-000000.color.640.png", "frame-000000.color.jpg",
                         "frame-000000.depth.256.png", "frame-000000.depth.png", "frame-000000.pose.txt"]
    assert len(names) == 4 * 6
    meta = read_metadata(scan_dir / "scene0001_00.txt")
    assert meta["colorWidth"] == meta["depthWidth"] == str(W) and meta["numColorFrames"] == "7"  # id range 0..6
    K_color, color_size, K_depth, depth_size = metadata_cameras(meta, scan_dir / "scene0001_00.txt")
    np.testing.assert_array_equal(K_color, seq.K)
    np.testing.assert_array_equal(K_depth, seq.K)
    assert color_size == depth_size == (W, H)
    for name in ("intrinsic_depth.txt", "intrinsic_color.txt"):  # where SimpleRecon's loader reads the camera
        full = np.genfromtxt(scan_dir / "intrinsic" / name)  # as its loader does: a 4x4 matrix it inverts
        assert full.shape == (4, 4)
        np.testing.assert_array_equal(full[:3, :3], seq.K)
        np.testing.assert_array_equal(full[3], [0, 0, 0, 1])
        np.linalg.inv(full)
    marker = scan_dir / ".cnmprep-export.json"  # an export of the previous layout (no intrinsic/) is redone
    record = json.loads(marker.read_text())
    record["settings"].pop("layout_version")
    marker.write_text(json.dumps(record))
    shutil.rmtree(scan_dir / "intrinsic")
    assert run("export", tmp_path / "shards", "-o", out, "--precache").exit_code == 0
    assert (scan_dir / "intrinsic" / "intrinsic_depth.txt").is_file()
    # valid frames: 0, 2, 6 (4 has no... 3 is the lost pose, not exported); distance in ids to the previous one
    assert read_valid_frames(scan_dir / "valid_frames.txt") == [("scene0001_00", 0, 0), ("scene0001_00", 2, 1),
                                                               ("scene0001_00", 4, 1), ("scene0001_00", 6, 1)]
    assert cv2.imread(str(sensor / "frame-000002.color.512.png")).shape == (384, 512, 3)
    assert read_u16_png(sensor / "frame-000002.depth.256.png").shape == (192, 256)
    with open_shard(shard_path) as shard:
        frames = list(SimpleReconReader(scan_dir).frames())
        assert [f.frame_id for f in frames] == shard.frame_ids.tolist() == [0, 2, 4, 6]
        for i, frame in enumerate(frames):
            stored = shard[i]
            assert frame.color_jpeg == shard.color_jpeg(i)  # the stored JPEG bytes, byte for byte
            np.testing.assert_array_equal(frame.color, stored["color"])
            np.testing.assert_array_equal(frame.depth, stored["depth"])
            np.testing.assert_array_equal(frame.cam_to_world, stored["pose"])
            np.testing.assert_array_equal(frame.K_depth, stored["K"])
    # and back into shards: the same arrays, the same JPEG bytes (no decode/encode cycle on the way)
    back = tmp_path / "back"
    result = run("convert", out, "-o", back, "--dataset", "simplerecon", "--workers", "1")
    assert result.exit_code == 0, result.output
    with open_shard(shard_path) as a, open_shard(back / "scene0001_00.h5") as b:
        assert b.dataset == "simplerecon" and b.color_encoding == "jpeg" and len(a) == len(b)
        np.testing.assert_array_equal(a.frame_ids, b.frame_ids)
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.cam_to_world[a.pose_valid], b.cam_to_world[b.pose_valid])
        for i in range(len(a)):
            assert a.color_jpeg(i) == b.color_jpeg(i)
            np.testing.assert_array_equal(a[i]["depth"], b[i]["depth"])


def test_export_resumes_overwrites_and_lossless_shards(seq, tmp_path):
    _shard(seq, tmp_path / "shards" / "scene0002_00.h5", scan="scene0002_00", encoding="png", every=1)
    out = tmp_path / "sr"
    assert run("export", tmp_path / "shards", "-o", out, "--subfolder", "scans_test").exit_code == 0
    scan_dir = out / "scans_test" / "scene0002_00"
    marker = json.loads((scan_dir / MARKER).read_text())
    assert marker["frames"] == 7 and marker["settings"]["config"]["subfolder"] == "scans_test"
    jpg = scan_dir / "sensor_data" / "frame-000001.color.jpg"
    decoded = cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(decoded, decode_jpeg(encode_jpeg(seq.frames[1].color, 95)))  # JPEG 95 of it
    mtime = jpg.stat().st_mtime_ns
    result = run("export", tmp_path / "shards", "-o", out, "--subfolder", "scans_test")
    assert result.exit_code == 0 and "skip scene0002_00" in result.output and jpg.stat().st_mtime_ns == mtime
    result = run("export", tmp_path / "shards", "-o", out, "--subfolder", "scans_test", "--overwrite")
    assert result.exit_code == 0 and "ok scene0002_00" in result.output
    assert not [p for p in scan_dir.parent.iterdir() if p.name.startswith(".")]  # no temporary left
    lost = (scan_dir / "sensor_data" / "frame-000003.pose.txt").read_text().split()
    assert lost == ["-inf"] * 16  # the lost pose, as ScanNet writes it
    assert [v[1] for v in read_valid_frames(scan_dir / "valid_frames.txt")] == [0, 1, 2, 4, 5, 6]
    assert read_valid_frames(scan_dir / "valid_frames.txt")[3] == ("scene0002_00", 4, 1)


def test_tuples_from_windows_and_read_back(seq, tmp_path):
    _shard(seq, tmp_path / "shards" / "scene0001_00.h5", every=1)
    windows = tmp_path / "w" / "test_eight_view_deepvmvs.jsonl"
    result = run("make-windows", tmp_path / "shards", "-o", windows, "--interval", "1", "--views", "3",
                 "--workers", "1")
    assert result.exit_code == 0, result.output
    records = [json.loads(x) for x in windows.read_text().splitlines()[1:]]
    # add a window of a scan that is not exported: skipped and counted
    with open(windows, "a") as fh:
        fh.write(json.dumps({**records[0], "scan": "scene9999_00"}) + "\n")
    out = tmp_path / "sr"
    result = run("export", tmp_path / "shards", "-o", out, "--windows", windows)
    assert result.exit_code == 0, result.output
    assert "1 of 1 scans not exported skipped" in result.output
    tuples_path = out / "tuples" / "test_eight_view_deepvmvs.txt"
    lines = tuples_path.read_text().splitlines()
    assert lines[0].split(" ")[0] == "scene0001_00" and len(lines[0].split(" ")[1]) == 6  # %06d ids
    tuples = read_tuples(tuples_path)
    assert len(tuples) == len(records)
    for (scan, ids), record in zip(tuples, records):
        assert scan == record["scan"] and ids[0] == record["ref"]
        assert sorted(ids[1:]) == sorted(record["sources"])
        order = sorted(range(len(record["sources"])), key=lambda k: (record["motion"][k], k))
        assert ids[1:] == [record["sources"][k] for k in order]  # by pose distance to the reference
    with pytest.raises(InputError, match="is not allowed"):
        tuple_line("../x", [1, 2])
    bad = tmp_path / "bad.txt"
    bad.write_text("scene0001_00 000001\n")
    with pytest.raises(DatasetError, match="line 1: expected 'scan ref_id source_id...'"):
        read_tuples(bad)
    bad.write_text("../../etc 000001 000002\n")
    with pytest.raises(DatasetError, match="is not allowed"):
        read_tuples(bad)


def test_reader_of_scannet_prepared_layout(tmp_path):
    """A scan prepared by SimpleRecon's own scripts: 1296x968 colour, 640x480 depth, two cameras."""
    scan_dir = tmp_path / "scans" / "scene0707_00"
    sensor = scan_dir / "sensor_data"
    sensor.mkdir(parents=True)
    (scan_dir / "scene0707_00.txt").write_text(
        "colorHeight = 968\ncolorToDepthExtrinsics = 0.999263 -0.010031 0.037048 -0.038549 0.008151 0.999083 "
        "0.041876 -0.001458 -0.037519 -0.041455 0.998436 -0.013179 0 0 0 1\ncolorWidth = 1296\n"
        "depthHeight = 480\ndepthWidth = 640\nfx_color = 1170.187988\nfx_depth = 570.924255\n"
        "fy_color = 1170.187988\nfy_depth = 570.924316\nmx_color = 647.750000\nmx_depth = 319.500000\n"
        "my_color = 483.750000\nmy_depth = 239.500000\nnumColorFrames = 2\nnumDepthFrames = 2\n"
        "numIMUmeasurements = 10\n")
    rng = np.random.default_rng(0)
    for fid in (0, 1):
        cv2.imwrite(str(sensor / f"frame-{fid:06d}.color.jpg"), rng.integers(0, 255, (968, 1296, 3), np.uint8))
        cv2.imwrite(str(sensor / f"frame-{fid:06d}.depth.png"), np.full((480, 640), 1500 + fid, np.uint16))
        (sensor / f"frame-{fid:06d}.pose.txt").write_text(
            "-0.384739 0.271466 -0.882203 4.98152\n0.921157 0.0521417 -0.385682 1.46821\n"
            "-0.0587002 -0.961035 -0.270124 1.51837\n0 0 0 1\n" if fid == 0 else "nan nan nan nan\n" * 4)
    (reader,) = find_scans(tmp_path, dataset="simplerecon")
    assert reader.name == "scene0707_00" and len(reader) == 2
    f0, f1 = reader.frames()
    np.testing.assert_array_equal(f0.K_color, [[1170.187988, 0, 647.75], [0, 1170.187988, 483.75], [0, 0, 1]])
    np.testing.assert_array_equal(f0.K_depth, [[570.924255, 0, 319.5], [0, 570.924316, 239.5], [0, 0, 1]])
    assert f0.depth[0, 0] == np.float32(1.5) and f1.depth[0, 0] == np.float32(1.501)
    assert f0.pose_valid and not f1.pose_valid
    np.testing.assert_array_equal(f0.cam_to_world[:3, 3], [4.98152, 1.46821, 1.51837])
    out = tmp_path / "shards"
    result = run("convert", tmp_path, "-o", out, "--dataset", "simplerecon", "--workers", "1")
    assert result.exit_code == 0, result.output
    with open_shard(out / "scene0707_00.h5") as shard:  # colour resampled into the depth camera: re-encoded
        assert (shard.width, shard.height) == (640, 480) and shard.color_encoding == "jpeg"
        assert shard.pose_valid.tolist() == [True, False]
    (scan_dir / "scene0707_00.txt").write_text("colorHeight = 968\nfx_color = nan\n")
    with pytest.raises(DatasetError, match=r"scene0707_00.txt: has no 'colorWidth' line"):
        next(SimpleReconReader(scan_dir).frames())


def test_export_faults_named(seq, tmp_path):
    _shard(seq, tmp_path / "shards" / "scene0001_00.h5")
    (tmp_path / "shards" / "broken.h5").write_bytes(b"not hdf5")
    out = tmp_path / "sr"
    result = run("export", tmp_path / "shards", "-o", out)
    assert result.exit_code == 1
    assert "error broken" in result.output and "ok scene0001_00" in result.output
    assert (out / "scans" / "scene0001_00" / "valid_frames.txt").is_file()
    weird = tmp_path / "weird"
    _shard(seq, weird / "w.h5")
    with h5py.File(weird / "w.h5", "r+") as f:  # a hostile name the writer would refuse
        f.attrs["scan"] = "../evil"
    result = run("export", weird, "-o", tmp_path / "sr2")
    assert result.exit_code == 1 and "is not allowed" in result.output
    assert not (tmp_path / "evil").exists()
    result = run("export", tmp_path / "shards", "-o", out, "--tuples-name", "x")
    assert result.exit_code == 2 and "--tuples-name needs --windows" in result.output


def test_export_on_two_dask_workers(seq, tmp_path):
    for scan in ("scene0003_00", "scene0004_00"):
        _shard(seq, tmp_path / "shards" / f"{scan}.h5", scan=scan)
    result = run("export", tmp_path / "shards", "-o", tmp_path / "sr", "--workers", "2")
    assert result.exit_code == 0, result.output
    assert "dashboard http://127.0.0.1:" in result.output
    for scan in ("scene0003_00", "scene0004_00"):
        assert len(list((tmp_path / "sr" / "scans" / scan / "sensor_data").glob("*.color.jpg"))) == 4


def test_export_removes_the_folders_of_killed_exports(seq, tmp_path):
    """The temporary and set-aside folders of an export killed on this host are removed by the next export of
    that scan; those of a running export (this process's) are left alone."""
    import os
    import socket

    _shard(seq, tmp_path / "shards" / "scene0001_00.h5")
    scans = tmp_path / "sr" / "scans"
    host = socket.gethostname()
    dead = 2 ** 22 + 12345  # above any pid a Linux kernel hands out by default
    stale = [scans / f".scene0001_00.{host}.{dead}.tmp", scans / f".scene0001_00.{host}.{dead}.old"]
    alive = scans / f".scene0001_00.{host}.{os.getppid()}.tmp"
    for folder in (*stale, alive):
        (folder / "sensor_data").mkdir(parents=True)
    assert run("export", tmp_path / "shards", "-o", tmp_path / "sr").exit_code == 0
    assert not any(p.exists() for p in stale) and alive.is_dir()
    assert (scans / "scene0001_00" / "valid_frames.txt").is_file()
