"""Run configs and training: stages, frozen DepthNet, run folder rules, exact resume after an interruption."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
import yaml

from cnmnet.config import RunConfig, apply_overrides, config_from_dict, load_config, save_config
from cnmnet.official import load_checkpoint
from cnmnet.runlog import read_log
from cnmnet.train import TrainingInterrupted, train
from cnmprep.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))
from test_data import write_toy_dataset  # noqa: E402


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), scans=2, frames=6)


def small_config(windows: Path, run_dir: Path, *extra: str) -> RunConfig:
    return apply_overrides(RunConfig(), [
        f"data.train_windows={windows}", "data.train_split=train", f"data.val_windows={windows}",
        "data.val_split=val", "data.width=64", "data.height=32", "data.num_workers=0", "model.width=0.125",
        "model.num_planes=8", "train.batch_size=2", f"train.run_dir={run_dir}", "train.log_every=1",
        "train.progress=false", "train.checkpoint_every=2", "optim.lr=1e-3", *extra])


def test_defaults_are_the_papers():
    c = RunConfig()
    assert (c.optim.lr, c.optim.betas, c.optim.weight_decay) == (1e-4, [0.9, 0.999], 1e-5)
    assert [c.epochs(s) for s in c.stages()] == [6, 6, 6] and c.stages() == ["depthnet", "refinenet", "joint"]
    assert (c.loss.form, c.loss.normal_weight, c.loss.occlusion_weight, c.loss.refine_normal_weight) == \
        ("paper", 1.0, 0.2, 1.0)
    assert (c.data.width, c.data.height, c.data.num_sources, c.model.num_planes) == (256, 192, 2, 64)
    c.validate()


def test_yaml_and_toml_load_with_overrides(tmp_path):
    y = tmp_path / "run.yaml"
    y.write_text("train:\n  stage: depthnet\n  max_steps: 7\nmodel:\n  width: 0.25\n")
    c = load_config(y)
    assert (c.train.stage, c.train.max_steps, c.model.width) == ("depthnet", 7, 0.25)
    assert c.model.pixel_convention == "centred" and c.train.batch_size == 4  # defaults kept
    t = tmp_path / "run.toml"
    t.write_text('[data]\nwidth = 320\ndepth_range = [0.1, 5.0]\n[optim]\nlr = 2e-4\n')
    c = apply_overrides(load_config(t), ["optim.lr=3e-4", "train.amp=false", "data.preprocessing=release"])
    assert (c.data.width, c.data.depth_range, c.optim.lr, c.train.amp, c.data.preprocessing) == \
        (320, [0.1, 5.0], 3e-4, False, "release")
    saved = save_config(c, tmp_path / "out" / "config.yaml")
    assert load_config(saved) == c
    assert config_from_dict(yaml.safe_load(saved.read_text())) == c


@pytest.mark.parametrize("text, problem", [
    ("train:\n  stages: all\n", "unknown setting.*train.stages"),
    ("trainer: {}\n", "unknown section"),
    ("train:\n  max_steps: many\n", "train.max_steps: expected an integer"),
    ("model:\n  width: -1\n", "width"),
    ("train: [1, 2\n", "cannot parse"),
])
def test_bad_config_files_name_the_file_and_setting(tmp_path, text, problem):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(InputError, match=problem) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_bad_overrides_and_values():
    with pytest.raises(InputError, match="section.field=value"):
        apply_overrides(RunConfig(), ["max_steps=3"])
    with pytest.raises(InputError, match="multiples of 32"):
        apply_overrides(RunConfig(), ["data.width=100"]).validate()
    with pytest.raises(InputError, match="train.stage"):
        apply_overrides(RunConfig(), ["train.stage=everything"]).validate()
    with pytest.raises(InputError, match="num_sources"):
        apply_overrides(RunConfig(), ["data.num_sources=3"]).validate()


@pytest.mark.parametrize("override, expected", [
    ("optim.lr=nan", "optim.lr: expected a finite number > 0, got nan"),
    ("optim.lr=inf", "optim.lr: expected a finite number > 0, got inf"),
    ("optim.lr=0", "optim.lr: expected a finite number > 0, got 0.0"),
    ("optim.weight_decay=nan", "optim.weight_decay: expected a finite number >= 0, got nan"),
    ("optim.weight_decay=-1", "optim.weight_decay: expected a finite number >= 0, got -1.0"),
    ("optim.grad_clip=nan", "optim.grad_clip: expected a finite number >= 0 (0 = no clipping), got nan"),
    ("optim.grad_clip=-1", "optim.grad_clip: expected a finite number >= 0 (0 = no clipping), got -1.0"),
    ("optim.betas=[1.5,0.999]", "optim.betas[0]: expected a finite number in [0, 1), got 1.5"),
    ("optim.betas=[0.9,1.0]", "optim.betas[1]: expected a finite number in [0, 1), got 1.0"),
    ("optim.betas=[-0.1,0.999]", "optim.betas[0]: expected a finite number in [0, 1), got -0.1"),
    ("optim.betas=[0.9,.nan]", "optim.betas[1]: expected a finite number in [0, 1), got nan"),
    ("optim.betas=[0.9]", "optim.betas: expected two numbers in [0, 1), got [0.9]"),
    ("data.jitter_brightness=nan", "data.jitter_brightness: expected a finite number in [0, 1), got nan"),
    ("data.jitter_brightness=1", "data.jitter_brightness: expected a finite number in [0, 1), got 1.0"),
    ("data.jitter_brightness=3", "data.jitter_brightness: expected a finite number in [0, 1), got 3.0"),
    ("data.jitter_contrast=-2", "data.jitter_contrast: expected a finite number in [0, 1), got -2.0"),
    ("data.jitter_contrast=inf", "data.jitter_contrast: expected a finite number in [0, 1), got inf"),
    ("loss.normal_weight=nan", "loss.normal_weight: expected a finite number >= 0, got nan"),
    ("loss.refine_normal_weight=inf", "loss.refine_normal_weight: expected a finite number >= 0, got inf"),
    ("loss.occlusion_weight=inf", "loss.occlusion_weight: expected a finite number >= 0, got inf"),
    ("loss.probability_weight=-1", "loss.probability_weight: expected a finite number >= 0, got -1.0"),
])
def test_non_finite_and_out_of_range_numbers_are_refused(override, expected):
    """Each numeric setting must be finite and in its range: an InputError naming the setting, the expected
    range and the value (nan, inf and absurd values used to be accepted, and trained to a NaN or nothing)."""
    with pytest.raises(InputError) as info:
        apply_overrides(RunConfig(), [override]).validate()
    assert str(info.value).removeprefix("overrides: ") == expected


def test_numbers_at_the_edges_of_their_ranges_are_accepted():
    apply_overrides(RunConfig(), ["optim.weight_decay=0", "optim.grad_clip=0", "optim.betas=[0, 0.5]",
                                  "data.jitter_brightness=0", "data.jitter_contrast=0.99",
                                  "loss.normal_weight=0"]).validate()
    for name in ("demo", "learn", "paper", "release"):
        load_config(Path(__file__).parents[1] / "configs" / f"{name}.yaml").validate()


def test_stages_freeze_depthnet_and_save_everything(toy, tmp_path):
    config = small_config(toy, tmp_path / "run", "train.max_steps=2", "train.val_every=1")
    run_dir = train(config)
    assert load_config(run_dir / "config.yaml") == config
    records = read_log(run_dir)
    assert [r["stage"] for r in records] == ["depthnet"] * 2 + ["refinenet"] * 2 + ["joint"] * 2
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5, 6]
    assert set(records[0]) >= {"depthnet_depth", "depthnet_normal", "depthnet_total", "total"}
    assert set(records[2]) >= {"refinenet_depth", "refinenet_normal", "refinenet_occlusion", "total"}
    vals = read_log(run_dir, "val")
    assert [v["step"] for v in vals] == [1, 2, 3, 4, 5, 6] and all(v["abs_rel"] > 0 for v in vals)
    m1, c1 = load_checkpoint(run_dir / "depthnet.pt")
    m2, c2 = load_checkpoint(run_dir / "refinenet.pt")
    m3, _ = load_checkpoint(run_dir / "joint.pt")
    for (k, a), b in zip(m1.depth_net.state_dict().items(), m2.depth_net.state_dict().values()):
        assert torch.equal(a, b), f"DepthNet changed in the refinenet stage: {k}"
    assert any(not torch.equal(a, b) for a, b in zip(m1.refine_net.parameters(), m2.refine_net.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(m2.depth_net.parameters(), m3.depth_net.parameters()))
    assert c2["run_config"] == config.to_dict() and c2["stage"] == "refinenet" and c2["global_step"] == 4
    assert c1["loss_config"]["form"] == "paper" and c1["train_depth_median"] > 0
    last = torch.load(run_dir / "last.pt", weights_only=True)
    assert last["stage_done"] and last["stage"] == "joint" and "optimizer" in last and "rng" in last
    with pytest.raises(InputError, match="already holds a run"):
        train(config)


def test_resume_reproduces_the_uninterrupted_loss_curve(toy, tmp_path):
    # 3 steps per stage, batch 2 over 5 training windows (colour jitter on): epochs roll over inside stages
    straight = train(small_config(toy, tmp_path / "straight", "train.max_steps=3"))
    interrupted = small_config(toy, tmp_path / "resumed", "train.max_steps=3")
    with pytest.raises(TrainingInterrupted):
        train(interrupted, stop_after_steps=4)  # mid refinenet stage, off the checkpoint period
    assert len(read_log(interrupted.train.run_dir)) == 4
    train(interrupted, resume=True)
    resumed_losses = [r["total"] for r in read_log(interrupted.train.run_dir)]
    expected = [r["total"] for r in read_log(straight)]
    assert len(resumed_losses) == 9
    assert resumed_losses == pytest.approx(expected, rel=1e-5, abs=1e-6)
    # an interruption exactly at a stage boundary resumes into the next stage
    boundary = small_config(toy, tmp_path / "boundary", "train.max_steps=3", "train.stage=all")
    with pytest.raises(TrainingInterrupted, match="before stage refinenet"):
        train(boundary, stop_after_steps=3)
    assert len(read_log(boundary.train.run_dir)) == 3
    # a finished run resumes to nothing
    train(interrupted, resume=True)
    assert len(read_log(interrupted.train.run_dir)) == 9


def test_depth_only_supervision_needs_no_cnm(tmp_path):
    windows = write_toy_dataset(tmp_path / "data", scans=1, frames=6, with_cnm=False, val_scans=0)
    config = small_config(windows, tmp_path / "run", "train.max_steps=1", "train.stage=depthnet",
                          "train.normal_supervision=none", "data.val_windows=''")
    train(config)
    (record,) = read_log(config.train.run_dir)
    assert record["depthnet_total"] == pytest.approx(record["depthnet_depth"])


def test_release_preset_uses_the_release_conventions():
    from cnmnet.config import preset

    c = preset("release")
    assert (c.data.preprocessing, c.model.pixel_convention, c.loss.form, c.data.depth_range) == \
        ("release", "release", "release", [0.1, 5.0])
    with pytest.raises(InputError, match="unknown preset"):
        preset("fast")


@pytest.mark.slow
def test_torchrun_two_processes_on_cpu(toy, tmp_path):
    """The documented multi-GPU command, with 2 CPU processes (gloo): DistributedDataParallel end to end."""
    import os
    import subprocess

    config = small_config(toy, tmp_path / "ddp", "train.max_steps=2", "train.stage=depthnet", "train.device=cpu",
                          "train.batch_size=1")
    path = save_config(config, tmp_path / "ddp.yaml")
    torchrun = Path(sys.executable).with_name("torchrun")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "cnmnet.train", str(path)],
                          capture_output=True, text=True, timeout=300, env=env, cwd=Path(__file__).parents[1])
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = read_log(config.train.run_dir)
    assert [r["step"] for r in records] == [1, 2]  # rank 0 alone writes the log
    ckpt = torch.load(Path(config.train.run_dir) / "depthnet.pt", weights_only=True)
    assert ckpt["global_step"] == 2 and not any(k.startswith("module.") for k in ckpt["model"])


def test_depth_heads_start_at_the_median():
    from cnmnet.model import CNMNet, ModelConfig
    from cnmnet.train import init_depth_heads

    model = CNMNet(ModelConfig(width=0.125, num_planes=8))
    init_depth_heads(model, 2.0)
    for head in [model.depth_net.disp1, model.depth_net.disp4, model.refine_net.disp_refine]:
        assert 3.0 * torch.sigmoid(head[0].bias).item() == pytest.approx(0.5)
    with pytest.raises(InputError, match="outside the model's range"):
        init_depth_heads(model, 0.2)


def test_trainer_side_effects_are_its_callbacks(toy, tmp_path):
    """A Trainer with only a recording callback trains and writes nothing; an interruption reaches on_abort."""
    from cnmnet.model import CNMNet
    from cnmnet.train.loop import Callback, Interruption, Trainer
    from cnmnet.train.run import build_datasets
    from cnmnet.train.runtime import setup_runtime

    class Recorder(Callback):
        def __init__(self):
            self.calls = []

        def on_stage_start(self, trainer):
            self.calls.append(("start", trainer.state.stage_step, trainer.state.total_steps))

        def on_step_end(self, trainer, terms):
            self.calls.append(("step", trainer.state.stage_step, trainer.state.global_step, "total" in terms))

        def on_stage_end(self, trainer):
            self.calls.append(("end", trainer.state.stage_step))

        def on_abort(self, trainer):
            self.calls.append(("abort", trainer.state.stage_step))

    config = small_config(toy, tmp_path / "run", "train.max_steps=2")
    train_set, _ = build_datasets(config)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    recorder = Recorder()
    trainer = Trainer(CNMNet(config.model), config, setup_runtime(config), train_set, run_dir, 1.5, [recorder])
    assert trainer.run_stage("depthnet", 10, None) == 12
    assert recorder.calls == [("start", 0, 2), ("step", 1, 11, True), ("step", 2, 12, True), ("end", 2)]
    assert list(run_dir.iterdir()) == []  # no log, no checkpoint: those are callbacks
    recorder.calls.clear()
    trainer.callbacks = [recorder, Interruption(stop_after_steps=1)]
    with pytest.raises(TrainingInterrupted, match="stopped after 1 steps"):
        trainer.run_stage("refinenet", 0, None)
    assert recorder.calls == [("start", 0, 2), ("step", 1, 1, True), ("abort", 1)]
    assert [p.name for p in run_dir.iterdir()] == ["last.pt"]  # the interruption checkpoints first
    with pytest.raises(RuntimeError, match="outside a stage"):
        _ = Trainer(CNMNet(config.model), config, setup_runtime(config), train_set, run_dir, 1.5, []).state


def test_a_non_finite_loss_stops_training_before_the_weights_change(toy, tmp_path, monkeypatch):
    """A NaN loss at step 2: TrainingDiverged naming the stage, step and term; the checkpoint written on the way
    out holds step 1's (finite) weights."""
    from cnmnet.model import CNMNet
    from cnmnet.train import loop
    from cnmnet.train.loop import Checkpointing, Trainer, TrainingDiverged
    from cnmnet.train.run import build_datasets
    from cnmnet.train.runtime import setup_runtime

    real = loop.stage_losses
    calls = []

    def poisoned(stage, out, batch, config):
        terms = real(stage, out, batch, config)
        calls.append(1)
        if len(calls) == 2:
            terms = {**terms, "depthnet_total": terms["depthnet_total"] * float("nan")}
            terms["total"] = terms["total"] * float("nan")
        return terms

    monkeypatch.setattr(loop, "stage_losses", poisoned)
    config = small_config(toy, tmp_path / "run", "train.max_steps=3", "train.checkpoint_every=1")
    train_set, _ = build_datasets(config)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    trainer = Trainer(CNMNet(config.model), config, setup_runtime(config), train_set, run_dir, 1.5,
                      [Checkpointing()])
    with pytest.raises(TrainingDiverged, match=r"stage depthnet, step 2: the loss is not finite \(terms "
                                               r"depthnet_total, total\); the weights of step 1 are kept"):
        trainer.run_stage("depthnet", 0, None)
    ckpt = torch.load(run_dir / "last.pt", weights_only=True)
    assert ckpt["global_step"] == 1
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values() if v.is_floating_point())


