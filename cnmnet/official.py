"""Compatibility with the released CNMNet weights, and the checkpoint layout of this project.

The release's parameter table (every state_dict key and shape, in order) is generated from the model
definition (:func:`official_parameter_table`); the tests prove it equal to the published table. Checkpoints
of the release are checked against it key by key before anything is written.

Our checkpoint (``torch.save`` of a dict, written atomically)::

    {"format": "cnmnet-checkpoint", "version": 1,
     "model_config": ModelConfig.to_dict(),
     "components": ["depth_net", "refine_net"],   # which sub-networks "model" holds
     "model": state_dict of CNMNet restricted to those components ("depth_net.*", "refine_net.*"),
     "preprocessing": "release",                  # RGB, bilinear resize, /255, ImageNet mean/std
     ...extra keys of the writer (e.g. "source", "epoch", "loss_config")}
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from cnmnet.model import CNMNet, ModelConfig
from cnmprep.errors import DatasetError, InputError
from cnmprep.files import atomic_replace, remove_stale_temporaries, temporary_path

__all__ = [
    "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CheckpointError", "compare_state_dict", "COMPONENTS",
    "expected_shapes", "import_official_checkpoint", "ImportReport", "load_checkpoint", "OFFICIAL_KEYS",
    "official_parameter_table", "PREPROCESSING", "read_official_checkpoint", "RESERVED_KEYS", "save_checkpoint",
    "strip_module_prefix", "TABLE_MODULE_NAMES",
]

CHECKPOINT_FORMAT = "cnmnet-checkpoint"
CHECKPOINT_VERSION = 1
COMPONENTS = ("depth_net", "refine_net")
TABLE_MODULE_NAMES = {"depth_net": "depthnet", "refine_net": "refinenet"}
OFFICIAL_KEYS = {"depth_net": "depth_network_state_dict", "refine_net": "depth_refine_network_state_dict"}
PREPROCESSING = ("release",)
RESERVED_KEYS = ("format", "version", "model_config", "components", "model", "preprocessing")
_REFINE_ONLY_PREFIXES = ("disp_refine.", "prob.", "upconv3_depth.", "upconv3_prob.")


class CheckpointError(DatasetError):
    """A checkpoint file cannot be read, has an unknown layout, or does not match the model."""


def official_parameter_table(config: ModelConfig = ModelConfig()) -> list[tuple[str, str, tuple[int, ...]]]:
    """Every (module, key, shape) of the model's state_dict in order; module is "depthnet" or "refinenet".

    With the default config this is the release's table (``cnmnet_official_params.tsv``). Built on the meta
    device: no memory is allocated for the weights.
    """
    with torch.device("meta"):
        model = CNMNet(config)
    rows = []
    for component in COMPONENTS:
        for key, tensor in getattr(model, component).state_dict().items():
            rows.append((TABLE_MODULE_NAMES[component], key, tuple(tensor.shape)))
    return rows


def expected_shapes(config: ModelConfig = ModelConfig()) -> dict[str, dict[str, tuple[int, ...]]]:
    """{component: {key: shape}} of the model, component in ("depth_net", "refine_net")."""
    by_module = {v: k for k, v in TABLE_MODULE_NAMES.items()}
    out: dict[str, dict[str, tuple[int, ...]]] = {c: {} for c in COMPONENTS}
    for module, key, shape in official_parameter_table(config):
        out[by_module[module]][key] = shape
    return out


def strip_module_prefix(state_dict: dict) -> dict:
    """Remove DataParallel's ``module.`` prefix (repeatedly) from every key."""
    out = {}
    for key, value in state_dict.items():
        while isinstance(key, str) and key.startswith("module."):
            key = key[len("module."):]
        out[key] = value
    return out


def compare_state_dict(component: str, given: dict, expected: dict[str, tuple[int, ...]]) -> list[str]:
    """One line per problem: missing key, unexpected key, value not a tensor, wrong shape.

    Args:
        component: name used in the messages ("depth_net" or "refine_net").
        given: the checkpoint's state_dict (prefix already stripped).
        expected: {key: shape} the model needs.
    Returns:
        List of human-readable lines; empty when every key and shape match.
    """
    problems = []
    for key, shape in expected.items():
        if key not in given:
            problems.append(f"{component}: missing key {key} (expected shape {list(shape)})")
        elif not isinstance(given[key], torch.Tensor):
            problems.append(f"{component}: {key} is a {type(given[key]).__name__}, expected a tensor")
        elif tuple(given[key].shape) != shape:
            problems.append(f"{component}: wrong shape for {key}: expected {list(shape)}, "
                            f"got {list(given[key].shape)}")
    for key in given:
        if key not in expected:
            problems.append(f"{component}: unexpected key {key}")
    return problems


