"""Hostile input, class 3: corrupt datasets and attributes in shards. Every command that reads a shard gives
one line naming the shard and the dataset or attribute, exit 1, never a traceback; ``read()`` refuses unknown
fields; slices work."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from hostile_helpers import cnmnet_cli, cnmprep_cli, edit_dataset, good_shard, run, set_attr

from cnmprep.errors import InputError, ShardError
from cnmprep.formats.reader import open_shard


def _delete(name):
    return lambda p: edit_dataset(p, name, lambda a: None)


def _attr(name, value):
    return lambda p: set_attr(p, name, value)


def _del_attr(name):
    def edit(p):
        with h5py.File(p, "r+") as f:
            del f.attrs[name]
    return edit


def _unreadable_chunk(p):
    with h5py.File(p, "r") as f:
        info = f["depth"].id.get_chunk_info(1)
    with open(p, "r+b") as fh:
        fh.seek(info.byte_offset + 8)
        fh.write(b"\xde\xad\xbe\xef" * 16)


CORRUPTIONS = {
    "no depth": (_delete("depth"), "dataset /depth is missing"),
    "no color": (_delete("color"), "dataset /color is missing"),
    "no K": (_delete("K"), "dataset /K is missing"),
    "no frame_id": (_delete("frame_id"), "dataset /frame_id is missing"),
    "no cam_to_world": (_delete("cam_to_world"), "dataset /cam_to_world is missing"),
    "no normal": (_delete("normal"), "dataset /normal is missing"),
    "plane short": (lambda p: edit_dataset(p, "plane", lambda v: v[:, :5]), "dataset /plane has shape (3, 5, 64)"),
    "depth 4-D": (lambda p: edit_dataset(p, "depth", lambda v: v[..., None]),
                  "dataset /depth has shape (3, 48, 64, 1)"),
    "K 2x2": (lambda p: edit_dataset(p, "K", lambda K: K[:, :2, :2]), "dataset /K has shape (3, 2, 2)"),
    "pose_valid short": (lambda p: edit_dataset(p, "pose_valid", lambda v: v[:2]), "dataset /pose_valid has shape"),
    "frame_id float": (lambda p: edit_dataset(p, "frame_id", lambda v: v.astype(np.float64)),
                       "dataset /frame_id has dtype float64"),
    "depth float": (lambda p: edit_dataset(p, "depth", lambda v: v.astype(np.float32)), "dataset /depth has dtype"),
    "stats short": (lambda p: edit_dataset(p, "stats/planar_coverage", lambda v: v[:1]), "/stats/planar_coverage"),
    "depth_scale 0": (_attr("depth_scale", 0.0), "attribute 'depth_scale' is 0.0"),
    "depth_scale NaN": (_attr("depth_scale", float("nan")), "attribute 'depth_scale' is nan"),
    "depth_scale text": (_attr("depth_scale", "mm"), "attribute 'depth_scale'"),
    "height 0": (_attr("height", 0), "attribute 'height' is 0"),
    "width huge": (_attr("width", 10 ** 9), "attribute 'width' is 1000000000"),
    "no scan": (_del_attr("scan"), "attribute 'scan' is missing"),
    "config not JSON": (_attr("config", "{not json"), "attribute 'config' is not valid JSON"),
    "encoding bogus": (_attr("color_encoding", "webp"), "attribute 'color_encoding' is 'webp'"),
    "version 99": (_attr("format_version", 99), "format_version 99"),
    "incomplete": (_attr("complete", False), "shard is incomplete"),
    "K NaN": (lambda p: edit_dataset(p, "K", lambda K: K * np.nan), "dataset /K: 3 of 3 frames"),
    "chunk": (_unreadable_chunk, "frame 1"),
}


@pytest.fixture
def case(request, tmp_path):
    edit, needle = CORRUPTIONS[request.param]
    folder = tmp_path / "shards"
    shard = good_shard(folder / "room.h5", frames=3, with_cnm=True)
    edit(shard)
    windows = tmp_path / "w.jsonl"
    windows.write_text(json.dumps({"scan": "room", "shard": "shards/room.h5", "ref": 10, "sources": [20, 0],
                                   "split": "test"}) + "\n")
    return shard, windows, needle, tmp_path


@pytest.mark.parametrize("case", sorted(CORRUPTIONS), indirect=True)
def test_every_command_gives_one_line_on_a_corrupt_shard(case):
    shard, windows, needle, tmp = case
    runs = {
        "info": run(cnmprep_cli, ["info", str(shard)]),
        "verify": run(cnmprep_cli, ["verify", str(shard)]),
        "qa": run(cnmprep_cli, ["qa", str(shard), "-o", str(tmp / "qa")]),
        "build-cnm": run(cnmprep_cli, ["build-cnm", str(shard), "-o", str(tmp / "cnm"), "--workers", "1"]),
        "make-windows": run(cnmprep_cli, ["make-windows", str(shard.parent), "-o", str(tmp / "mw.jsonl"),
                                          "--workers", "1"]),
        "evaluate": run(cnmnet_cli, ["evaluate", "--baseline", "constant-median", "--median", "2", "--windows",
                                     str(windows), "--no-normals"]),
    }
    chunk = needle == "frame 1"
    for name, res in runs.items():
        out = res.output
        assert "Traceback" not in out and "internal error" not in out, (name, out)
        if chunk and name in ("info",):  # metadata is intact: info has nothing to decode
            assert res.exit_code == 0, (name, out)
            continue
        if chunk and name == "make-windows":
            assert res.exit_code == 1 and "frame 1" in out and str(shard) in out, (name, out)
            continue
        assert res.exit_code == 1, (name, out)
        assert needle in out and "room.h5" in out, (name, needle, out)


def test_read_refuses_unknown_fields_and_slices_work(tmp_path):
    shard = open_shard(good_shard(tmp_path / "room.h5", frames=4))
    with pytest.raises(InputError, match=r"unknown field\(s\) \['depht'\]"):
        shard.read(0, fields=["depht"])
    with pytest.raises(InputError, match="got the string 'depth'"):
        shard.read(0, fields="depth")
    with pytest.raises(InputError, match="frame position must be an int"):
        shard.read("0")
    frames = shard[1:4:2]
    assert [f["frame_id"] for f in frames] == [10, 30]
    assert [f["frame_id"] for f in shard[-2:]] == [20, 30] and shard[5:] == []
    with pytest.raises(IndexError, match="out of range"):
        shard[4]
    with pytest.raises(ShardError, match="no CNM fields"):
        shard.read(0, fields=["cnm"])


def test_a_shard_that_is_not_hdf5_is_one_line(tmp_path):
    bad = tmp_path / "junk.h5"
    bad.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 100)
    res = run(cnmprep_cli, ["info", str(bad)])
    assert res.exit_code == 1 and "junk.h5: cannot read shard" in res.output and "Traceback" not in res.output


def test_verify_compares_each_shard_with_its_manifest(tmp_path):
    src = good_shard(tmp_path / "in" / "room.h5", frames=3)
    built = run(cnmprep_cli, ["build-cnm", str(src), "-o", str(tmp_path / "cnm"), "--workers", "1"])
    assert built.exit_code == 0, built.output
    shard = tmp_path / "cnm" / "room.h5"
    windows = tmp_path / "w.jsonl"
    windows.write_text(json.dumps({"scan": "room", "shard": "cnm/room.h5", "ref": 10, "sources": [20, 0],
                                   "split": "test"}) + "\n")
    args = ["evaluate", "--baseline", "constant-median", "--median", "2", "--windows", str(windows), "--no-normals"]
    assert run(cnmnet_cli, args).exit_code == 0
    with h5py.File(shard, "r+") as f:  # a plausible change: one depth value, nothing a value check could see
        f["depth"][1, 5, 5] = f["depth"][1, 5, 5] + 7
    res = run(cnmnet_cli, args)
    assert res.exit_code == 1 and "does not match the manifest's" in res.output and "room.h5" in res.output
    assert run(cnmnet_cli, [*args, "--no-verify"]).exit_code == 0
    res = run(cnmprep_cli, ["verify", str(tmp_path / "cnm")])
    assert res.exit_code == 1 and "sha256" in res.output