def test_the_float16_loss_scale_travels_with_the_checkpoint(toy, tmp_path):
    """Under float16 autocast the GradScaler's state is saved with last.pt and restored on resume (CPU scaler
    here: the CUDA one has the same state)."""
    from cnmnet.model import CNMNet
    from cnmnet.train.loop import Trainer
    from cnmnet.train.run import build_datasets
    from cnmnet.train.runtime import setup_runtime

    config = small_config(toy, tmp_path / "run", "train.max_steps=2")
    train_set, _ = build_datasets(config)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    trainer = Trainer(CNMNet(config.model), config, setup_runtime(config), train_set, run_dir, 1.5, [])
    trainer.run_stage("depthnet", 0, None)
    trainer._scaler = torch.amp.GradScaler("cpu", init_scale=512.0)
    trainer._scaler.scale(torch.ones(()))  # makes the scale a tensor, as after a step
    trainer.save(run_dir / "last.pt", done=False)
    ckpt = torch.load(run_dir / "last.pt", weights_only=True)
    assert ckpt["grad_scaler"]["scale"] == 512.0
    trainer._scaler = None
    trainer.save(run_dir / "plain.pt", done=False)
    assert "grad_scaler" not in torch.load(run_dir / "plain.pt", weights_only=True)
    runtime = setup_runtime(config)
    runtime.grad_scaler = lambda: torch.amp.GradScaler("cpu", init_scale=65536.0)  # as under float16
    resumed = Trainer(CNMNet(config.model), config, runtime, train_set, run_dir, 1.5, [])
    resumed.run_stage("depthnet", 0, ckpt)  # the stage had no step left
    assert resumed._scaler is not None and resumed._scaler.get_scale() == 512.0