def _torch_load(path: Path, trust_pickle: bool = False) -> object:
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except Exception as exc:  # torch raises many kinds (pickle, zip, unsupported globals)
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        hint = "" if trust_pickle else "; if it holds other pickled objects and you trust it, use --trust-pickle"
        raise CheckpointError(path, f"cannot be read as a torch checkpoint ({type(exc).__name__}: "
                                    f"{first_line[:200]}){hint}") from exc


def _is_state_dict(value: object) -> bool:
    return isinstance(value, dict) and bool(value) and all(isinstance(k, str) for k in value) and any(
        isinstance(v, torch.Tensor) for v in value.values())


def read_official_checkpoint(path: str | Path, trust_pickle: bool = False) -> dict[str, dict[str, torch.Tensor]]:
    """Read a checkpoint of the release into {component: state_dict} (``module.`` prefixes stripped).

    Layouts accepted: a dict with ``depth_network_state_dict`` and/or ``depth_refine_network_state_dict``;
    a dict with a single ``state_dict`` (DepthNet alone); a plain state_dict (DepthNet, or RefineNet when
    it holds RefineNet's heads). Raises CheckpointError naming the file when none applies. The file is read
    with ``torch.load(weights_only=True)`` unless ``trust_pickle`` (arbitrary pickled objects: trusted files
    only).
    """
    path = Path(path)
    loaded = _torch_load(path, trust_pickle)
    if not isinstance(loaded, dict):
        raise CheckpointError(path, f"expected a dict, got {type(loaded).__name__}")
    found = {c: loaded[k] for c, k in OFFICIAL_KEYS.items() if k in loaded}
    if found:
        for component, value in found.items():
            if not _is_state_dict(value):
                raise CheckpointError(path, f"{OFFICIAL_KEYS[component]} is not a state_dict of tensors")
        return {c: strip_module_prefix(v) for c, v in found.items()}
    if "state_dict" in loaded:
        if not _is_state_dict(loaded["state_dict"]):
            raise CheckpointError(path, "state_dict is not a state_dict of tensors")
        return {"depth_net": strip_module_prefix(loaded["state_dict"])}
    if _is_state_dict(loaded):
        state = strip_module_prefix(loaded)
        is_refine = any(k.startswith(_REFINE_ONLY_PREFIXES) for k in state)
        return {"refine_net" if is_refine else "depth_net": state}
    raise CheckpointError(path, "unknown layout: expected depth_network_state_dict / "
                                "depth_refine_network_state_dict, state_dict, or a plain state_dict; got keys "
                                f"{sorted(map(str, loaded))[:8]}")


@dataclass
class ImportReport:
    """Result of :func:`import_official_checkpoint`.

    Attributes:
        source: the release checkpoint read.
        output: the checkpoint written (None when nothing was written).
        components: sub-networks found in the source, in ("depth_net", "refine_net") order.
        problems: one line per mismatch; the import writes nothing unless this is empty.
    """

    source: Path
    output: Path | None
    components: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def import_official_checkpoint(source: str | Path, output: str | Path, trust_pickle: bool = False) -> ImportReport:
    """Check a release checkpoint against the model (every key and shape) and write our checkpoint.

    Args:
        source: the release's checkpoint file (see :func:`read_official_checkpoint`).
        output: path of the checkpoint to write (atomically); not written when any problem is found.
        trust_pickle: read the source with full unpickling (see :func:`read_official_checkpoint`).
    Returns:
        :class:`ImportReport`; ``report.problems`` lists every mismatch, one line each.
    Raises:
        CheckpointError: the source cannot be read or has no known layout.
    """
    source, output = Path(source), Path(output)
    found = read_official_checkpoint(source, trust_pickle)
    config = ModelConfig()
    expected = expected_shapes(config)
    report = ImportReport(source=source, output=None, components=[c for c in COMPONENTS if c in found])
    for component in report.components:
        report.problems.extend(compare_state_dict(component, found[component], expected[component]))
    if report.problems:
        return report
    with torch.device("meta"):  # no initialisation: every stored tensor is replaced by the checkpoint's
        model = CNMNet(config)
    for component in report.components:
        getattr(model, component).load_state_dict(found[component], strict=True, assign=True)
    save_checkpoint(output, model, config, components=tuple(report.components),
                    source=f"official release checkpoint {source.name}")
    report.output = output
    return report


