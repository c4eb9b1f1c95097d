"""Release compatibility: the parameter table, import-official (layouts, mismatches, CLI) and our checkpoints."""

from __future__ import annotations

import pytest
import torch
from click.testing import CliRunner

from cnmnet.cli.import_official import command as import_command
from cnmnet.model import CNMNet, ModelConfig
from cnmnet.official import (
    CheckpointError,
    expected_shapes,
    import_official_checkpoint,
    load_checkpoint,
    official_parameter_table,
    read_official_checkpoint,
    save_checkpoint,
)
from cnmprep.errors import InputError

SMALL = ModelConfig(width=0.125, num_planes=16)


def _read_table(path) -> list[tuple[str, str, tuple[int, ...]]]:
    rows = []
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        module, key, shape = line.split("\t")
        dims = shape.strip("[]")
        rows.append((module, key, tuple(int(d) for d in dims.split(",")) if dims else ()))
    return rows


def _random_state(component: str, seed: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in expected_shapes()[component].items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(seed, dtype=torch.long)
        else:
            state[key] = torch.randn(shape, generator=generator) if shape else torch.tensor(1.0)
    return state


@pytest.fixture(scope="module")
def release_refine_state() -> dict[str, torch.Tensor]:
    return _random_state("refine_net", 2)


def test_model_state_dict_equals_the_release_table(reference_dir):
    published = _read_table(reference_dir / "cnmnet_official_params.tsv")
    generated = official_parameter_table()
    assert len(published) == 240
    assert generated == published  # every key, shape and the order


def test_parameter_counts_of_the_release():
    counts = {"depthnet": 0, "refinenet": 0}
    for module, key, shape in official_parameter_table():
        if not key.endswith(("running_mean", "running_var", "num_batches_tracked")):
            counts[module] += int(torch.Size(shape).numel())
    assert counts == {"depthnet": 33_898_500, "refinenet": 10_776_066}


def test_import_release_layout_with_module_prefix_round_trip(tmp_path, release_refine_state):
    depth_state = _random_state("depth_net", 1)
    release = {"depth_network_state_dict": {f"module.{k}": v for k, v in depth_state.items()},
               "depth_refine_network_state_dict": {f"module.{k}": v for k, v in release_refine_state.items()},
               "epoch": 6}
    torch.save(release, tmp_path / "release.pth")
    report = import_official_checkpoint(tmp_path / "release.pth", tmp_path / "ours.pt")
    assert report.ok and report.components == ["depth_net", "refine_net"]
    model, ckpt = load_checkpoint(tmp_path / "ours.pt")
    assert ckpt["format"] == "cnmnet-checkpoint" and ckpt["version"] == 1 and ckpt["preprocessing"] == "release"
    assert ModelConfig.from_dict(ckpt["model_config"]) == ModelConfig()
    for key, value in depth_state.items():
        assert torch.equal(model.depth_net.state_dict()[key], value), key
    for key, value in release_refine_state.items():
        assert torch.equal(model.refine_net.state_dict()[key], value), key
    assert not model.training


def test_plain_refinenet_state_dict_is_recognised(tmp_path, release_refine_state):
    torch.save(release_refine_state, tmp_path / "refine.pth")
    assert list(read_official_checkpoint(tmp_path / "refine.pth")) == ["refine_net"]


def test_mismatches_are_reported_one_line_each_and_nothing_is_written(tmp_path, release_refine_state):
    broken = {f"module.{k}": v for k, v in release_refine_state.items()}
    broken["module.prob.0.weight"] = torch.zeros(1, 32, 3, 3)
    del broken["module.conv2.1.bias"]
    broken["module.extra.weight"] = torch.zeros(2)
    torch.save({"depth_refine_network_state_dict": broken}, tmp_path / "broken.pth")
    report = import_official_checkpoint(tmp_path / "broken.pth", tmp_path / "ours.pt")
    assert report.problems == [
        "refine_net: missing key conv2.1.bias (expected shape [256])",
        "refine_net: wrong shape for prob.0.weight: expected [1, 64, 3, 3], got [1, 32, 3, 3]",
        "refine_net: unexpected key extra.weight",
    ]
    assert report.output is None and not (tmp_path / "ours.pt").exists()
    result = CliRunner().invoke(import_command, [str(tmp_path / "broken.pth"), "-o", str(tmp_path / "ours.pt")])
    assert result.exit_code == 1
    assert "refine_net: missing key conv2.1.bias (expected shape [256])" in result.output
    assert "3 mismatches" in result.output
    assert not (tmp_path / "ours.pt").exists()


def test_cli_writes_resumes_and_overwrites(tmp_path, release_refine_state):
    torch.save({"depth_refine_network_state_dict": release_refine_state}, tmp_path / "refine.pth")
    out = tmp_path / "out" / "refine.pt"
    runner = CliRunner()
    first = runner.invoke(import_command, [str(tmp_path / "refine.pth"), "-o", str(out)])
    assert first.exit_code == 0, first.output
    assert "wrote refine_net" in first.output
    stamp = out.stat().st_mtime_ns
    again = runner.invoke(import_command, [str(tmp_path / "refine.pth"), "-o", str(out)])
    assert again.exit_code == 0 and "already imported" in again.output
    assert out.stat().st_mtime_ns == stamp
    redo = runner.invoke(import_command, [str(tmp_path / "refine.pth"), "-o", str(out), "--overwrite"])
    assert redo.exit_code == 0 and "wrote refine_net" in redo.output
    model, ckpt = load_checkpoint(out)
    assert ckpt["components"] == ["refine_net"]
    assert torch.equal(model.refine_net.prob[0].weight, release_refine_state["prob.0.weight"])
    (tmp_path / "other.pt").write_text("not a checkpoint")
    clobber = runner.invoke(import_command, [str(tmp_path / "refine.pth"), "-o", str(tmp_path / "other.pt")])
    assert clobber.exit_code == 1 and "without --overwrite" in clobber.output
    assert (tmp_path / "other.pt").read_text() == "not a checkpoint"
    usage = runner.invoke(import_command, [str(tmp_path / "refine.pth")])
    assert usage.exit_code == 2


def test_unreadable_and_unknown_layouts_fail_clearly(tmp_path):
    (tmp_path / "junk.pth").write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="junk.pth: cannot be read"):
        read_official_checkpoint(tmp_path / "junk.pth")
    torch.save({"weights": [1, 2]}, tmp_path / "odd.pth")
    with pytest.raises(CheckpointError, match="odd.pth: unknown layout"):
        read_official_checkpoint(tmp_path / "odd.pth")
    torch.save({"state_dict": {"conv1.0.weight": torch.zeros(1)}}, tmp_path / "depth_only.pth")
    assert list(read_official_checkpoint(tmp_path / "depth_only.pth")) == ["depth_net"]
    report = import_official_checkpoint(tmp_path / "depth_only.pth", tmp_path / "x.pt")
    assert "depth_net: wrong shape for conv1.0.weight: expected [128, 67, 7, 7], got [1]" in report.problems
    assert "depth_net: missing key conv1.1.weight (expected shape [128])" in report.problems