def test_a_kill_at_the_end_of_a_stage_resumes_into_its_final_validation(toy, tmp_path, monkeypatch):
    """last.pt says a stage is done only after its final validation and <stage>.pt: a run killed during that
    validation (or just after it) resumes to <stage>.pt and exactly one final validation record."""
    from cnmnet.train import loop

    real_validate = loop.validate

    def killed(*args, **kwargs):
        raise KeyboardInterrupt("killed during the stage's final validation")

    config = small_config(toy, tmp_path / "run", "train.max_steps=2", "train.stage=depthnet")
    run_dir = Path(config.train.run_dir)
    monkeypatch.setattr(loop, "validate", killed)
    with pytest.raises(KeyboardInterrupt):
        train(config)
    last = torch.load(run_dir / "last.pt", weights_only=True)
    assert last["stage_step"] == 2 and not last["stage_done"]
    assert (run_dir / "depthnet.pt").exists()
    monkeypatch.setattr(loop, "validate", real_validate)
    train(config, resume=True)
    assert [(v["stage"], v["step"]) for v in read_log(run_dir, "val")] == [("depthnet", 2)]
    assert torch.load(run_dir / "last.pt", weights_only=True)["stage_done"]
    stage = torch.load(run_dir / "depthnet.pt", weights_only=True)
    assert all(torch.equal(v, last["model"][k]) for k, v in stage["model"].items())

    # killed after the final validation's record, before last.pt says done: the record is not doubled
    other = small_config(toy, tmp_path / "other", "train.max_steps=2", "train.stage=depthnet")
    real_save = loop.Trainer.save

    def save(self, path, done, with_optimizer=True):
        if done and path.name == "last.pt":
            raise KeyboardInterrupt("killed before last.pt says done")
        real_save(self, path, done, with_optimizer)

    monkeypatch.setattr(loop.Trainer, "save", save)
    with pytest.raises(KeyboardInterrupt):
        train(other)
    assert len(read_log(other.train.run_dir, "val")) == 1
    monkeypatch.setattr(loop.Trainer, "save", real_save)
    train(other, resume=True)
    assert [(v["stage"], v["step"]) for v in read_log(other.train.run_dir, "val")] == [("depthnet", 2)]

    # a run left by the older order (last.pt done, no <stage>.pt, no final validation) is completed on resume
    (run_dir / "depthnet.pt").unlink()
    (run_dir / "log.jsonl").write_text("".join(
        line + "\n" for line in (run_dir / "log.jsonl").read_text().splitlines() if '"kind": "val"' not in line))
    train(config, resume=True)
    assert (run_dir / "depthnet.pt").exists()
    assert [(v["stage"], v["step"]) for v in read_log(run_dir, "val")] == [("depthnet", 2)]


