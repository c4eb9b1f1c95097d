"""Hostile input, class 2: silently wrong geometry or colour. Impossible intrinsics, absurd poses, missing
files, colour smaller than depth, duplicate frame ids and corrupt JPEGs are errors naming the file and frame,
or flagged frames that are counted and reported; never silent defaults."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from hostile_helpers import assert_one_line_error, cnmprep_cli, edit_dataset, good_shard, run

from cnmprep.convert import ConvertConfig, prepare_frames
from cnmprep.datasets import ScanNetReader, SevenScenesReader
from cnmprep.datasets.base import Frame, FrameChecks, FrameValidator, ScanReader
from cnmprep.datasets.imageio import encode_jpeg
from cnmprep.datasets.scannet import write_sens
from cnmprep.errors import DatasetError, ShardError
from cnmprep.formats.reader import open_shard
from cnmprep.formats.verify import verify_shard
from cnmprep.geometry.camera import intrinsics_matrix
from cnmprep.synth import SynthConfig, generate_sequence, write_layout

W, H = 64, 48
K = intrinsics_matrix(60.0, 60.0, 31.5, 23.5)


def _sens(path, K_depth=K, poses=None, jpeg_of=None, frames=3):
    rng = np.random.default_rng(0)
    rgb = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (5, 5), 1.5)
    depth = np.full((H, W), 1500, np.uint16)
    poses = poses or [np.eye(4)] * frames
    records = []
    for i, pose in enumerate(poses):
        jpeg = encode_jpeg(rgb)
        if jpeg_of is not None:
            jpeg = jpeg_of(i, jpeg)
        records.append((pose, jpeg, depth, i * 33000, i * 33000))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_sens(path, records, K_color=K, K_depth=K_depth, color_size=(W, H), depth_size=(W, H))
    return path


@pytest.mark.parametrize("fx, why", [(float("nan"), "not finite"), (0.0, "focal lengths must be > 0"),
                                     (-60.0, "focal lengths must be > 0")])
def test_impossible_intrinsics_in_a_sens_header_fail_the_scan(tmp_path, fx, why):
    bad = K.copy()
    bad[0, 0] = fx
    sens = _sens(tmp_path / "raw" / "scene0001_00.sens", K_depth=bad)
    res = run(cnmprep_cli, ["convert", str(sens), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert_one_line_error(res, "scene0001_00.sens", "frame 0: depth camera", why)
    assert not list((tmp_path / "out").glob("*.h5"))


def test_a_principal_point_outside_the_image_fails(tmp_path):
    bad = K.copy()
    bad[0, 2] = 500.0
    sens = _sens(tmp_path / "scene0001_00.sens", K_depth=bad)
    res = run(cnmprep_cli, ["convert", str(sens), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert_one_line_error(res, "principal point (500, 23.5) lies outside the 64x48 image")


def test_nan_intrinsics_in_an_export_text_file_fail(tmp_path):
    seq = generate_sequence(SynthConfig(seed=1, num_frames=2, width=W, height=H, color_width=W, color_height=H))
    scan = write_layout(seq, tmp_path / "raw", "scannet", scan_name="scene0002_00")
    (scan / "intrinsic" / "intrinsic_depth.txt").write_text("nan 0 32 0\n0 60 24 0\n0 0 1 0\n0 0 0 1\n")
    res = run(cnmprep_cli, ["convert", str(scan), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert_one_line_error(res, "depth camera: intrinsics are not finite")


def test_absurd_poses_are_flagged_invalid_counted_and_reported(tmp_path):
    far = np.eye(4)
    far[0, 3] = 1e30
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    sens = _sens(tmp_path / "scene0003_00.sens", poses=[np.eye(4), far, sheared, np.eye(4)])
    out = tmp_path / "out"
    res = run(cnmprep_cli, ["convert", str(sens), "-o", str(out), "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert "warning scene0003_00: poses flagged invalid: 1 translation (bound 1000 m)" in res.output
    with open_shard(out / "scene0003_00.h5") as shard:
        assert shard.pose_valid.tolist() == [True, False, False, True]
        assert np.isnan(shard.cam_to_world[1]).all()
    assert json.loads((out / "manifest.json").read_text())["shards"]["scene0003_00"]["invalid_poses"] == 2
    # the bound is configurable
    res = run(cnmprep_cli, ["convert", str(sens), "-o", str(tmp_path / "out2"), "--workers", "1",
                            "--max-translation", "1e31"])
    with open_shard(tmp_path / "out2" / "scene0003_00.h5") as shard:
        assert shard.pose_valid.tolist() == [True, True, False, True]


@pytest.fixture
def seven(tmp_path):
    seq = generate_sequence(SynthConfig(seed=4, num_frames=4, width=160, height=120))
    return write_layout(seq, tmp_path / "raw", "7scenes", scan_name="kitchen_seq-01")


def test_a_missing_colour_file_is_an_error_or_a_flagged_frame(seven, tmp_path):
    (seven / "frame-000001.color.png").unlink()
    res = run(cnmprep_cli, ["convert", str(seven), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert_one_line_error(res, "frame-000001.color.png: colour image is missing for frame 1")
    out = tmp_path / "kept"
    res = run(cnmprep_cli, ["convert", str(seven), "-o", str(out), "--workers", "1", "--allow-missing"])
    assert res.exit_code == 0, res.output
    assert "1 frames flagged, e.g. frame 1: colour image missing: frame-000001.color.png" in res.output
    with open_shard(out / "kitchen_seq-01.h5") as shard:
        assert shard.frame_ids.tolist() == [0, 1, 2, 3]  # list positions of the protocol are kept
        assert shard.pose_valid.tolist() == [True, False, True, True]
        assert shard.read(1)["color"].max() == 0


def test_duplicate_frame_ids_are_an_error_naming_both_files(seven, tmp_path):
    shutil.copy(seven / "frame-000002.color.png", seven / "frame-0002.color.png")
    with pytest.raises(DatasetError, match=r"frame-0002.color.png: frame id 2 is also given by "
                                           r"frame-000002.color.png: duplicate frame ids"):
        list(SevenScenesReader(seven).frames())
    res = run(cnmprep_cli, ["convert", str(seven), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert_one_line_error(res, "duplicate frame ids")


def _reader_of(frames: list[Frame], path: str) -> ScanReader:
    """A reader of any layout that yields exactly ``frames`` (the validator sits behind every reader)."""

    class Fixed(ScanReader):
        dataset = "fake"
        detect = classmethod(lambda cls, p: False)
        discover = classmethod(lambda cls, p: [])
        name = "fixed"

        def __len__(self):
            return len(frames)

        def frames(self, every=1):
            yield from frames

    return Fixed(path)


def test_duplicate_ids_from_any_reader_are_caught_by_the_validator():
    frame = Frame(frame_id=7, color=np.zeros((H, W, 3), np.uint8), depth=np.ones((H, W), np.float32),
                  K_color=K, K_depth=K, cam_to_world=np.eye(4), source="/x/7")
    with pytest.raises(DatasetError, match="frame id 7 is also the id of /x/7"):
        list(_reader_of([frame, frame], "/x").checked_frames())


def test_colour_smaller_than_depth_is_refused_or_resampled_on_request():
    small = Frame(frame_id=0, color=np.full((H // 2, W // 2, 3), 200, np.uint8), depth=np.ones((H, W), np.float32),
                  K_color=intrinsics_matrix(30.0, 30.0, 15.5, 11.5), K_depth=K, cam_to_world=np.eye(4), source="/s/0")
    with pytest.raises(DatasetError, match=r"colour 32x24 is smaller than depth 64x48 \(--small-color resample"):
        FrameValidator().check(small)

    (frame,) = prepare_frames(_reader_of([small], "/s"), ConvertConfig(small_color="resample"))
    assert frame.color.shape == (H, W, 3) and (frame.color == 200).mean() > 0.9  # not 75 % black


def test_colour_images_smaller_than_the_export_intrinsics_say_are_refused(tmp_path):
    seq = generate_sequence(SynthConfig(seed=1, num_frames=2, width=W, height=H, color_width=128, color_height=96))
    scan = write_layout(seq, tmp_path / "raw", "scannet", scan_name="scene0004_00")
    for jpg in (scan / "color").glob("*.jpg"):
        cv2.imwrite(str(jpg), cv2.resize(cv2.imread(str(jpg)), (32, 24)))
    with pytest.raises(DatasetError, match="colour camera: principal point"):
        list(ScanNetReader(scan).checked_frames())


def test_a_corrupt_jpeg_inside_a_sens_names_the_file_and_frame(tmp_path, capfd):
    def corrupt(i, jpeg):  # an unexpected restart marker in the entropy-coded data: decodes, with a warning
        sos = jpeg.index(b"\xff\xda") + 200
        return jpeg[:sos] + b"\xff\xd3" + jpeg[sos:] if i == 1 else jpeg

    sens = _sens(tmp_path / "scene0005_00.sens", jpeg_of=corrupt)
    res = run(cnmprep_cli, ["convert", str(sens), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert_one_line_error(res, "scene0005_00.sens (frame 1): colour image is a corrupt JPEG",
                          "premature end of data segment")
    assert "Corrupt JPEG data" not in capfd.readouterr().err  # not a bare libjpeg line on the terminal


def test_value_damage_in_a_shard_is_caught_by_readers_and_verify(tmp_path):
    shard = good_shard(tmp_path / "room.h5", frames=3)
    edit_dataset(shard, "K", lambda K: np.where(np.arange(3)[:, None, None] == 1, np.nan, K))
    with pytest.raises(ShardError, match=r"dataset /K: 1 of 3 frames have impossible intrinsics, e.g. frame 1"):
        open_shard(shard)
    res = run(cnmprep_cli, ["verify", str(shard)])
    assert res.exit_code == 1 and "dataset /K" in res.output
    other = good_shard(tmp_path / "room2.h5", frames=3)

    def shear(T):
        T = T.copy()
        T[2, 0, 1] += 0.3
        return T

    edit_dataset(other, "cam_to_world", shear)
    problems = verify_shard(other)
    assert any("poses flagged valid are unusable, e.g. frame 2: not rigid" in p for p in problems), problems
    third = good_shard(tmp_path / "room3.h5", frames=3)

    def far(T):
        T = T.copy()
        T[0, :3, 3] = 1e30
        return T

    edit_dataset(third, "cam_to_world", far)
    with pytest.raises(ShardError, match="translation 1.73e\\+30 m above 1000 m"):
        open_shard(third)
    fourth = good_shard(tmp_path / "room4.h5", frames=3)
    edit_dataset(fourth, "frame_id", lambda ids: ids - 5)  # another writer's shard with negative frame ids
    with pytest.raises(ShardError, match="dataset /frame_id: frame ids are indices >= 0, got -5"):
        open_shard(fourth)


def test_frame_checks_refuse_absurd_settings():
    from cnmprep.errors import InputError

    with pytest.raises(InputError, match="max_translation"):
        FrameChecks(max_translation=float("nan"))
    with pytest.raises(InputError, match="small_color"):
        FrameChecks(small_color="stretch")


def test_check_shape_binds_names_across_calls_and_names_the_argument():
    import torch

    from cnmprep.errors import InputError, check_shape

    sizes = check_shape("ref_image", torch.zeros(2, 3, 8, 16), "B 3 H W", kind="f", tensor=True)
    assert sizes == {"B": 2, "H": 8, "W": 16}
    assert check_shape("src_images", torch.zeros(2, 4, 3, 8, 16), "B S 3 H W", sizes=sizes)["S"] == 4
    wrong = r"src_images: expected shape \(B=2, S, 3, H=8, W=16\), got \(2, 4, 3, 8, 15\)"
    with pytest.raises(InputError, match=wrong):
        check_shape("src_images", torch.zeros(2, 4, 3, 8, 15), "B S 3 H W", sizes=sizes)
    with pytest.raises(InputError, match=r"mask: expected dtype kind in 'f', got torch.bool"):
        check_shape("mask", torch.zeros(2, 8, 16, dtype=torch.bool), "B H W", kind="f")
    with pytest.raises(InputError, match="K: expected a torch.Tensor, got ndarray"):
        check_shape("K", np.eye(3), "3 3", tensor=True)
    with pytest.raises(InputError, match=r"pair: expected shape \(N, N\), got \(2, 3\)"):
        check_shape("pair", np.zeros((2, 3)), "N N")
    assert check_shape("u8", torch.zeros(2, dtype=torch.uint8), "*", kind="u") == {}
