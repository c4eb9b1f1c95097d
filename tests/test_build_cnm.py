"""`cnmprep build-cnm` and its per-scan job: outputs, determinism, resume, errors and empty frames."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cnmprep.cli.main import cli
from cnmprep.cnm import STAT_KEYS, CnmConfig, CnmTask, build_cnm_shard, compute_frame_cnm
from cnmprep.datasets.imageio import encode_jpeg
from cnmprep.errors import InputError
from cnmprep.formats.manifest import load_manifest
from cnmprep.formats.reader import open_shard
from cnmprep.formats.verify import verify_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.synth import SynthConfig, generate_sequence, write_layout

W, H = 160, 120


@pytest.fixture(scope="module")
def sequence():
    return generate_sequence(SynthConfig(seed=0, num_frames=3, width=W, height=H, color_width=W,
                                         color_height=H))


def write_shard(path: Path, sequence, blank_frame: int | None = None) -> Path:
    with ShardWriter(path, scan=path.stem, dataset="synthetic", width=W, height=H, config={"made": "test"}) as wr:
        for f in sequence.frames:
            depth = np.zeros_like(f.depth) if f.frame_id == blank_frame else f.depth
            wr.add_frame(frame_id=f.frame_id, depth=depth, K=sequence.K, cam_to_world=f.cam_to_world,
                         color_jpeg=encode_jpeg(f.color), timestamp=f.timestamp)
    return path


def run(*args):
    return CliRunner().invoke(cli, ["build-cnm", *map(str, args), "--workers", "1"], catch_exceptions=False)


def test_shard_input_gets_cnm_fields_and_keeps_frames(tmp_path, sequence):
    src = write_shard(tmp_path / "in" / "room.h5", sequence)
    result = run(src, "-o", tmp_path / "out", "--planes", "grow")
    assert result.exit_code == 0, result.output
    assert "summary: 1 written, 0 already complete, 0 failed; 3 frames written" in result.output
    out = tmp_path / "out" / "room.h5"
    assert verify_shard(out) == []
    with open_shard(src) as a, open_shard(out) as b:
        assert b.has_cnm and len(b) == 3
        assert b.cnm_config == CnmConfig(planes="grow").to_dict()
        assert b.config == {"made": "test"}
        for i in range(3):
            assert a.color_jpeg(i) == b.color_jpeg(i)  # colour bytes copied untouched
            fa, fb = a.read(i), b.read(i)
            np.testing.assert_array_equal(fa["depth"], fb["depth"])
            np.testing.assert_array_equal(fa["pose"], fb["pose"])
            assert fb["normal"].shape == (H, W, 3) and fb["cnm"].shape == (H, W, 3)
            assert fb["plane"].dtype == np.int32 and fb["plane"].max() == len(fb["plane_params"])
            assert sorted(fb["stats"]) == sorted(STAT_KEYS)
            assert fb["stats"]["planar_coverage"] > 0.5
            norm = np.linalg.norm(fb["cnm"], axis=-1)
            assert np.all((norm < 1e-3) | (np.abs(norm - 1) < 1e-2))
    manifest = load_manifest(tmp_path / "out")
    assert manifest["shards"]["room"]["settings"]["cnm"]["planes"] == "grow"


def test_rerun_resumes_and_overwrite_recomputes_identically(tmp_path, sequence):
    src = write_shard(tmp_path / "in" / "room.h5", sequence)
    out = tmp_path / "out"
    assert run(src, "-o", out, "--normal-window", "9").exit_code == 0
    with h5py.File(out / "room.h5") as f:
        first = {k: f[k][:] for k in ("normal", "plane")} | {"plane_normals": np.concatenate(f["plane_normals"][:])}
    again = run(src, "-o", out, "--normal-window", "9")
    assert again.exit_code == 0 and "skip room: complete and verified" in again.output
    redo = run(src, "-o", out, "--normal-window", "9", "--overwrite")
    assert redo.exit_code == 0 and "1 written" in redo.output
    with h5py.File(out / "room.h5") as f:
        for k, v in first.items():  # deterministic: identical planes and normals
            np.testing.assert_array_equal(np.concatenate(f[k][:]) if k == "plane_normals" else f[k][:], v)
    other = run(src, "-o", out, "--normal-window", "adaptive")
    assert other.exit_code == 1 and "already converted with settings" in other.output


def test_raw_scan_and_its_shard_give_identical_cnm(tmp_path, sequence):
    scan = write_layout(sequence, tmp_path / "raw", layout="7scenes", scan_name="room_seq-01")
    result = run(scan, "-o", tmp_path / "from_raw", "--dataset", "7scenes", "--planes", "grow")
    assert result.exit_code == 0, result.output
    converted = CliRunner().invoke(cli, ["convert", str(scan), "-o", str(tmp_path / "conv"), "--workers", "1"])
    assert converted.exit_code == 0, converted.output
    shard_in = next((tmp_path / "conv").glob("*.h5"))
    assert run(shard_in, "-o", tmp_path / "from_shard", "--planes", "grow").exit_code == 0
    with h5py.File(tmp_path / "from_raw" / shard_in.name) as a, h5py.File(tmp_path / "from_shard" / shard_in.name) as b:
        for k in ("depth", "normal", "plane"):
            np.testing.assert_array_equal(a[k][:], b[k][:])
        np.testing.assert_array_equal(np.concatenate(a["plane_normals"][:]), np.concatenate(b["plane_normals"][:]))


def test_output_folder_of_the_input_is_refused(tmp_path, sequence):
    src = write_shard(tmp_path / "room.h5", sequence)
    result = CliRunner().invoke(cli, ["build-cnm", str(src), "-o", str(tmp_path), "--workers", "1"])
    assert result.exit_code == 2
    assert "holds this input shard; choose another -o folder" in result.output
    assert src.exists() and not open_shard(src).has_cnm


def test_failing_input_is_reported_and_the_others_still_run(tmp_path, sequence):
    good = write_shard(tmp_path / "in" / "good.h5", sequence)
    bad = tmp_path / "in2" / "bad.h5"
    bad.parent.mkdir()
    bad.write_bytes(b"not an hdf5 file")
    result = run(good, bad, "-o", tmp_path / "out", "--normal-window", "9")
    assert result.exit_code == 1
    assert f"error {bad}: {bad}: cannot read shard" in result.output
    assert "1 written" in result.output and "1 failed" in result.output
    assert verify_shard(tmp_path / "out" / "good.h5") == []
    assert str(bad) in json.loads((tmp_path / "out" / "manifest.json").read_text())["failures"]


@pytest.mark.parametrize("args, message", [
    (["--normal-window", "8"], "expected an odd window size >= 3 (e.g. 9) or 'adaptive', got '8'"),
    (["--size", "80x60"], "--size and --every apply to raw scans"),
])
def test_usage_errors_exit_2(tmp_path, sequence, args, message):
    src = write_shard(tmp_path / "in" / "room.h5", sequence)
    result = CliRunner().invoke(cli, ["build-cnm", str(src), "-o", str(tmp_path / "out"), *args])
    assert result.exit_code == 2
    assert message in result.output


def test_frame_without_valid_depth_gets_empty_but_valid_outputs(tmp_path, sequence):
    src = write_shard(tmp_path / "in" / "room.h5", sequence, blank_frame=1)
    record = build_cnm_shard(CnmTask(source=str(src), scan="room", out_dir=str(tmp_path / "out"),
                                     config=CnmConfig(normal_window=9, planes="grow")))
    assert record["status"] == "ok" and record["frames"] == 3
    with open_shard(tmp_path / "out" / "room.h5") as shard:
        blank = shard.read(1)
        assert not blank["normal"].any() and not blank["cnm"].any() and not blank["plane"].any()
        assert blank["plane_params"].shape == (0, 4)
        assert blank["stats"]["planar_coverage"] == 0 and blank["stats"]["num_planes"] == 0
        assert shard.read(0)["stats"]["num_planes"] > 0


def test_compute_frame_cnm_contract(sequence):
    f = sequence.frames[0]
    out = compute_frame_cnm(f.depth, sequence.K, CnmConfig(planes="grow"), frame_seed=7)
    assert out["normal"].shape == (H, W, 3) and out["normal"].dtype == np.float32
    assert out["valid"].dtype == bool and out["plane"].dtype == np.int32
    assert out["plane_params"].shape == (out["plane"].max(), 4)
    assert np.all(out["plane_params"][:, 3] < 0)  # n . X = d with n facing the camera
    planar = out["plane"] > 0
    # Every pixel of a plane carries the same unit normal.
    for pid in np.unique(out["plane"][planar]):
        normals = out["cnm"][out["plane"] == pid]
        np.testing.assert_allclose(normals, np.broadcast_to(normals[0], normals.shape), atol=1e-6)
    assert not out["valid"][f.depth == 0].any()


def test_config_and_task_checks(tmp_path):
    with pytest.raises(InputError, match="normal_window: expected None"):
        CnmConfig(normal_window=4)
    with pytest.raises(InputError, match="planes: expected one of"):
        CnmConfig(planes="hough")
    with pytest.raises(InputError, match="cnm_mode: expected one of"):
        CnmConfig(cnm_mode="median")
    with pytest.raises(InputError, match="seed: expected an integer >= 0, got -1"):
        CnmConfig(seed=-1)  # frame i is segmented with seed + frame id, which numpy needs >= 0
    with pytest.raises(InputError, match="task: expected a CnmTask"):
        build_cnm_shard("room.h5")
    assert CnmConfig(**{**asdict(CnmConfig()), "plane_config": asdict(CnmConfig().plane_config)}) == CnmConfig()
    shard = tmp_path / "room.h5"
    with pytest.raises(InputError, match="would replace its input"):
        build_cnm_shard(CnmTask(source=str(shard), scan="room", out_dir=str(tmp_path)))


@pytest.mark.real_data
def test_real_7scenes_scan_end_to_end(tmp_path, sevenscenes_seq):
    result = run(sevenscenes_seq, "-o", tmp_path / "out", "--every", "25")
    assert result.exit_code == 0, result.output
    (shard_path,) = (tmp_path / "out").glob("*.h5")
    assert verify_shard(shard_path) == []
    with open_shard(shard_path) as shard:
        assert len(shard) == 2 and shard.has_cnm
        frame = shard.read(0)
        assert frame["stats"]["planar_coverage"] > 0.5
        assert frame["stats"]["normal_valid_fraction"] > 0.99


def test_quiet_prints_only_the_summary_and_device_choice(tmp_path, sequence):
    src = write_shard(tmp_path / "in" / "room.h5", sequence)
    loud = run(src, "-o", tmp_path / "loud", "--device", "cpu")
    assert loud.exit_code == 0 and "ok room: 3 frames in" in loud.output  # not a terminal: one line per scan
    quiet = run(src, "-o", tmp_path / "quiet", "--quiet", "--device", "cpu")
    assert quiet.exit_code == 0, quiet.output
    assert quiet.output.splitlines() == ["summary: 1 written, 0 already complete, 0 failed; 3 frames written, "
                                         "0 with invalid poses", f"shards in {tmp_path / 'quiet'}"]
    with h5py.File(tmp_path / "loud" / "room.h5") as a, h5py.File(tmp_path / "quiet" / "room.h5") as b:
        np.testing.assert_array_equal(a["normal"][:], b["normal"][:])


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="checks the error without a CUDA device")
def test_cuda_without_a_gpu_is_a_usage_error(tmp_path, sequence):
    src = write_shard(tmp_path / "in" / "room.h5", sequence)
    result = run(src, "-o", tmp_path / "out", "--device", "cuda")
    assert result.exit_code == 2
    assert "'--device'" in result.output and "torch sees no CUDA device" in result.output
    assert not (tmp_path / "out" / "room.h5").exists()
