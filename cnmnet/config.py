"""Run configuration: dataclasses with every setting of ``cnmnet train``, loaded from YAML or TOML and
overridable by ``section.field=value`` strings (the ``--set`` flag). A run saves its resolved config as
``config.yaml`` in the run folder and inside every checkpoint.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import yaml

from cnmnet.losses import LossConfig
from cnmnet.model import ModelConfig
from cnmprep.errors import InputError, check_number

__all__ = [
    "apply_overrides", "AUGMENTATIONS", "config_from_dict", "DataConfig", "default_model_config", "load_config",
    "LR_SCHEDULES", "NORMAL_SUPERVISION", "OptimConfig", "PREPROCESSING", "preset", "PRESETS", "RunConfig",
    "save_config", "STAGES", "TrainConfig",
]

STAGES = ("depthnet", "refinenet", "joint")
PREPROCESSING = ("exact", "release")
AUGMENTATIONS = ("none", "color_jitter")
NORMAL_SUPERVISION = ("cnm", "normal", "none")
LR_SCHEDULES = ("constant", "cosine")


@dataclass
class DataConfig:
    """What the network is trained on.

    Attributes:
        train_windows: windows file (JSON Lines, ``cnmprep make-windows``) of the training windows.
        val_windows: windows file for periodic validation ("" = validate on nothing).
        train_split: keep only training windows whose ``split`` equals this ("" = every window).
        val_split: the same for the validation windows.
        width, height: network input size in pixels (multiples of 32; the release uses 256 x 192).
        num_sources: source views per window (2, 4 or 6; the first ones of each window's source list).
        preprocessing: "exact" (pixel-centre exact intrinsics scaling) or "release" (the release's
            sx, sy scaling of fx, cx / fy, cy).
        depth_range: [min, max] metres; training depth outside (min, max) is zeroed (the release uses
            [0.1, 5.0]); empty list = keep every valid depth.
        augment: "color_jitter" (the same brightness/contrast change on every view of a window; geometry
            untouched) or "none".
        jitter_brightness, jitter_contrast: maximum relative changes of the colour jitter.
        num_workers: DataLoader worker processes (0 = in the main process).
        multiprocessing_context: "fork", "spawn" or "" (the platform default) for the workers.
        verify: check each shard's sha256 against the ``manifest.json`` of its folder before training.
    """

    train_windows: str = ""
    val_windows: str = ""
    train_split: str = ""
    val_split: str = ""
    width: int = 256
    height: int = 192
    num_sources: int = 2
    preprocessing: str = "exact"
    depth_range: list[float] = field(default_factory=list)
    augment: str = "color_jitter"
    jitter_brightness: float = 0.2
    jitter_contrast: float = 0.2
    num_workers: int = 2
    multiprocessing_context: str = ""
    verify: bool = False


@dataclass
class OptimConfig:
    """Adam settings (the paper: lr 1e-4, betas (0.9, 0.999), weight decay 1e-5), one optimiser per stage.

    Attributes:
        lr, betas, weight_decay: Adam's.
        grad_clip: clip the gradient norm to this (0 = no clipping).
        lr_schedule: "constant" (the paper) or "cosine": within each stage the learning rate at stage step s of
            S is ``lr * (1 + cos(pi s / S)) / 2`` (a pure function of the step, so resuming is exact).
    """

    lr: float = 1e-4
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    weight_decay: float = 1e-5
    grad_clip: float = 0.0
    lr_schedule: str = "constant"


@dataclass
class TrainConfig:
    """Schedule, logging and hardware.

    Attributes:
        run_dir: output folder (checkpoints, ``config.yaml``, ``log.jsonl``, TensorBoard events).
        stage: "depthnet", "refinenet", "joint" or "all" (the three in sequence).
        epochs_depthnet, epochs_refinenet, epochs_joint: epochs of each stage (paper 6 each).
        max_steps: if > 0, at most this many optimiser steps per stage (short runs); 0 = whole epochs.
        batch_size: windows per step (per process under torchrun).
        seed: seeds the data order, augmentation and initial weights.
        device: "auto" (CUDA when available), "cpu", "cuda" or "cuda:N".
        amp: bfloat16/float16 autocast on CUDA (ignored on CPU).
        channels_last: channels-last memory format on CUDA (ignored on CPU).
        log_every: steps between log lines.
        val_every: steps between validations (0 = only at the end of each stage).
        val_batches: at most this many validation batches per validation (0 = all).
        checkpoint_every: steps between checkpoints (a checkpoint is also written at the end of each stage).
        progress: show a progress bar.
        init_checkpoint: weights to start from (e.g. an imported release checkpoint); "" = random init.
        init_depth_bias: "none" (the release's initialisation) or "median": start every inverse-depth head
            (DepthNet's four, RefineNet's) at the inverse of the median training depth by setting its output
            bias, so training starts from the constant-median prediction (short runs converge much faster;
            ignored when resuming or with ``init_checkpoint``).
        normal_supervision: the normal target of the normal loss terms: "cnm" (Combined Normal Map, the
            paper), "normal" (the shard's local normals of the GT depth) or "none" (depth-only supervision:
            the normal weights are set to 0; the ablation's baseline).
    """

    run_dir: str = "runs/cnmnet"
    stage: str = "all"
    epochs_depthnet: int = 6
    epochs_refinenet: int = 6
    epochs_joint: int = 6
    max_steps: int = 0
    batch_size: int = 4
    seed: int = 0
    device: str = "auto"
    amp: bool = True
    channels_last: bool = True
    log_every: int = 10
    val_every: int = 0
    val_batches: int = 0
    checkpoint_every: int = 500
    progress: bool = True
    init_checkpoint: str = ""
    init_depth_bias: str = "none"
    normal_supervision: str = "cnm"


def default_model_config() -> ModelConfig:
    """The model of a training run: the release's network with the exact pixel-centre sweep (matching the
    exact intrinsics scaling of ``data.preprocessing = "exact"``)."""
    return ModelConfig(pixel_convention="centred")


@dataclass
class RunConfig:
    """Every setting of a training run, in sections: ``data``, ``model`` (:class:`cnmnet.model.ModelConfig`),
    ``loss`` (:class:`cnmnet.losses.LossConfig`), ``optim``, ``train``."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=default_model_config)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def stages(self) -> list[str]:
        """The stages this run trains, in order."""
        return list(STAGES) if self.train.stage == "all" else [self.train.stage]

    def epochs(self, stage: str) -> int:
        """Epochs of ``stage``."""
        return int(getattr(self.train, f"epochs_{stage}"))

    def validate(self) -> RunConfig:
        """Raise :class:`InputError` naming the setting if a value is out of its domain; returns self."""
        d, t = self.data, self.train
        _choice("train.stage", t.stage, (*STAGES, "all"))
        _choice("data.preprocessing", d.preprocessing, PREPROCESSING)
        _choice("data.augment", d.augment, AUGMENTATIONS)
        _choice("train.normal_supervision", t.normal_supervision, NORMAL_SUPERVISION)
        _choice("train.init_depth_bias", t.init_depth_bias, ("none", "median"))
        if d.width <= 0 or d.height <= 0 or d.width % 32 or d.height % 32:
            raise InputError(f"data.width/height must be positive multiples of 32, got {d.width}x{d.height}")
        if d.num_sources not in (2, 4, 6):
            raise InputError(f"data.num_sources must be 2, 4 or 6, got {d.num_sources}")
        if d.depth_range and (len(d.depth_range) != 2 or not 0 <= d.depth_range[0] < d.depth_range[1]):
            raise InputError(f"data.depth_range must be [] or [min, max] with 0 <= min < max, got {d.depth_range}")
        if d.num_workers < 0:
            raise InputError(f"data.num_workers must be >= 0, got {d.num_workers}")
        _choice("data.multiprocessing_context", d.multiprocessing_context, ("", "fork", "spawn", "forkserver"))
        if t.batch_size < 1:
            raise InputError(f"train.batch_size must be >= 1, got {t.batch_size}")
        for s in STAGES:
            if self.epochs(s) < 0:
                raise InputError(f"train.epochs_{s} must be >= 0, got {self.epochs(s)}")
        if t.max_steps < 0 or t.log_every < 1 or t.checkpoint_every < 1 or t.val_every < 0:
            raise InputError("train.max_steps and train.val_every must be >= 0, log_every and checkpoint_every >= 1; "
                             f"got {t.max_steps}, {t.val_every}, {t.log_every}, {t.checkpoint_every}")
        o = self.optim
        _choice("optim.lr_schedule", o.lr_schedule, LR_SCHEDULES)
        check_number("optim.lr", o.lr, "> 0", lambda v: v > 0)
        check_number("optim.weight_decay", o.weight_decay, ">= 0", lambda v: v >= 0)
        check_number("optim.grad_clip", o.grad_clip, ">= 0 (0 = no clipping)", lambda v: v >= 0)
        if not isinstance(o.betas, (list, tuple)) or len(o.betas) != 2:
            raise InputError(f"optim.betas: expected two numbers in [0, 1), got {o.betas!r}")
        for i, beta in enumerate(o.betas):
            check_number(f"optim.betas[{i}]", beta, "in [0, 1)", lambda v: 0 <= v < 1)
        check_number("data.jitter_brightness", d.jitter_brightness, "in [0, 1)", lambda v: 0 <= v < 1)
        check_number("data.jitter_contrast", d.jitter_contrast, "in [0, 1)", lambda v: 0 <= v < 1)
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (YAML/JSON serialisable)."""
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        """The config as YAML text (the ``config.yaml`` of a run)."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False)




def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise InputError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")


def _coerce(name: str, annotation: Any, value: Any, source: str) -> Any:
    """Check/convert one value against its field annotation (int, float, bool, str, list, dict)."""
    origin = get_origin(annotation)
    where = f"{source}: " if source else ""
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}{name}: expected a list, got {value!r}")
        (item,) = get_args(annotation) or (Any,)
        return [_coerce(f"{name}[{i}]", item, v, source) for i, v in enumerate(value)]
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise InputError(f"{where}{name}: expected a mapping, got {value!r}")
        return dict(value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}{name}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}{name}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, str):  # YAML 1.1 reads "3e-4" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}{name}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise InputError(f"{where}{name}: expected a string, got {value!r}")
        return value
    return value


