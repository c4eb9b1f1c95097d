"""Pictures and curves of a tiny run: TensorBoard events, curves.png, ``cnmnet plot``, labelled preview
panels with GT and error maps, the evaluation's histogram and worst-frame panels, the GPU check's skip and
projection, and the validation normal metrics."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cnmnet.cli.main import cli
from cnmnet.evaluate import HISTOGRAM_NAME, WORST_DIR, evaluate
from cnmnet.plots import CURVES_NAME, plot_runs, run_curves
from cnmnet.previews import have_matplotlib, write_histogram, write_panel
from cnmnet.runlog import read_log
from cnmnet.train import VAL_METRICS, train
from cnmprep.errors import InputError

needs_matplotlib = pytest.mark.skipif(not have_matplotlib(), reason="matplotlib (a dependency) is not installed here")

sys.path.insert(0, str(Path(__file__).parent))
from test_data import write_toy_dataset  # noqa: E402
from test_train import small_config  # noqa: E402


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory) -> tuple[Path, list[Path]]:
    """Two 4-step DepthNet runs (CNM and depth-only) on the toy dataset, validated every 2 steps."""
    root = tmp_path_factory.mktemp("pictures")
    windows = write_toy_dataset(root / "toy", scans=2, frames=6)
    runs = []
    for name, supervision in (("cnm", "cnm"), ("depth_only", "none")):
        runs.append(train(small_config(windows, root / name, "train.stage=depthnet", "train.max_steps=4",
                                       "train.val_every=2", f"train.normal_supervision={supervision}")))
    return windows, runs


def _png(path: Path) -> np.ndarray:
    image = cv2.imread(str(path))
    assert image is not None, path
    return image


@needs_matplotlib
def test_every_run_writes_tensorboard_events_and_curves(tiny_runs):
    pytest.importorskip("tensorboard", reason="tensorboard (a dependency) is not installed in this environment")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    _, runs = tiny_runs
    for run in runs:
        events = list((run / "tensorboard").glob("events.out.tfevents.*"))
        assert events, run
        acc = EventAccumulator(str(run / "tensorboard"))
        acc.Reload()
        tags = acc.Tags()["scalars"]
        assert "train/depthnet/total" in tags and "val/depthnet/abs_rel" in tags
        assert "val/depthnet/normals_vs_gt_depth.mean" in tags
        steps = [e.step for e in acc.Scalars("train/depthnet/total")]
        assert steps == [1, 2, 3, 4]
        curves = _png(run / CURVES_NAME)
        assert curves.shape[0] >= 300 and curves.shape[1] >= 1000  # three readable panels


def test_validation_records_depth_and_normal_metrics(tiny_runs):
    _, runs = tiny_runs
    records = read_log(runs[0], "val")
    assert [r["step"] for r in records] == [2, 4]  # every 2 steps and at the end of the stage
    for record in records:
        assert record["frames"] > 0
        for key in ("abs_rel", "delta1", "normals_vs_gt_depth.mean", "normals_vs_cnm.mean"):
            assert key in VAL_METRICS and np.isfinite(record[key]), key
        assert 0 <= record["normals_vs_gt_depth.mean"] <= 180 and 0 <= record["delta1"] <= 1
    # the depth-only run validates against the CNM too (loaded for validation only)
    assert "normals_vs_cnm.mean" in read_log(runs[1], "val")[-1]


@needs_matplotlib
def test_run_curves_and_overlay(tiny_runs, tmp_path):
    _, runs = tiny_runs
    curves = run_curves(runs[0])
    assert [s for s, _ in curves["train"]] == [1, 2, 3, 4] and [s for s, _ in curves["val"]] == [2, 4]
    assert curves["stage_starts"] == [(0, "depthnet")]
    out = plot_runs(runs, tmp_path / "both.png", labels=["cnm", "depth only"], title="tiny")
    assert _png(out).shape[1] >= 1000
    with pytest.raises(InputError, match="2 labels for 1 runs"):
        plot_runs(runs[:1], tmp_path / "x.png", labels=["a", "b"])
    with pytest.raises(InputError, match="no training log"):
        plot_runs([tmp_path], tmp_path / "x.png")


@needs_matplotlib
def test_cnmnet_plot_command(tiny_runs, tmp_path):
    _, runs = tiny_runs
    out = tmp_path / "plots" / "overlay.png"
    result = CliRunner().invoke(cli, ["plot", *map(str, runs), "-o", str(out), "--label", "a", "--label", "b"])
    assert result.exit_code == 0, result.output
    assert out.is_file() and "wrote" in result.output
    result = CliRunner().invoke(cli, ["plot", str(runs[0]), "-o", str(out), "--label", "a", "--label", "b"])
    assert result.exit_code == 2 and "one per run" in result.output
    result = CliRunner().invoke(cli, ["plot", str(tmp_path), "-o", str(out)])
    assert result.exit_code == 1 and "no training log" in result.output


@needs_matplotlib
def test_panel_has_gt_and_error_maps_at_readable_size(tmp_path):
    h, w = 32, 64
    image = np.full((h, w, 3), 128, np.uint8)
    gt = np.full((h, w), 2.0, np.float32)
    gt[:, :8] = 0  # invalid GT column: black in the GT and error maps
    pred = np.full((h, w), 2.5, np.float32)  # relative error 0.25 everywhere
    with_gt = _png(write_panel(tmp_path / "a.png", image, pred, gt, np.full((h, w), 0.5, np.float32), title="t"))
    without = _png(write_panel(tmp_path / "b.png", image, pred))
    # image, pred, GT, error, P: five panels, wider than image + pred alone, and far above the 64 px maps
    assert with_gt.shape[1] > 2 * without.shape[1] and without.shape[0] >= 200
    no_valid = _png(write_panel(tmp_path / "c.png", image, pred, np.zeros((h, w), np.float32)))
    assert no_valid.shape == without.shape  # GT without a valid pixel: no GT / error panels
    with pytest.raises(InputError, match="pred_depth must be"):
        write_panel(tmp_path / "d.png", image, pred[:, :10])
    with pytest.raises(InputError, match="uint8"):
        write_panel(tmp_path / "d.png", image.astype(np.float32), pred)


@needs_matplotlib
def test_histogram_counts_missing_frames(tmp_path):
    out = write_histogram(tmp_path / "h.png", np.array([0.1, 0.2, np.nan, 0.15]), marks={"mean": 0.15})
    assert _png(out).shape[0] > 200


@needs_matplotlib
def test_infer_previews_are_labelled_panels(tiny_runs, tmp_path):
    windows, runs = tiny_runs
    previews = tmp_path / "previews"
    result = CliRunner().invoke(cli, ["infer", "--checkpoint", str(runs[0] / "depthnet.pt"), "--windows",
                                      str(windows), "-o", str(tmp_path / "p.h5"), "--previews", str(previews)])
    assert result.exit_code == 0, result.output
    pngs = sorted(previews.glob("*.png"))
    assert pngs
    panel = _png(pngs[0])
    assert panel.shape[0] >= 200 and panel.shape[1] >= 4 * 200  # image, pred, GT, error (no P: DepthNet only)


@needs_matplotlib
def test_evaluate_writes_histogram_and_worst_frames(tiny_runs, tmp_path):
    windows, runs = tiny_runs
    result = evaluate(runs[0] / "depthnet.pt", windows, tmp_path / "eval", worst_frames=2)
    assert (tmp_path / "eval" / HISTOGRAM_NAME).is_file()
    worst = sorted((tmp_path / "eval" / WORST_DIR).glob("*.png"))
    assert len(worst) == 2 and worst[0].name.startswith("01_")
    # the first is the frame with the highest abs.rel
    rows = result["per_frame"]
    top = max(rows, key=lambda r: r["abs_rel"])
    assert worst[0].name == f"01_{top['scan']}_{top['ref']:06d}.png"
    evaluate(runs[0] / "depthnet.pt", windows, tmp_path / "eval0", worst_frames=0)
    assert not (tmp_path / "eval0" / WORST_DIR).exists()


def test_gpu_check_skips_without_cuda_and_projects_hours():
    from benchmarks.gpu_check import main, projected_gpu_hours

    # 200 000 windows, batch 4: 50 000 steps per epoch, 18 epochs, at 10 steps/s = 25 h
    assert projected_gpu_hours(10.0, 200_000) == pytest.approx(25.0)
    with pytest.raises(ValueError):
        projected_gpu_hours(0.0, 200_000)
    if torch.cuda.is_available():
        pytest.skip("CUDA present: the check itself runs with python -m benchmarks.gpu_check")
    result = CliRunner().invoke(main, [])
    assert result.exit_code == 0 and "skipped" in result.output


def test_flat_baseline_normal_angle_is_the_tilt_of_the_surface():
    """The constant-depth baseline's normals are all (0, 0, -1): on a plane tilted by 30 degrees from facing the
    camera its normal angle is 30 degrees, on a fronto-parallel wall 0 (why a flat wall scores well in box
    rooms whose walls face the camera)."""
    from cnmnet.evaluate import frame_metrics

    h, w, f = 48, 64, 60.0
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                          indexing="ij")
    ray_y = (v - (h - 1) / 2) / f
    theta = np.radians(30.0)
    # plane through (0, 0, 2) with the camera-facing normal (0, -sin 30, -cos 30)
    tilted = 2 * np.cos(theta) / (np.sin(theta) * ray_y + np.cos(theta))
    flat = torch.full((h, w), 2.0)
    m = frame_metrics(flat, tilted.float(), K)
    assert m["normals_vs_gt_depth.mean"] == pytest.approx(30.0, abs=0.1)
    m = frame_metrics(flat, torch.full((h, w), 3.0), K)
    assert m["normals_vs_gt_depth.mean"] == pytest.approx(0.0, abs=1e-3)


def test_demo_explains_each_row_and_says_plainly_when_normals_lose(tmp_path):
    import json

    from tools.demo import explain

    def write(folder: Path, abs_rel: float, angle: float, median: float | None = None) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "metrics.json").write_text(json.dumps({"depth": {"abs_rel": abs_rel},
                                                         "normals_vs_gt_depth": {"mean": angle},
                                                         "settings": {"median": median}}))

    write(tmp_path, 0.16, 41.0)
    write(tmp_path / "baseline", 0.19, 33.6, median=2.12)
    lines = explain(tmp_path)
    assert len(lines) == 4 and "2.12 m" in lines[1] and "(0, 0, -1)" in lines[1]
    assert "ratio 0.84" in lines[2] and "uses the views" in lines[2]
    assert "WORSE" in lines[3] and "41.0 deg vs 33.6 deg" in lines[3]
    write(tmp_path, 0.20, 30.0)
    lines = explain(tmp_path)
    assert "NO BETTER" in lines[2] and "WORSE" not in lines[3] and "better than a wall" in lines[3]


def test_without_matplotlib_previews_fall_back_to_strips_and_figures_are_skipped(tiny_runs, tmp_path, monkeypatch,
                                                                                 capsys):
    import cnmnet.previews
    from cnmnet.infer import infer

    windows, runs = tiny_runs
    monkeypatch.setattr(cnmnet.previews, "have_matplotlib", lambda: False)
    infer(runs[0] / "depthnet.pt", windows, tmp_path / "p.h5", previews=tmp_path / "prev")
    strip = _png(sorted((tmp_path / "prev").glob("*.png"))[0])
    assert strip.shape[1] == 2 * strip.shape[0] * 2  # image | depth, each 64 x 32
    evaluate(runs[0] / "depthnet.pt", windows, tmp_path / "eval")
    assert (tmp_path / "eval" / "metrics.json").is_file() and not (tmp_path / "eval" / HISTOGRAM_NAME).exists()
    assert "matplotlib is not installed" in capsys.readouterr().err
