"""The shard format: round trips of every field, atomic writes, verification, the manifest."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import subprocess
import sys

import h5py
import numpy as np
import pytest

from cnmprep.errors import InputError, ShardError
from cnmprep.files import file_sha256, stale_temporaries, temporary_path
from cnmprep.formats.manifest import list_shards, load_manifest, manifest_entry, shard_is_done, write_manifest
from cnmprep.formats.reader import open_shard
from cnmprep.formats.record import ShardFrame
from cnmprep.formats.schema import DEPTH_SCALE, FORMAT_NAME, FORMAT_VERSION, depth_to_metres, quantize_depth
from cnmprep.formats.verify import verify_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.cnm import combine_normals

H, W = 16, 24


def _pose(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[:3, 3] = [t, -2 * t, 0.5]
    return pose


def _frame(i: int) -> dict:
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (500 + xx + 7 * yy + 13 * i).astype(np.float32) / np.float32(1000)  # whole millimetres
    depth[0, :3] = 0.0
    color = np.stack([xx * 8 + i, yy * 12, np.full_like(xx, 100)], axis=-1).astype(np.uint8)
    K = np.array([[20.0 + i, 0, 11.5], [0, 21.0, 7.5], [0, 0, 1]])
    return {"frame_id": 10 * i, "depth": depth, "color": color, "K": K, "cam_to_world": _pose(0.1 * i),
            "timestamp": 1.5 * i}


def _write(path, n=3, encoding="jpeg", invalid=(1,), **kwargs) -> list[dict]:
    frames = [_frame(i) for i in range(n)]
    for i in invalid:
        frames[i]["cam_to_world"] = np.full((4, 4), -np.inf) if i % 2 else np.full((4, 4), np.nan)
    with ShardWriter(path, scan="scan_a", dataset="7scenes", source="/data/a", width=W, height=H,
                     config={"every": 1, "size": None}, color_encoding=encoding, **kwargs) as writer:
        for f in frames:
            writer.add_frame(**f)
    return frames


@pytest.mark.parametrize("encoding", ["raw", "jpeg"])
def test_round_trip_every_field(tmp_path, encoding):
    path = tmp_path / "scan_a.h5"
    frames = _write(path, encoding=encoding)
    with open_shard(path) as shard:
        assert (shard.scan, shard.dataset, shard.source) == ("scan_a", "7scenes", "/data/a")
        assert (shard.width, shard.height, len(shard), shard.color_encoding) == (W, H, 3, encoding)
        assert shard.frame_ids.tolist() == [0, 10, 20]
        assert shard.timestamps.tolist() == [0.0, 1.5, 3.0]
        assert shard.pose_valid.tolist() == [True, False, True]
        assert shard.config == {"every": 1, "size": None}
        assert shard.cnm_config is None and not shard.has_cnm
        for i, src in enumerate(frames):
            got = shard[i]
            assert got["frame_id"] == src["frame_id"] and got["timestamp"] == src["timestamp"]
            np.testing.assert_array_equal(got["depth"], src["depth"])  # lossless at millimetres
            assert got["depth"].dtype == np.float32 and got["depth"][0, 0] == 0.0
            np.testing.assert_array_equal(got["K"], src["K"])
            if i == 1:
                assert np.isnan(got["pose"]).all() and not got["pose_valid"]  # -inf stored as NaN
            else:
                np.testing.assert_array_equal(got["pose"], src["cam_to_world"])
            assert got["color"].dtype == np.uint8 and got["color"].shape == (H, W, 3)
            if encoding == "raw":
                np.testing.assert_array_equal(got["color"], src["color"])
            else:
                assert np.abs(got["color"].astype(int) - src["color"]).mean() < 4
        assert shard.index_of(20) == 2
        with pytest.raises(ShardError, match="no CNM fields"):
            shard.read(0, fields=["cnm"])
    with h5py.File(path, "r") as f:
        a = f.attrs
        assert a["format"] == FORMAT_NAME and a["format_version"] == FORMAT_VERSION
        assert a["depth_units"] == "m" and a["depth_scale"] == DEPTH_SCALE and bool(a["complete"])
        assert a["num_frames"] == 3 and json.loads(a["config"]) == {"every": 1, "size": None}
        assert f["depth"].dtype == np.uint16 and f["depth"].chunks == (1, H, W)
        assert f["depth"].compression == "gzip"
        assert f["depth"][0, 1, 0] == round(float(frames[0]["depth"][1, 0]) / DEPTH_SCALE)
    assert verify_shard(path) == []


def test_round_trip_cnm_fields(tmp_path):
    path = tmp_path / "scan_c.h5"
    rng = np.random.default_rng(0)
    n = rng.normal(size=(H, W, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[0, 0] = 0
    plane = np.zeros((H, W), np.int32)
    plane[:, : W // 2] = 1
    plane[:8, W // 2:] = 2
    params = np.array([[0, 0, -1, -2.0], [0, -1, 0, -1.25]], np.float32)
    valid = np.linalg.norm(n, axis=-1) > 0
    cnms = [combine_normals(n, valid, np.where(plane <= i + 1, plane, 0), params[: i + 1], mode="fit")
            for i in range(2)]
    with ShardWriter(path, scan="scan_c", dataset="synth", width=W, height=H, with_cnm=True,
                     cnm_config={"method": "ransac"}, color_encoding="raw") as writer:
        for i in range(2):
            writer.add_frame(**_frame(i), normal=n, cnm=cnms[i], plane=np.where(plane <= i + 1, plane, 0),
                             plane_params=params[: i + 1],
                             stats={"planar_coverage": 0.25 * (i + 1), "num_planes": i + 1})
    with open_shard(path) as shard:
        assert shard.has_cnm and shard.cnm_config == {"method": "ransac"} and shard.format_version == 3
        np.testing.assert_array_equal(shard.stats["planar_coverage"], [0.25, 0.5])
        np.testing.assert_array_equal(shard.stats["num_planes"], [1, 2])
        got = shard[1]
        # local normals come back octahedral-quantised: within 0.25 deg (10 bits), zero stays zero
        assert got["normal"].dtype == np.float32 and got["normal"].shape == (H, W, 3)
        cos = np.sum(got["normal"][valid].astype(np.float64) * n[valid], axis=-1)
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.25
        assert not got["normal"][0, 0].any()
        # the CNM: the planes' normals exactly, the quantised local normals elsewhere
        np.testing.assert_array_equal(got["cnm"][plane == 1], np.tile([0, 0, -1], ((plane == 1).sum(), 1)))
        np.testing.assert_array_equal(got["cnm"][plane == 2], np.tile([0, -1, 0], ((plane == 2).sum(), 1)))
        np.testing.assert_array_equal(got["cnm"][plane == 0], got["normal"][plane == 0])
        assert got["cnm"].dtype == np.float32
        np.testing.assert_array_equal(got["plane"], plane)
        assert got["plane"].dtype == np.int32
        np.testing.assert_array_equal(got["plane_params"], params)
        np.testing.assert_array_equal(shard[0]["plane_params"], params[:1])
        assert got["stats"] == {"planar_coverage": 0.5, "num_planes": 2.0}
    with h5py.File(path) as f:
        assert f["normal"].dtype == np.uint16 and f["normal"].shape == (2, H, W, 2)
        assert f["normal"].attrs["encoding"] == "octahedral" and f["normal"].attrs["bits"] == 10
        assert f["plane"].dtype == np.uint8 and "cnm" not in f
        np.testing.assert_array_equal(f["plane_normals"][1], [0, 0, -1, 0, -1, 0])
    assert verify_shard(path) == []


def test_cnm_that_is_not_a_cnm_of_the_normals_is_refused(tmp_path):
    n = np.zeros((H, W, 3), np.float32)
    n[..., 2] = -1
    with pytest.raises(InputError, match="cnm: differs from the local normal"):
        with ShardWriter(tmp_path / "x.h5", scan="x", dataset="synth", width=W, height=H, with_cnm=True,
                         color_encoding="raw") as writer:
            writer.add_frame(**_frame(0), normal=n, cnm=-n, plane=np.zeros((H, W), np.int32),
                             plane_params=np.zeros((0, 4), np.float32))
    assert not (tmp_path / "x.h5").exists()


def test_cnm_writer_rejects_missing_fields_without_corrupting(tmp_path):
    path = tmp_path / "s.h5"
    z = np.zeros((H, W, 3), np.float32)
    with ShardWriter(path, scan="s", dataset="d", width=W, height=H, with_cnm=True, cnm_config={}) as writer:
        with pytest.raises(InputError, match="needs normal, plane, plane_params and one of cnm and plane_normals"):
            writer.add_frame(**_frame(0))
        with pytest.raises(InputError, match=r"plane_params: expected \(P, 4\)"):
            writer.add_frame(**_frame(0), normal=z, cnm=z, plane=np.zeros((H, W), np.int32),
                             plane_params=np.zeros(3))
        with pytest.raises(InputError, match=r"plane_normals: expected \(P, 3\) rows for plane ids 1..1"):
            writer.add_frame(**_frame(0), normal=z, plane=np.ones((H, W), np.int32), plane_params=np.zeros((1, 4)),
                             plane_normals=np.zeros((0, 3)))
        writer.add_frame(**_frame(0), normal=z, cnm=z, plane=np.zeros((H, W), np.int32), plane_params=np.zeros(0))
        writer.add_frame(**_frame(1), normal=z, plane=np.ones((H, W), np.int32), plane_params=[[0, 0, -1, -1.0]],
                         plane_normals=[[0, 0, -1.0]])
    assert verify_shard(path) == []
    with open_shard(path) as shard:
        assert len(shard) == 2
        np.testing.assert_array_equal(shard[1]["cnm"], np.broadcast_to([0, 0, -1], (H, W, 3)))


def test_add_frame_checks_shapes(tmp_path):
    with ShardWriter(tmp_path / "s.h5", scan="s", dataset="d", width=W, height=H) as writer:
        bad = _frame(0) | {"depth": np.zeros((H + 1, W), np.float32)}
        with pytest.raises(InputError, match=r"depth: expected shape \(16, 24\), got \(17, 24\)"):
            writer.add_frame(**bad)
        with pytest.raises(InputError, match="cam_to_world: expected shape"):
            writer.add_frame(**(_frame(0) | {"cam_to_world": np.eye(3)}))
        with pytest.raises(InputError, match="color: expected dtype uint8"):
            writer.add_frame(**(_frame(0) | {"color": np.zeros((H, W, 3), np.uint16)}))
        with pytest.raises(InputError, match=r"give color \(array\), color_jpeg \(bytes\), or both"):
            writer.add_frame(**(_frame(0) | {"color": None}))
        writer.add_frame(**_frame(0))
        with pytest.raises(InputError, match="stats keys"):
            writer.add_frame(**_frame(1), stats={"x": 1.0})
        writer.add_frame(**_frame(1))
    assert len(open_shard(tmp_path / "s.h5")) == 2



def test_frame_record_checks_at_construction_and_the_writer_takes_it(tmp_path):
    f = _frame(0)
    record = ShardFrame(**f)
    assert record.size == (W, H) and record.pose_valid
    assert not ShardFrame(**(f | {"cam_to_world": np.full((4, 4), np.nan)})).pose_valid
    with pytest.raises(InputError, match=r"color: expected shape \(H=16, W=24, 3\), got \(16, 23, 3\)"):
        ShardFrame(**(f | {"color": np.zeros((H, W - 1, 3), np.uint8)}))
    with pytest.raises(InputError, match=r"depth: expected shape \(H, W\), got \(16, 24, 1\)"):
        ShardFrame(**(f | {"depth": np.zeros((H, W, 1), np.float32)}))
    with pytest.raises(InputError, match=r"K: expected shape \(3, 3\), got \(3, 4\)"):
        ShardFrame(**(f | {"K": np.zeros((3, 4))}))
    with pytest.raises(InputError, match="frame_id: expected an int, got float"):
        ShardFrame(**(f | {"frame_id": 1.0}))
    with pytest.raises(InputError, match="frame_id: expected an index >= 0, got -1"):
        ShardFrame(**(f | {"frame_id": -1}))
    with pytest.raises(InputError, match="color_png: give the decoded image as color too"):
        ShardFrame(**(f | {"color": None, "color_jpeg": b"x", "color_png": b"y"}))
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.frame_id = 2  # type: ignore[misc]
    with ShardWriter(tmp_path / "s.h5", scan="s", dataset="d", width=W, height=H) as writer:
        with pytest.raises(InputError, match="frame: expected a ShardFrame, got dict"):
            writer.add(f)  # type: ignore[arg-type]
        with pytest.raises(InputError, match=r"depth: expected shape \(16, 24\), got \(16, 12\)"):
            writer.add(ShardFrame(**(f | {"depth": f["depth"][:, :12].copy(), "color": f["color"][:, :12].copy()})))
        writer.add(record)
        writer.add_frame(**_frame(1))  # the keyword form makes the same record
    with open_shard(tmp_path / "s.h5") as shard:
        assert list(shard.frame_ids) == [0, 10]
        np.testing.assert_array_equal(shard[0]["depth"], depth_to_metres(quantize_depth(f["depth"])))

def test_precoded_jpeg_frames(tmp_path):
    from cnmprep.datasets.imageio import decode_jpeg, encode_jpeg, jpeg_size

    f = _frame(0)
    data = encode_jpeg(f["color"], 90)
    with ShardWriter(tmp_path / "j.h5", scan="j", dataset="d", width=W, height=H) as writer:
        writer.add_frame(**(f | {"color": None, "color_jpeg": data}))
    with open_shard(tmp_path / "j.h5") as shard:
        assert shard.color_jpeg(0) == data
        np.testing.assert_array_equal(shard[0]["color"], decode_jpeg(data))
    with ShardWriter(tmp_path / "r.h5", scan="r", dataset="d", width=W + 2, height=H) as writer:
        with pytest.raises(InputError, match="expected a 26x16 JPEG, got 24x16"):
            writer.add_frame(**(_frame(0) | {"color": None, "color_jpeg": data, "depth": np.ones((H, W + 2))}))
        with pytest.raises(InputError, match="expected a 26x16 JPEG, got no JPEG header"):
            writer.add_frame(**(_frame(0) | {"color": None, "color_jpeg": b"png?", "depth": np.ones((H, W + 2))}))
        writer.add_frame(**(_frame(0) | {"color": np.zeros((H, W + 2, 3), np.uint8),
                                         "depth": np.ones((H, W + 2))}))
    with ShardWriter(tmp_path / "raw.h5", scan="r", dataset="d", width=W + 2, height=H,
                     color_encoding="raw") as writer:
        with pytest.raises(InputError, match=r"decodes to shape \(16, 24, 3\), expected \(16, 26, 3\)"):
            writer.add_frame(**(_frame(0) | {"color": None, "color_jpeg": data, "depth": np.ones((H, W + 2))}))
        writer.add_frame(**(_frame(0) | {"color": None, "color_jpeg": encode_jpeg(np.zeros((H, W + 2, 3), np.uint8)),
                                         "depth": np.ones((H, W + 2))}))
    assert jpeg_size(encode_jpeg(np.zeros((7, 300, 3), np.uint8))) == (300, 7)
    with pytest.raises(ShardError, match="colour image does not decode"):
        decode_jpeg(b"not a jpeg", "x.h5[0]")


def test_exception_leaves_nothing(tmp_path):
    path = tmp_path / "s.h5"
    with pytest.raises(RuntimeError):
        with ShardWriter(path, scan="s", dataset="d", width=W, height=H) as writer:
            writer.add_frame(**_frame(0))
            assert temporary_path(path).exists() and not path.exists()
            raise RuntimeError("reader failed")
    assert list(tmp_path.iterdir()) == []


def test_empty_shard_is_refused(tmp_path):
    with pytest.raises(ShardError, match="no frames to write"):
        with ShardWriter(tmp_path / "s.h5", scan="s", dataset="d", width=W, height=H):
            pass
    assert list(tmp_path.iterdir()) == []


def test_replacing_keeps_old_shard_until_commit(tmp_path):
    path = tmp_path / "s.h5"
    _write(path, n=2, invalid=())
    old = file_sha256(path)
    with pytest.raises(RuntimeError):
        with ShardWriter(path, scan="s", dataset="d", width=W, height=H) as writer:
            writer.add_frame(**_frame(5))
            raise RuntimeError
    assert file_sha256(path) == old and len(open_shard(path)) == 2


def test_incomplete_and_foreign_files_are_rejected(tmp_path):
    path = tmp_path / "half.h5"
    writer = ShardWriter(path, scan="s", dataset="d", width=W, height=H)
    writer.add_frame(**_frame(0))
    writer._h5.close()  # a writer killed mid-way, its file moved to the final name
    os.replace(writer.tmp_path, path)
    with pytest.raises(ShardError, match="incomplete"):
        open_shard(path)
    assert "incomplete" in verify_shard(path)[0]
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(ShardError, match="not a cnmprep-shard file"):
        open_shard(other)
    with pytest.raises(ShardError, match="shard file not found"):
        open_shard(tmp_path / "missing.h5")
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"\x00" * 100)
    assert "cannot read shard" in verify_shard(garbage)[0]


def test_verify_finds_checksum_and_corrupt_jpeg(tmp_path):
    path = tmp_path / "s.h5"
    _write(path)
    good = file_sha256(path)
    assert verify_shard(path, expected_sha256=good) == []
    assert "does not match the manifest" in verify_shard(path, expected_sha256="0" * 64)[0]
    with h5py.File(path, "r+") as f:
        f["color"][1] = np.frombuffer(b"\xff\xd8garbage", np.uint8)
    problems = verify_shard(path)
    assert len(problems) == 1 and "frame 1 unreadable" in problems[0]
    assert verify_shard(path, deep=False) == []
    with h5py.File(path, "r+") as f:
        f["pose_valid"][0] = False
    assert "pose_valid disagrees" in verify_shard(path, deep=False)[0]


def test_manifest_merge_and_shard_is_done(tmp_path):
    assert load_manifest(tmp_path)["shards"] == {}
    path = tmp_path / "scan_a.h5"
    _write(path)
    entry = manifest_entry(path, "/data/a", {"every": 1})
    assert entry["frames"] == 3 and entry["invalid_poses"] == 1 and entry["bytes"] == path.stat().st_size
    assert entry["sha256"] == file_sha256(path) and entry["has_cnm"] is False
    assert entry["mtime_ns"] == path.stat().st_mtime_ns
    write_manifest(tmp_path, {}, failures={"scan_b": "b: broken"})
    write_manifest(tmp_path, {"scan_a": entry})
    m = load_manifest(tmp_path)
    assert set(m["shards"]) == {"scan_a"} and m["failures"] == {"scan_b": "b: broken"}
    assert shard_is_done(tmp_path, "scan_a") and not shard_is_done(tmp_path, "scan_b")
    write_manifest(tmp_path, {"scan_b": entry | {"file": "scan_b.h5"}})
    assert load_manifest(tmp_path)["failures"] == {}
    stat = path.stat()
    data = bytearray(path.read_bytes())
    at = data.find(b"/data/a") + 6
    data[at] = ord("z")  # same size, still a readable shard, other checksum
    path.write_bytes(bytes(data))
    assert not shard_is_done(tmp_path, "scan_a")  # modified: the checksum is recomputed and differs
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert shard_is_done(tmp_path, "scan_a")  # same size and time as recorded: not re-read
    assert not shard_is_done(tmp_path, "scan_a", checksum=True)
    with open(path, "ab") as fh:
        fh.write(b"x")
    assert not shard_is_done(tmp_path, "scan_a")
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ShardError, match="manifest is not valid JSON"):
        load_manifest(tmp_path)


def test_stale_temporaries_only_of_dead_writers(tmp_path):
    final = tmp_path / "s.h5"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    dead_tmp = temporary_path(final).with_name(
        temporary_path(final).name.replace(f".{os.getpid()}.", f".{int(dead.stdout)}."))
    dead_tmp.write_bytes(b"partial")
    live_tmp = temporary_path(final).with_name(
        temporary_path(final).name.replace(f".{os.getpid()}.", f".{os.getppid()}."))
    live_tmp.write_bytes(b"partial")
    other_host = tmp_path / ".s.h5.some-other-host.1.tmp"
    other_host.write_bytes(b"partial")
    assert stale_temporaries(final) == [dead_tmp]


def test_list_shards_and_pickle(tmp_path):
    _write(tmp_path / "b.h5")
    _write(tmp_path / "a.h5")
    (tmp_path / ".a.h5.host.1.tmp").write_bytes(b"")
    assert [p.name for p in list_shards([tmp_path])] == ["a.h5", "b.h5"]
    with pytest.raises(ShardError, match="not a shard"):
        list_shards([tmp_path / "x.txt"])
    shard = open_shard(tmp_path / "a.h5")
    first = shard[0]["depth"]
    clone = pickle.loads(pickle.dumps(shard))
    np.testing.assert_array_equal(clone[0]["depth"], first)
    shard.close()
    clone.close()


def test_millimetre_depth_is_bit_exact():
    mm = np.arange(0, 65536, dtype=np.uint16)
    metres = mm.astype(np.float32) / np.float32(1000)  # as the dataset readers compute it
    np.testing.assert_array_equal(quantize_depth(metres), mm)
    np.testing.assert_array_equal(depth_to_metres(quantize_depth(metres)), metres)
    np.testing.assert_array_equal(depth_to_metres(mm), (mm / 1000.0).astype(np.float32))  # nearest float32
    multiplied = mm.astype(np.float32) * np.float32(0.001)  # the other common formula also round-trips
    np.testing.assert_array_equal(quantize_depth(multiplied), mm)


def test_quantize_depth():
    got = quantize_depth(np.array([[0.0, 1.0004, 1.0006, -1.0], [np.nan, np.inf, 65.535, 70.0]]))
    np.testing.assert_array_equal(got, [[0, 1000, 1001, 0], [0, 0, 65535, 0]])
    assert got.dtype == np.uint16


def test_verify_finds_non_unit_normals(tmp_path):
    path = tmp_path / "n.h5"
    normal = np.zeros((H, W, 3), np.float32)
    normal[..., 2] = -1.0
    plane = np.zeros((H, W), np.int32)
    plane[2:6, 3:9] = 1
    with ShardWriter(path, scan="n", dataset="d", width=W, height=H, with_cnm=True, cnm_config={}) as writer:
        writer.add_frame(**_frame(0), normal=normal, cnm=normal, plane=plane, plane_params=[[0, 0, -1, -2.0]])
    assert verify_shard(path) == []
    with h5py.File(path, "r+") as f:  # a plane normal neither unit nor undefined
        f["plane_normals"][0] = np.array([0.0, 0.0, -0.5], np.float32)
    assert verify_shard(path) == [f"{path}: frame 0 /cnm has non-unit normals"]
    assert verify_shard(path, deep=False) == []


def test_version_1_cnm_shards_are_still_read(tmp_path):
    """A shard of the previous layout (float16 /normal and /cnm, int32 /plane) reads as before."""
    path = tmp_path / "old.h5"
    normal = np.zeros((H, W, 3), np.float32)
    normal[..., 2] = -1.0
    plane = np.zeros((H, W), np.int32)
    plane[:4] = 1
    with ShardWriter(path, scan="old", dataset="d", width=W, height=H, with_cnm=True, cnm_config={}) as writer:
        writer.add_frame(**_frame(0), normal=normal, cnm=normal, plane=plane, plane_params=[[0, 0, -1, -2.0]])
    cnm = normal.copy()
    cnm[:4] = [0.0, -1.0, 0.0]
    with h5py.File(path, "r+") as f:  # rewrite the CNM fields in the version-1 layout
        for name in ("normal", "plane", "plane_normals"):
            del f[name]
        f.create_dataset("normal", data=normal[None].astype(np.float16))
        f.create_dataset("cnm", data=cnm[None].astype(np.float16))
        f.create_dataset("plane", data=plane[None])
        f.attrs["format_version"] = 1
    with open_shard(path) as shard:
        assert shard.format_version == 1
        got = shard[0]
        np.testing.assert_array_equal(got["normal"], normal)
        np.testing.assert_array_equal(got["cnm"], cnm)
        np.testing.assert_array_equal(got["plane"], plane)
    assert verify_shard(path) == []


@pytest.mark.parametrize("change, message", [
    (lambda f: f.update(K=np.array([[np.nan, 0, 11.5], [0, 21.0, 7.5], [0, 0, 1]])), "K: expected finite intrinsics"),
    (lambda f: f.update(K=np.array([[0.0, 0, 11.5], [0, 21.0, 7.5], [0, 0, 1]])), "positive focal lengths"),
    (lambda f: f["cam_to_world"].__setitem__((0, 3), 1e6), "translation 1e\\+06 m above 1000 m"),
    (lambda f: f["cam_to_world"].__setitem__((0, 0), 3.0), "not rigid"),
    (lambda f: f.update(frame_id=0), "frame id already written"),
])
def test_the_writer_refuses_what_the_reader_would_reject(tmp_path, change, message):
    # absurd intrinsics, poses flagged valid that are not usable, duplicate ids: an error at once, not a
    # committed shard that then fails to open
    path = tmp_path / "bad.h5"
    with pytest.raises(InputError, match=message):
        with ShardWriter(path, scan="bad", dataset="d", width=W, height=H, color_encoding="raw") as writer:
            writer.add_frame(**_frame(0))
            frame = _frame(1)
            change(frame)
            writer.add_frame(**frame)
    assert not path.exists() and not list(tmp_path.iterdir())


@pytest.mark.parametrize("params, message", [
    (np.zeros((1, 4)), "plane_params: expected a row for each plane id 1..2, got 1 rows"),
    (np.array([[0, 0, -1, -2.0], [np.nan, 0, -1, -1.0]]), "plane_params: expected finite parameters"),
])
def test_plane_params_must_cover_the_planes_a_frame_uses(tmp_path, params, message):
    normal = np.zeros((H, W, 3), np.float32)
    normal[..., 2] = -1.0
    plane = np.zeros((H, W), np.int32)
    plane[:4] = 1
    plane[4:8] = 2
    with pytest.raises(InputError, match=message):
        with ShardWriter(tmp_path / "p.h5", scan="p", dataset="d", width=W, height=H, with_cnm=True) as writer:
            writer.add_frame(**_frame(0), normal=normal, cnm=normal, plane=plane, plane_params=params)
    # and verify finds the same in a shard edited afterwards
    path = tmp_path / "q.h5"
    with ShardWriter(path, scan="q", dataset="d", width=W, height=H, with_cnm=True) as writer:  # no cnm_config
        writer.add_frame(**_frame(0), normal=normal, cnm=normal, plane=plane,
                         plane_params=[[0, 0, -1, -2.0], [0, -1, 0, -1.0]])
    with open_shard(path) as shard:
        assert shard.has_cnm and shard.cnm_config == {}  # a CNM shard made without settings is still one
    assert verify_shard(path) == []
    with h5py.File(path, "r+") as f:
        f["plane_params"][0] = np.array([0, 0, -1, -2.0], np.float32)
    assert verify_shard(path) == [f"{path}: frame 0: plane_params: expected a row for each plane id 1..2, got 1 rows"]