def _section_from_dict(cls: type, values: dict[str, Any], prefix: str, source: str) -> Any:
    if not isinstance(values, dict):
        raise InputError(f"{source}: section {prefix!r} must be a mapping, got {values!r}")
    if cls is ModelConfig:
        values = {**default_model_config().to_dict(), **values}
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise InputError(f"{source}: unknown setting(s) {', '.join(f'{prefix}.{u}' for u in unknown)} "
                         f"(known: {', '.join(sorted(names))})")
    coerced = {k: _coerce(f"{prefix}.{k}", hints[k], v, source) for k, v in values.items()}
    try:
        return cls(**coerced)
    except InputError as exc:  # the section's own validation
        raise InputError(f"{source}: {prefix}.{exc}") from exc


def config_from_dict(values: dict[str, Any], source: str = "<dict>") -> RunConfig:
    """A :class:`RunConfig` from a nested dict; unknown sections or keys raise :class:`InputError`."""
    if not isinstance(values, dict):
        raise InputError(f"{source}: a config must be a mapping of sections, got {type(values).__name__}")
    sections = {f.name: get_type_hints(RunConfig)[f.name] for f in dataclasses.fields(RunConfig)}
    unknown = sorted(set(values) - set(sections))
    if unknown:
        raise InputError(f"{source}: unknown section(s) {', '.join(unknown)} (known: {', '.join(sections)})")
    return RunConfig(**{name: _section_from_dict(cls, values.get(name, {}) or {}, name, source)
                        for name, cls in sections.items()})


