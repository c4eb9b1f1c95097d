"""Inference: predictions file layout and order, previews, re-runs, and the release preprocessing of imported
checkpoints."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cnmnet.cli.infer import command as infer_command
from cnmnet.data import read_windows, scale_intrinsics_release
from cnmnet.infer import Predictor, infer
from cnmnet.model import CNMNet, ModelConfig
from cnmnet.official import save_checkpoint
from cnmnet.train import train
from cnmprep.errors import InputError
from cnmprep.formats.predictions import read_predictions
from cnmprep.formats.reader import open_shard

sys.path.insert(0, str(Path(__file__).parent))
from test_data import write_toy_dataset  # noqa: E402
from test_train import small_config  # noqa: E402


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), scans=2, frames=5)


@pytest.fixture(scope="module")
def checkpoint(toy, tmp_path_factory) -> Path:
    run = train(small_config(toy, tmp_path_factory.mktemp("run") / "run", "train.max_steps=1"))
    return run / "joint.pt"


def test_infer_cli_writes_windows_in_file_order(checkpoint, toy, tmp_path):
    out, previews = tmp_path / "pred.h5", tmp_path / "previews"
    result = CliRunner().invoke(infer_command, ["--checkpoint", str(checkpoint), "--windows", str(toy), "-o", str(out),
                                                "--previews", str(previews)])
    assert result.exit_code == 0, result.output
    pred = read_predictions(out)
    windows = read_windows(toy)
    assert pred.depth.shape == (6, 32, 64) and pred.depth.dtype == np.float32
    assert pred.occlusion.shape == (6, 32, 64) and pred.occlusion.dtype == np.float32
    assert pred.ref.tolist() == [w.ref for w in windows]
    assert pred.scan == [w.scan for w in windows]
    assert (pred.depth > 0).all() and ((pred.occlusion >= 0) & (pred.occlusion <= 1)).all()
    assert pred.attrs["refined"] and pred.attrs["preprocessing"] == "exact"
    shard = open_shard(windows[0].shard)
    np.testing.assert_allclose(pred.cam_to_world[0], shard.cam_to_world[shard.index_of(windows[0].ref)])
    assert sorted(p.name for p in previews.glob("*.png"))[0] == "toy_0_000010.png"
    assert len(list(previews.glob("*.png"))) == 6
    mtime = out.stat().st_mtime_ns
    again = CliRunner().invoke(infer_command, ["--checkpoint", str(checkpoint), "--windows", str(toy), "-o", str(out)])
    assert again.exit_code == 0 and "already complete" in again.output and out.stat().st_mtime_ns == mtime


def test_depthnet_only_checkpoint_is_not_refined(toy, tmp_path):
    run = train(small_config(toy, tmp_path / "run", "train.max_steps=1", "train.stage=depthnet"))
    out = infer(run / "depthnet.pt", toy, tmp_path / "p.h5", split="val")
    pred = read_predictions(out)
    assert not pred.attrs["refined"] and pred.occlusion is None and pred.depth.shape[0] == 3


def test_imported_checkpoint_uses_release_preprocessing(toy, tmp_path):
    config = ModelConfig(width=0.125, num_planes=8)
    path = save_checkpoint(tmp_path / "imported.pt", CNMNet(config), config, source="official release checkpoint x")
    predictor = Predictor(path, device="cpu")
    assert (predictor.size, predictor.preprocessing, predictor.num_sources) == ((256, 192), "release", 2)
    out = infer(path, toy, tmp_path / "imported.h5", size=(64, 32), split="val")
    pred = read_predictions(out)
    w = read_windows(toy, split="val")[0]
    K = open_shard(w.shard).K[0]
    np.testing.assert_allclose(pred.K[0], scale_intrinsics_release(K, (96, 64), (64, 32)), rtol=1e-6)
    with pytest.raises(InputError, match="multiples of 32"):
        Predictor(path, device="cpu", size=(100, 32))
    with pytest.raises(InputError, match=r"\.h5"):
        infer(path, toy, tmp_path / "out.npz")


def test_infer_keeps_the_same_settings_and_refuses_others(checkpoint, toy, tmp_path):
    """An existing complete predictions file is kept for the same checkpoint, windows, split and size; other
    settings are refused (exit 1, naming the file and the differences) unless --overwrite. It used to be
    returned whatever settings produced it."""
    runner = CliRunner()
    out = tmp_path / "pred.h5"
    args = ["--checkpoint", str(checkpoint), "--windows", str(toy), "-o", str(out)]
    assert runner.invoke(infer_command, [*args, "--split", "val"]).exit_code == 0
    assert len(read_predictions(out)) == 3
    mtime = out.stat().st_mtime_ns
    kept = runner.invoke(infer_command, [*args, "--split", "val", "--size", "64x32"])  # the checkpoint's size
    assert kept.exit_code == 0 and "already complete" in kept.output and out.stat().st_mtime_ns == mtime
    for extra, change in ((["--split", "train"], "split 'val' -> 'train'"), ([], "split 'val' -> None"),
                          (["--split", "val", "--size", "128x64"], "size [64, 32] -> [128, 64]")):
        refused = runner.invoke(infer_command, [*args, *extra])
        assert refused.exit_code == 1, refused.output
        (line,) = refused.output.strip().splitlines()
        assert line.startswith(f"Error: {out}: predicted with other settings (") and change in line
        assert out.stat().st_mtime_ns == mtime
    with pytest.raises(InputError, match="predicted with other settings"):
        infer(checkpoint, toy, out)
    redone = runner.invoke(infer_command, [*args, "--overwrite"])
    assert redone.exit_code == 0 and len(read_predictions(out)) == 6