def save_checkpoint(path: str | Path, model: CNMNet, model_config: ModelConfig | dict, *,
                    components: tuple[str, ...] = COMPONENTS, preprocessing: str = "release",
                    **extra) -> Path:
    """Write our checkpoint layout (module docstring) atomically: temp file in the same folder, fsynced, renamed
    over ``path`` and the folder fsynced (:func:`cnmprep.files.atomic_replace`): whole or absent after a crash.

    Args:
        path: output file (parent folders are created).
        model: the CNMNet whose weights are saved (moved to CPU in the file).
        model_config: its ModelConfig (or the dict of one).
        components: sub-networks to store, a subset of ("depth_net", "refine_net").
        preprocessing: image preprocessing the weights expect ("release").
        extra: further picklable-by-weights-only values (str, numbers, lists, dicts, tensors), e.g.
            ``epoch=3, loss_config={...}``; may not reuse the reserved keys.
    Returns:
        The path written.
    """
    if not isinstance(model, CNMNet):
        raise InputError(f"model: expected a CNMNet, got {type(model).__name__}")
    config = ModelConfig.from_dict(model_config) if isinstance(model_config, dict) else model_config
    if not isinstance(config, ModelConfig):
        raise InputError(f"model_config: expected a ModelConfig or dict, got {type(model_config).__name__}")
    if config != model.config:
        raise InputError(f"model_config: {config} differs from the model's own {model.config}")
    if not components or any(c not in COMPONENTS for c in components):
        raise InputError(f"components: expected a non-empty subset of {COMPONENTS}, got {components!r}")
    if preprocessing not in PREPROCESSING:
        raise InputError(f"preprocessing: expected one of {PREPROCESSING}, got {preprocessing!r}")
    clash = sorted(set(extra) & set(RESERVED_KEYS))
    if clash:
        raise InputError(f"extra: keys {clash} are reserved by the checkpoint layout")
    state = {f"{c}.{k}": v.detach().cpu() for c in components
             for k, v in getattr(model, c).state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "model_config": config.to_dict(),
               "components": list(components), "model": state, "preprocessing": preprocessing, **extra}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # ``.<name>.<host>.<pid>.tmp``: one left by a killed writer is found and removed by the next save
    remove_stale_temporaries(path)
    tmp = temporary_path(path)
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
        atomic_replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[CNMNet, dict]:
    """Read our checkpoint and build the model it describes.

    Args:
        path: a file written by :func:`save_checkpoint` (or ``cnmnet import-official``).
        map_location: device for the tensors.
    Returns:
        ``(model, checkpoint)``: a CNMNet (eval mode) with the stored components loaded strictly (others keep
        their initialisation), and the whole checkpoint dict.
    Raises:
        CheckpointError: unreadable file, other format or version, or weights that do not fit the config.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise CheckpointError(path, f"cannot be read as a torch checkpoint ({type(exc).__name__})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        hint = " (a release checkpoint? convert it with `cnmnet import-official`)" if isinstance(ckpt, dict) else ""
        raise CheckpointError(path, f"not a {CHECKPOINT_FORMAT} file{hint}")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(path, f"checkpoint version {ckpt.get('version')!r}, this code reads "
                                    f"version {CHECKPOINT_VERSION}")
    try:
        config = ModelConfig.from_dict(ckpt["model_config"])
    except (KeyError, InputError, TypeError) as exc:
        raise CheckpointError(path, f"bad model_config: {exc}") from exc
    components = ckpt.get("components")
    if not isinstance(components, list) or not components or any(c not in COMPONENTS for c in components):
        raise CheckpointError(path, f"components: expected a non-empty subset of {list(COMPONENTS)}, "
                                    f"got {components!r}")
    state = ckpt.get("model")
    if not isinstance(state, dict):
        raise CheckpointError(path, "model: expected a state_dict")
    expected = expected_shapes(config)
    problems = []
    for component in components:
        prefix = f"{component}."
        sub = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        problems += compare_state_dict(component, sub, expected[component])
    stray = [k for k in state if not any(k.startswith(f"{c}.") for c in components)]
    problems += [f"unexpected key {k}" for k in stray]
    if problems:
        raise CheckpointError(path, f"weights do not match model_config ({len(problems)} problems; first: "
                                    f"{problems[0]})")
    complete = set(components) == set(COMPONENTS)
    if complete:  # skip the random initialisation that the stored weights replace anyway
        with torch.device("meta"):
            model = CNMNet(config)
    else:
        model = CNMNet(config)
    for component in components:
        prefix = f"{component}."
        getattr(model, component).load_state_dict({k[len(prefix):]: v for k, v in state.items()
                                                   if k.startswith(prefix)}, strict=True, assign=complete)
    model.to(map_location)
    model.eval()
    return model, ckpt