def load_config(path: str | Path | None) -> RunConfig:
    """Read a YAML (``.yaml``/``.yml``) or TOML (``.toml``) config; ``None`` gives the defaults.

    Missing sections and keys keep their defaults. Raises :class:`InputError` naming the file on a
    parse error or an unknown setting.
    """
    if path is None:
        return RunConfig()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: config file not found")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            values = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            values = yaml.safe_load(text) or {}
        else:
            raise InputError(f"{path}: config must end in .yaml, .yml or .toml")
    except (yaml.YAMLError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{path}: cannot parse config: {exc}") from exc
    return config_from_dict(values, str(path))


def apply_overrides(config: RunConfig, overrides: list[str] | tuple[str, ...]) -> RunConfig:
    """A copy of ``config`` with ``section.field=value`` overrides applied (values parsed as YAML).

    Example: ``["train.max_steps=100", "data.depth_range=[0.1, 5.0]", "model.width=0.25"]``.
    """
    values = config.to_dict()
    for item in overrides:
        key, sep, raw = item.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) != 2 or not all(parts):
            raise InputError(f"override {item!r}: expected section.field=value, e.g. train.max_steps=100")
        section, name = parts
        if section not in values:
            raise InputError(f"override {item!r}: unknown section {section!r} (known: {', '.join(values)})")
        try:
            parsed = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as exc:
            raise InputError(f"override {item!r}: value is not valid YAML: {exc}") from exc
        values[section][name] = "" if parsed is None else parsed
    return config_from_dict(values, "overrides")


