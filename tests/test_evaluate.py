"""Evaluation protocol (resize, clip, mask, per-frame mean), normal metrics, the baseline, and the CLIs."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cnmnet.cli.evaluate import command as evaluate_command
from cnmnet.cli.train import command as train_command
from cnmnet.evaluate import evaluate, format_table, frame_metrics
from cnmnet.metrics import depth_metrics
from cnmprep.errors import InputError
from cnmprep.formats.reader import open_shard

sys.path.insert(0, str(Path(__file__).parent))
from test_data import render_toy_frame, write_toy_dataset  # noqa: E402

SMALL = ["--size", "64x32", "--width", "0.125", "--set", "model.num_planes=8", "--batch-size", "2",
         "--workers", "0", "--quiet", "--lr", "1e-3"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), scans=2, frames=6)


@pytest.fixture(scope="module")
def checkpoint(toy, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("run") / "run"
    result = CliRunner().invoke(train_command, ["-o", str(run), "--train-windows", str(toy), "--max-steps", "1",
                                                "--set", "data.train_split=train", *SMALL])
    assert result.exit_code == 0, result.output
    return run / "joint.pt"


def test_constant_baseline_matches_direct_computation(toy):
    result = evaluate(None, toy, baseline="constant-median", median=2.0, split="val", max_depth=4.0)
    shard = open_shard(toy.parent / "shards" / "toy_1.h5")
    expected = [depth_metrics(np.full((64, 96), 2.0), shard.read(shard.index_of(10 * i))["depth"], 0.3, 4.0)
                for i in range(1, 5)]
    assert result["frames"] == 4 and result["frames_without_valid_depth"] == 0
    for key in ("abs_rel", "rmse", "delta1", "scale_inv"):
        assert result["depth"][key] == pytest.approx(np.mean([m[key] for m in expected]))
    assert [(r["scan"], r["ref"]) for r in result["per_frame"]] == [("toy_1", 10 * i) for i in range(1, 5)]
    # back wall beyond 4 m is excluded: with max_depth 8 the numbers change
    wider = evaluate(None, toy, baseline="constant-median", median=2.0, split="val", normals=False)
    assert wider["depth"]["abs_rel"] != pytest.approx(result["depth"]["abs_rel"])
    assert "normals_vs_gt_depth" not in wider


def test_frame_metrics_resizes_and_scores_normals():
    K = np.array([[86.4, 0, 47.5], [0, 86.4, 31.5], [0, 0, 1]])
    fr = render_toy_frame(np.eye(4), K, 96, 64)
    gt = torch.from_numpy(fr["depth"])
    cnm = torch.from_numpy(fr["normal"]).permute(2, 0, 1)
    perfect = frame_metrics(gt, gt, torch.from_numpy(K), cnm)
    assert perfect["abs_rel"] == pytest.approx(0.0) and perfect["delta1"] == 1.0
    assert perfect["normals_vs_gt_depth.mean"] == pytest.approx(0.0, abs=1e-3)
    assert perfect["normals_vs_cnm.median"] < 1.0  # window fits straddling edges are the only errors
    # a constant prediction at half resolution is resized to the GT size before scoring
    half = frame_metrics(torch.full((32, 48), 2.5), gt, torch.from_numpy(K), None, normals=False)
    assert half == pytest.approx(depth_metrics(np.full((64, 96), 2.5), fr["depth"]))
    with pytest.raises(InputError, match=r"\(H, W\)"):
        frame_metrics(gt[None], gt, torch.from_numpy(K))


def test_model_evaluation_writes_outputs_and_uses_training_median(checkpoint, toy, tmp_path):
    out = tmp_path / "eval"
    result = evaluate(checkpoint, toy, out, split="val")
    assert result["frames"] == 4 and result["settings"]["network_size"] == [64, 32]
    assert set(result) >= {"depth", "normals_vs_gt_depth", "normals_vs_cnm", "settings"}
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["depth"]["abs_rel"] == pytest.approx(result["depth"]["abs_rel"])
    rows = list(csv.DictReader(open(out / "per_frame.csv")))
    assert len(rows) == 4 and float(rows[0]["abs_rel"]) == pytest.approx(result["per_frame"][0]["abs_rel"])
    baseline = evaluate(checkpoint, toy, split="val", baseline="constant-median", normals=False)
    median = torch.load(checkpoint, weights_only=True)["train_depth_median"]
    assert baseline["settings"]["median"] == pytest.approx(median)
    table = format_table({"model": result, "constant median": baseline})
    assert table.splitlines()[0] == "| metric | model | constant median |"
    assert "| abs.rel |" in table and "normal vs CNM mean (deg)" in table


def test_evaluate_cli(checkpoint, toy, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli"
    args = ["--checkpoint", str(checkpoint), "--windows", str(toy), "-o", str(out), "--split", "val",
            "--with-baseline", "--max-windows", "2"]
    first = runner.invoke(evaluate_command, args)
    assert first.exit_code == 0, first.output
    assert "| metric | model | constant median |" in first.output
    assert json.loads((out / "metrics.json").read_text())["frames"] == 2
    assert (out / "baseline" / "metrics.json").exists()
    again = runner.invoke(evaluate_command, args)
    assert again.exit_code == 0 and "already evaluated" in again.output
    bad = tmp_path / "bad.jsonl"
    bad.write_text("{nope\n")
    failed = runner.invoke(evaluate_command, ["--checkpoint", str(checkpoint), "--windows", str(bad)])
    assert failed.exit_code == 1 and "line 1: not valid JSON" in failed.output
    usage = runner.invoke(evaluate_command, ["--windows", str(toy)])
    assert usage.exit_code == 2
    compare = runner.invoke(evaluate_command, ["--checkpoint", str(checkpoint), "--windows", str(toy), "--split", "val",
                                               "--compare-baseline", str(toy), "--no-normals", "--max-windows", "1"])
    assert compare.exit_code == 0 and "constant median" in compare.output and "baseline depth" in compare.output


def test_train_cli_resumes_and_refuses_bad_settings(toy, tmp_path):
    runner = CliRunner()
    run = tmp_path / "run"
    args = ["-o", str(run), "--train-windows", str(toy), "--max-steps", "1", "--stage", "depthnet", *SMALL]
    first = runner.invoke(train_command, args)
    assert first.exit_code == 0, first.output
    assert (run / "depthnet.pt").exists() and (run / "config.yaml").exists()
    mtime = (run / "depthnet.pt").stat().st_mtime_ns
    again = runner.invoke(train_command, args)
    assert again.exit_code == 0 and "resuming" in again.output
    assert (run / "depthnet.pt").stat().st_mtime_ns == mtime  # finished work is not redone
    redo = runner.invoke(train_command, [*args, "--overwrite"])
    assert redo.exit_code == 0 and (run / "depthnet.pt").stat().st_mtime_ns != mtime
    bad = runner.invoke(train_command, ["-o", str(tmp_path / "x"), "--train-windows", str(toy),
                                        "--set", "train.nope=1"])
    assert bad.exit_code == 1 and "unknown setting" in bad.output
    usage = runner.invoke(train_command, ["--stage", "everything"])
    assert usage.exit_code == 2


def test_evaluate_cli_keeps_the_same_settings_and_refuses_others(toy, tmp_path):
    """A re-run into the same folder with the same settings shows the kept result; with other settings it is
    refused (exit 1, one line naming metrics.json and the differences) unless --overwrite, which recomputes.
    It used to print the old number whatever the new settings."""
    runner = CliRunner()
    out = tmp_path / "eval"

    def run(*extra):
        return runner.invoke(evaluate_command, ["--baseline", "constant-median", "--windows", str(toy), "-o",
                                                str(out), "--no-verify", "--no-normals", "--split", "val", *extra])

    first = run("--median", "1.0")
    assert first.exit_code == 0, first.output
    abs_rel = json.loads((out / "metrics.json").read_text())["depth"]["abs_rel"]
    kept = run("--median", "1.0")
    assert kept.exit_code == 0 and "already evaluated" in kept.output and f"{abs_rel:.4f}" in kept.output
    for extra, change in ((["--median", "3.0"], "median 1.0 -> 3.0"),
                          (["--median", "1.0", "--max-depth", "4"], "max_depth 8.0 -> 4.0"),
                          (["--median", "1.0", "--split", "train"], "split 'val' -> 'train'")):
        refused = run(*extra)
        assert refused.exit_code == 1, refused.output
        (line,) = refused.output.strip().splitlines()
        assert line.startswith(f"Error: {out / 'metrics.json'}: evaluated with other settings (") and change in line
        assert "--overwrite" in line
    assert json.loads((out / "metrics.json").read_text())["depth"]["abs_rel"] == abs_rel
    redone = run("--median", "3.0", "--overwrite")
    assert redone.exit_code == 0, redone.output
    assert json.loads((out / "metrics.json").read_text())["settings"]["median"] == 3.0
    assert run("--median", "3.0").exit_code == 0
    # a metrics.json written before requests were recorded is compared on the settings it holds
    saved = json.loads((out / "metrics.json").read_text())
    del saved["settings"]["request"]
    (out / "metrics.json").write_text(json.dumps(saved))
    assert run("--median", "3.0").exit_code == 0
    assert "median 3.0 -> 1.0" in run("--median", "1.0").output
