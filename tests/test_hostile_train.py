"""Hostile input, class 8: training re-runs. A larger --max-steps continues the run to the new total or
refuses clearly, never silently rewriting config.yaml; a torn last line of log.jsonl is repaired on resume."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import yaml
from hostile_helpers import cnmnet_cli, run

from cnmnet.official import load_checkpoint
from cnmnet.runlog import read_log
from cnmnet.train import train
from cnmprep.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))
from test_data import write_toy_dataset  # noqa: E402
from test_train import small_config  # noqa: E402


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), scans=2, frames=5)


def _steps(run_dir: Path) -> tuple[str, int, bool]:
    _, ckpt = load_checkpoint(run_dir / "last.pt")
    return ckpt["stage"], int(ckpt["stage_step"]), bool(ckpt["stage_done"])


def test_a_larger_max_steps_continues_a_finished_stage(toy, tmp_path):
    run_dir = tmp_path / "run"
    train(small_config(toy, run_dir, "train.stage=depthnet", "train.max_steps=2"))
    assert _steps(run_dir) == ("depthnet", 2, True)
    train(small_config(toy, run_dir, "train.stage=depthnet", "train.max_steps=4"), resume=True)
    assert _steps(run_dir) == ("depthnet", 4, True)
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["train"]["max_steps"] == 4
    assert [r["stage_step"] for r in read_log(run_dir)] == [1, 2, 3, 4]


def test_a_larger_max_steps_that_would_reopen_an_earlier_stage_is_refused(toy, tmp_path):
    run_dir = tmp_path / "run"
    train(small_config(toy, run_dir, "train.max_steps=1"))
    before = (run_dir / "config.yaml").read_text()
    with pytest.raises(InputError, match="stage depthnet finished after 1 steps; the new settings make it 3 steps"):
        train(small_config(toy, run_dir, "train.max_steps=3"), resume=True)
    assert (run_dir / "config.yaml").read_text() == before  # never silently rewritten


def test_fewer_steps_than_trained_or_other_settings_are_refused(toy, tmp_path):
    run_dir = tmp_path / "run"
    train(small_config(toy, run_dir, "train.stage=depthnet", "train.max_steps=3"))
    before = (run_dir / "config.yaml").read_text()
    with pytest.raises(InputError, match="has already trained 3 steps, more than the new total 2"):
        train(small_config(toy, run_dir, "train.stage=depthnet", "train.max_steps=2"), resume=True)
    with pytest.raises(InputError, match=r"trained with other settings \(optim.lr 0.001 -> 0.01\)"):
        train(small_config(toy, run_dir, "train.stage=depthnet", "train.max_steps=3", "optim.lr=1e-2"), resume=True)
    assert (run_dir / "config.yaml").read_text() == before


def test_the_cli_refuses_in_one_line(toy, tmp_path):
    run_dir = tmp_path / "run"
    args = ["train", "--train-windows", str(toy), "--set", "data.train_split=train", "--set", "data.width=64",
            "--set", "data.height=32", "--workers", "0", "--width", "0.125", "--set", "model.num_planes=8",
            "--batch-size", "2", "-o", str(run_dir), "--quiet"]
    first = run(cnmnet_cli, [*args, "--max-steps", "1"])
    assert first.exit_code == 0, first.output
    again = run(cnmnet_cli, [*args, "--max-steps", "2"])
    assert again.exit_code == 1 and "a finished stage cannot be re-opened" in again.output, again.output
    assert "Traceback" not in again.output


def test_a_torn_last_log_line_is_repaired_on_resume(toy, tmp_path):
    from cnmnet.train import TrainingInterrupted

    run_dir = tmp_path / "run"
    config = small_config(toy, run_dir, "train.stage=depthnet", "train.max_steps=4")
    with pytest.raises(TrainingInterrupted):
        train(config, stop_after_steps=2)
    log = run_dir / "log.jsonl"
    log.write_bytes(log.read_bytes() + b'{"kind": "train", "stage": "depth')  # a kill in the middle of a write
    assert [r["step"] for r in read_log(run_dir)] == [1, 2]  # the torn last line is skipped when reading
    train(config, resume=True)
    assert [r["step"] for r in read_log(run_dir)] == [1, 2, 3, 4]
    assert all(line.startswith("{") and line.endswith("}") for line in log.read_text().splitlines())


def test_a_damaged_line_before_the_last_is_reported(tmp_path):
    (tmp_path / "log.jsonl").write_text('{"kind": "train", "step": 1}\n{torn\n{"kind": "train", "step": 2}\n')
    with pytest.raises(InputError, match="record 2 is not a JSON object"):
        read_log(tmp_path)