def save_config(config: RunConfig, path: str | Path) -> Path:
    """Write ``config`` as YAML to ``path`` atomically; returns the path."""
    from cnmprep.files import atomic_write_text

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, config.to_yaml())
    return path


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # the paper's settings (ScanNet, 256 x 192, 2 sources, three stages of 6 epochs, Adam 1e-4)
    "paper": {},
    # what the public code trained with: its intrinsics scaling and plane-sweep pixel convention, its loss,
    # depth zeroed outside (0.1, 5.0) m
    "release": {"data": {"preprocessing": "release", "depth_range": [0.1, 5.0]},
                "model": {"pixel_convention": "release"}, "loss": {"form": "release"}},
    # a small model that trains in minutes on a CPU (the demo): 1/8 width, 16 planes, 96 x 64, 150 steps per
    # stage, heads started at the median training depth
    "demo": {"data": {"width": 96, "height": 64, "num_workers": 0},
             "model": {"width": 0.125, "num_planes": 16},
             "optim": {"lr": 1e-3},
             "train": {"batch_size": 4, "max_steps": 150, "init_depth_bias": "median",
                       "log_every": 10, "checkpoint_every": 50,
                       "epochs_depthnet": 100, "epochs_refinenet": 100, "epochs_joint": 100}},
    # the learning run (`make learn`, benchmarks/learn.py): the demo's small model on many synthetic rooms,
    # DepthNet only, cosine learning-rate decay, validated every 100 steps
    "learn": {"data": {"width": 96, "height": 64, "num_workers": 0},
              "model": {"width": 0.125, "num_planes": 16},
              "optim": {"lr": 1e-3, "lr_schedule": "cosine"},
              "train": {"stage": "depthnet", "batch_size": 4, "max_steps": 1000, "init_depth_bias": "median",
                        "log_every": 20, "val_every": 100, "checkpoint_every": 250,
                        "epochs_depthnet": 1000, "epochs_refinenet": 1000, "epochs_joint": 1000}},
}


def preset(name: str) -> RunConfig:
    """A named starting point (:data:`PRESETS`): "paper", "release", "demo" or "learn"."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return config_from_dict(PRESETS[name], f"preset {name}")
