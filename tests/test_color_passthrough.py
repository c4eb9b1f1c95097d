"""Colour without needless loss: source JPEGs stored as their bytes, lossless sources stored losslessly."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from cnmprep.cli.main import cli
from cnmprep.datasets.imageio import decode_jpeg, encode_jpeg, encode_png, read_color
from cnmprep.datasets.scannet import write_sens
from cnmprep.errors import InputError
from cnmprep.formats.color import LOSSLESS_DEFAULT
from cnmprep.formats.reader import open_shard
from cnmprep.formats.verify import verify_shard
from cnmprep.formats.writer import ShardWriter
from cnmprep.geometry.camera import intrinsics_matrix


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _sun3d_sequence(sun3d_frame, root):
    seq = root / "real_sun3d"
    for sub in ("image", "depth", "extrinsics"):
        (seq / sub).mkdir(parents=True)
    (seq / "image" / "0000000-000000000000.jpg").symlink_to(sun3d_frame / "SUN_color.jpg")
    (seq / "depth" / "0000000-000000000000.png").symlink_to(sun3d_frame / "SUN_depth.png")
    (seq / "intrinsics.txt").write_text("570.3 0 320\n0 570.3 240\n0 0 1\n")
    (seq / "extrinsics" / "20150101000000.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    return seq


def test_real_sun3d_jpeg_stored_bit_exact(sun3d_frame, tmp_path):
    seq = _sun3d_sequence(sun3d_frame, tmp_path / "raw")
    source = (sun3d_frame / "SUN_color.jpg").read_bytes()
    assert run("convert", seq, "-o", tmp_path / "native", "--workers", "1").exit_code == 0
    with open_shard(tmp_path / "native" / "real_sun3d.h5") as shard:
        assert shard.color_encoding == "jpeg"
        assert shard.color_jpeg(0) == source  # the file's bytes, no decode/encode cycle
        np.testing.assert_array_equal(shard[0]["color"], read_color(sun3d_frame / "SUN_color.jpg"))
    # --color jpeg passes the bytes through too; a resize has to re-encode
    assert run("convert", seq, "-o", tmp_path / "jpeg", "--color", "jpeg", "--workers", "1").exit_code == 0
    with open_shard(tmp_path / "jpeg" / "real_sun3d.h5") as shard:
        assert shard.color_jpeg(0) == source
    assert run("convert", seq, "-o", tmp_path / "small", "--size", "320x240", "--workers", "1").exit_code == 0
    with open_shard(tmp_path / "small" / "real_sun3d.h5") as shard:
        assert shard.color_encoding == "jpeg" and shard.color_jpeg(0) != source
        assert shard[0]["color"].shape == (240, 320, 3)
    # lossless storage on request: the decoded source, exactly
    assert run("convert", seq, "-o", tmp_path / "png", "--color", "png", "--workers", "1").exit_code == 0
    with open_shard(tmp_path / "png" / "real_sun3d.h5") as shard:
        assert shard.color_encoding == "png" and not verify_shard(shard.path)
        np.testing.assert_array_equal(shard[0]["color"], read_color(sun3d_frame / "SUN_color.jpg"))


def test_real_7scenes_png_stored_losslessly(sevenscenes_seq, tmp_path):
    out = tmp_path / "shards"
    result = run("convert", sevenscenes_seq, "-o", out, "--workers", "1")
    assert result.exit_code == 0, result.output
    with open_shard(out / "redkitchen_seq-01.h5") as shard:
        assert shard.color_encoding == LOSSLESS_DEFAULT == "png" and shard.config["color_encoding"] == "auto"
        for i in (0, 17, 49):
            path = sevenscenes_seq / f"frame-{shard.frame_ids[i]:06d}.color.png"
            np.testing.assert_array_equal(shard[i]["color"], read_color(path))
            assert shard.color_bytes(i) == path.read_bytes()  # the source PNG, untouched
    # resized: encoded losslessly (PNG of the resized image)
    small = run("convert", sevenscenes_seq, "-o", tmp_path / "small", "--size", "320x256", "--workers", "1")
    assert small.exit_code == 0, small.output
    with open_shard(tmp_path / "small" / "redkitchen_seq-01.h5") as shard:
        assert shard.color_encoding == "png" and shard[0]["color"].shape == (256, 320, 3)
    assert run("convert", sevenscenes_seq, "-o", tmp_path / "j", "--color", "jpeg", "--workers", "1").exit_code == 0
    with open_shard(tmp_path / "j" / "redkitchen_seq-01.h5") as shard:
        expected = read_color(sevenscenes_seq / f"frame-{shard.frame_ids[0]:06d}.color.png")
        assert shard.color_encoding == "jpeg" and np.abs(shard[0]["color"].astype(int) - expected).max() > 0


def test_sens_jpeg_passes_through_without_resampling(tmp_path):
    rng = np.random.default_rng(1)
    K = intrinsics_matrix(50.0, 50.0, 31.5, 23.5)
    jpegs = [encode_jpeg(rng.integers(0, 255, (48, 64, 3), np.uint8), 80) for _ in range(3)]
    depth = np.full((48, 64), 1200, np.uint16)
    path = tmp_path / "scene0100_00" / "scene0100_00.sens"
    path.parent.mkdir()
    write_sens(path, [(np.eye(4), jpeg, depth, i, i) for i, jpeg in enumerate(jpegs)], K_color=K, K_depth=K,
               color_size=(64, 48), depth_size=(64, 48))
    assert run("convert", path, "-o", tmp_path / "out", "--workers", "1").exit_code == 0
    with open_shard(tmp_path / "out" / "scene0100_00.h5") as shard:
        assert [shard.color_jpeg(i) for i in range(3)] == jpegs
        assert shard.config["color_encoding"] == "auto" and shard.color_encoding == "jpeg"


def test_writer_auto_and_png(tmp_path):
    rng = np.random.default_rng(2)
    color = rng.integers(0, 255, (6, 8, 3), np.uint8)
    frame = {"frame_id": 0, "depth": np.ones((6, 8)), "K": np.eye(3), "cam_to_world": np.eye(4)}
    with ShardWriter(tmp_path / "a.h5", scan="a", dataset="x", width=8, height=6, color_encoding="auto") as writer:
        writer.add_frame(**frame, color=color)  # a lossless source: PNG
        writer.add_frame(**(frame | {"frame_id": 1}), color_jpeg=encode_jpeg(color))
    with open_shard(tmp_path / "a.h5") as shard:
        assert shard.color_encoding == "png"
        np.testing.assert_array_equal(shard[0]["color"], color)
        np.testing.assert_array_equal(shard[1]["color"], decode_jpeg(encode_jpeg(color)))
    data = encode_jpeg(color, 70)
    with ShardWriter(tmp_path / "b.h5", scan="b", dataset="x", width=8, height=6, color_encoding="auto") as writer:
        writer.add_frame(**frame, color=decode_jpeg(data), color_jpeg=data)  # both: the bytes are stored
        writer.add_frame(**(frame | {"frame_id": 1}), color=color, color_lossless=True)
    with open_shard(tmp_path / "b.h5") as shard:
        assert shard.color_encoding == "jpeg" and shard.color_jpeg(0) == data
        assert not verify_shard(shard.path)
    png = encode_png(color, 9)
    with ShardWriter(tmp_path / "p.h5", scan="p", dataset="x", width=8, height=6, color_encoding="png") as writer:
        writer.add_frame(**frame, color=color, color_png=png)  # stored as given
        with pytest.raises(InputError, match="color_png: expected a 8x6 PNG, got 7x6"):
            writer.add_frame(**(frame | {"frame_id": 1}), color=color, color_png=encode_png(color[:, :7]))
        with pytest.raises(InputError, match="give the decoded image as color too"):
            writer.add_frame(**(frame | {"frame_id": 1}), color_jpeg=encode_jpeg(color), color_png=png)
    with open_shard(tmp_path / "p.h5") as shard:
        assert shard.color_bytes(0) == png and len(shard) == 1
    with pytest.raises(InputError, match="color_encoding must be one of"):
        ShardWriter(tmp_path / "c.h5", scan="c", dataset="x", width=8, height=6, color_encoding="webp")


def test_png_bytes_survive_convert_and_build_cnm(tmp_path):
    from cnmprep.synth import SynthConfig, generate_sequence, write_layout

    seq_dir = write_layout(generate_sequence(SynthConfig(seed=2, num_frames=3, width=64, height=48)),
                           tmp_path / "raw", "7scenes")
    assert run("convert", seq_dir, "-o", tmp_path / "shards", "--workers", "1").exit_code == 0
    result = run("build-cnm", tmp_path / "shards", "-o", tmp_path / "cnm", "--workers", "1")
    assert result.exit_code == 0, result.output
    with open_shard(tmp_path / "shards" / "synthroom_seq-01.h5") as a, \
            open_shard(tmp_path / "cnm" / "synthroom_seq-01.h5") as b:
        assert a.color_encoding == b.color_encoding == "png" and b.has_cnm
        for i in range(3):
            source = (seq_dir / f"frame-{a.frame_ids[i]:06d}.color.png").read_bytes()
            assert a.color_bytes(i) == b.color_bytes(i) == source