def test_a_validation_set_without_cnm_is_refused_up_front_under_normal_supervision(toy, tmp_path):
    """normal_supervision cnm / normal: a validation shard without CNM is an InputError naming the windows file
    and the shard before any step (it used to be a bare KeyError('cnm') at the end of the first stage); depth-only
    supervision validates on it."""
    from cnmnet.train.run import build_datasets

    val = write_toy_dataset(tmp_path / "val", scans=2, frames=6, with_cnm=False)
    for target in ("cnm", "normal"):
        config = small_config(toy, tmp_path / "run", "train.max_steps=1", "train.stage=depthnet",
                              f"data.val_windows={val}", f"train.normal_supervision={target}")
        with pytest.raises(InputError, match=r"validation shard .*toy_\d\.h5 has no CNM fields") as info:
            train(config)
        assert str(val) in str(info.value) and f"normal_supervision={target!r}" in str(info.value)
        assert not (tmp_path / "run" / "log.jsonl").exists()
    _, val_set = build_datasets(small_config(toy, tmp_path / "run", f"data.val_windows={val}",
                                             "train.normal_supervision=none"))
    assert val_set is not None and not val_set.load_cnm


def _diverge_worker(rank: int, windows: str, run_dir: str, port: int, out: str) -> None:
    """One of 2 gloo processes of test_a_non_finite_loss_on_one_process_stops_every_process: rank 1's loss is
    NaN at its second step."""
    import json
    import os

    os.environ.update(WORLD_SIZE="2", RANK=str(rank), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    import torch.distributed as dist

    from cnmnet.train import loop

    real, calls = loop.stage_losses, []

    def poisoned(stage, out, batch, config):
        terms = real(stage, out, batch, config)
        calls.append(1)
        if rank == 1 and len(calls) == 2:
            terms = {**terms, "total": terms["total"] * float("nan")}
        return terms

    loop.stage_losses = poisoned
    config = small_config(Path(windows), Path(run_dir), "train.max_steps=3", "train.stage=depthnet",
                          "train.device=cpu", "train.batch_size=1", "data.val_windows=''")
    try:
        train(config)
        result = {"error": None}
    except Exception as exc:
        result = {"error": type(exc).__name__, "message": str(exc)}
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    Path(out, f"rank{rank}.json").write_text(json.dumps(result))


def test_a_non_finite_loss_on_one_process_stops_every_process(toy, tmp_path):
    """Under DistributedDataParallel (2 CPU processes, gloo) a NaN loss on rank 1 alone stops both ranks with
    TrainingDiverged at the same step (before, rank 0 went on into backward's all-reduce alone)."""
    import json
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_diverge_worker, args=(r, str(toy), str(tmp_path / "run"), port, str(tmp_path)))
             for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join()
    results = [json.loads((tmp_path / f"rank{r}.json").read_text()) if (tmp_path / f"rank{r}.json").exists()
               else None for r in range(2)]
    assert results[0] == {"error": "TrainingDiverged", "message": "stage depthnet, step 2: the loss is not finite "
                          "on process 1 of 2; the weights of step 1 are kept"}
    assert results[1] == {"error": "TrainingDiverged", "message": "stage depthnet, step 2: the loss is not finite "
                          "(terms total; on process 1 of 2); the weights of step 1 are kept"}