def test_save_and_load_our_checkpoint(tmp_path):
    torch.manual_seed(3)
    model = CNMNet(SMALL)
    path = save_checkpoint(tmp_path / "ckpt" / "model.pt", model, SMALL, epoch=2, loss_config={"form": "paper"})
    loaded, ckpt = load_checkpoint(path)
    assert ckpt["epoch"] == 2 and ckpt["loss_config"] == {"form": "paper"}
    assert loaded.config == SMALL
    original = model.state_dict()
    assert all(torch.equal(v, original[k]) for k, v in loaded.state_dict().items())
    assert list(tmp_path.joinpath("ckpt").iterdir()) == [path]  # no temp file left behind
    with pytest.raises(InputError, match="reserved"):
        save_checkpoint(tmp_path / "bad.pt", model, SMALL, format="other")
    with pytest.raises(InputError, match="differs from the model"):
        save_checkpoint(tmp_path / "bad.pt", model, ModelConfig())
    ckpt["model_config"] = ModelConfig(width=0.25, num_planes=16).to_dict()
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="mismatch.pt: weights do not match model_config"):
        load_checkpoint(tmp_path / "mismatch.pt")
    torch.save({"depth_network_state_dict": {}}, tmp_path / "release.pt")
    with pytest.raises(CheckpointError, match="import-official"):
        load_checkpoint(tmp_path / "release.pt")
    ckpt["version"] = 7
    torch.save(ckpt, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="version 7"):
        load_checkpoint(tmp_path / "future.pt")


def test_a_checkpoint_is_fsynced_before_and_after_its_rename(tmp_path, monkeypatch):
    """save_checkpoint goes through cnmprep.files.atomic_replace: the temporary file is fsynced before it is
    renamed (so a crash cannot leave a renamed but empty checkpoint), then the folder."""
    import os
    import stat

    real, seen = os.fsync, []

    def fsync(fd):
        seen.append((path.exists(), stat.S_ISDIR(os.fstat(fd).st_mode)))
        real(fd)

    path = tmp_path / "model.pt"
    monkeypatch.setattr(os, "fsync", fsync)
    save_checkpoint(path, CNMNet(SMALL), SMALL)
    assert seen == [(False, False), (True, True)]  # the file before the rename, the folder after


def test_pickled_extras_need_trust_pickle(tmp_path, release_refine_state):
    from pathlib import PurePosixPath

    torch.save({"depth_refine_network_state_dict": release_refine_state, "args": PurePosixPath("/data")},
               tmp_path / "pickled.pth")
    runner = CliRunner()
    refused = runner.invoke(import_command, [str(tmp_path / "pickled.pth"), "-o", str(tmp_path / "a.pt")])
    assert refused.exit_code == 1 and "--trust-pickle" in refused.output
    trusted = runner.invoke(import_command, [str(tmp_path / "pickled.pth"), "-o", str(tmp_path / "a.pt"),
                                             "--trust-pickle"])
    assert trusted.exit_code == 0, trusted.output
