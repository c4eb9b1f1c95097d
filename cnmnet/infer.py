"""Inference: refined depth and occlusion probability for every window of a windows file, in one HDF5 file.

Output: a predictions file (layout and reader: :mod:`cnmprep.formats.predictions`), N windows in file order, maps at
the network size, plus a ``request`` attribute (JSON: the checkpoint, windows, split and size asked for, compared
when a re-run finds the file). The file is written under a temporary name and renamed when complete. With a
checkpoint written by ``cnmnet import-official`` (no training config inside), the release's preprocessing is used:
256 x 192, RGB resized bilinearly, /255 and ImageNet mean/std, intrinsics scaled by sx, sy (GUIDE 1b).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np
import torch

from cnmnet.config import config_from_dict
from cnmnet.data import WindowDataset, denormalize_image, make_loader
from cnmnet.metrics import depth_metrics
from cnmnet.official import load_checkpoint
from cnmprep.errors import InputError
from cnmprep.files import atomic_replace, remove_stale_temporaries, temporary_path
from cnmprep.formats.predictions import PREDICTIONS_FORMAT, PREDICTIONS_VERSION, predictions_complete
from cnmprep.names import check_scan_name, path_under

__all__ = ["infer", "prediction_request", "Predictor", "RELEASE_SIZE", "resolve_device", "resolved_path",
           "settings_changes", "write_preview"]

RELEASE_SIZE = (256, 192)


def resolved_path(path: str | Path | None) -> str | None:
    """``path`` made absolute as a string (None stays None): how requests record their files."""
    return None if path is None else str(Path(path).resolve())


def prediction_request(checkpoint: str | Path, windows: str | Path, *, split: str | None = None,
                       size: tuple[int, int] | None = None) -> dict[str, Any]:
    """The settings that decide a predictions file's content, as asked (paths resolved; ``size`` None = the
    checkpoint's): stored in the file's ``request`` attribute (JSON) and compared when a re-run finds it."""
    return {"checkpoint": resolved_path(checkpoint), "windows": resolved_path(windows), "split": split,
            "size": None if size is None else [int(size[0]), int(size[1])]}


def settings_changes(recorded: dict[str, Any], request: dict[str, Any]) -> list[str]:
    """``"name recorded -> requested"`` for each setting of ``request`` that ``recorded`` holds with another value
    (settings ``recorded`` does not hold are not compared)."""
    return [f"{k} {recorded[k]!r} -> {v!r}" for k, v in request.items() if k in recorded and recorded[k] != v]


def _recorded_prediction_request(path: Path, request: dict[str, Any]) -> dict[str, Any]:
    """The request recorded in a predictions file, to compare with ``request``: a size asked for is compared
    with the size the file has (the checkpoint's default included). For a file written before requests were
    recorded, the settings its attributes hold (checkpoint, windows, and the size)."""
    with h5py.File(path, "r") as f:
        attrs = dict(f.attrs)
    if "request" in attrs:
        recorded = json.loads(str(attrs["request"]))
    else:
        recorded = {"checkpoint": resolved_path(str(attrs.get("checkpoint"))),
                    "windows": resolved_path(str(attrs.get("windows")))}
    if request["size"] is not None:
        recorded["size"] = [int(attrs.get("width", 0)), int(attrs.get("height", 0))]
    return recorded


def resolve_device(device: str) -> torch.device:
    """"auto" -> CUDA when available, else CPU; other strings as given (checked)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {device!r} asked for but CUDA is not available")
    return torch.device(device)


class Predictor:
    """A trained (or imported) model with the preprocessing its weights expect.

    Args:
        checkpoint: a checkpoint of ``cnmnet train`` or ``cnmnet import-official``.
        device: "auto", "cpu", "cuda", "cuda:N".
        size: network (width, height) to run at (multiples of 32); default: the training size, or 256 x 192
            for an imported release checkpoint.
    Attributes:
        model, size, preprocessing ("exact" or "release"), num_sources, refined (RefineNet trained),
        train_depth_median (metres, or None), checkpoint (the loaded dict).
    """

    def __init__(self, checkpoint: str | Path, device: str = "auto", size: tuple[int, int] | None = None) -> None:
        self.device = resolve_device(device)
        self.model, self.checkpoint = load_checkpoint(checkpoint, map_location=self.device)
        self.path = Path(checkpoint)
        run_config = self.checkpoint.get("run_config")
        if run_config is not None:
            config = config_from_dict(run_config, str(checkpoint))
            default_size = (config.data.width, config.data.height)
            self.preprocessing = config.data.preprocessing
            self.num_sources = config.data.num_sources
        else:
            default_size, self.preprocessing, self.num_sources = RELEASE_SIZE, "release", 2
        wanted = tuple(size) if size is not None else default_size
        if len(wanted) != 2 or any(s <= 0 or s % 32 for s in wanted):
            raise InputError(f"size must be (width, height) multiples of 32, got {wanted}")
        self.size: tuple[int, int] = (int(wanted[0]), int(wanted[1]))
        components = self.checkpoint.get("components", [])
        self.refined = "refine_net" in components and self.checkpoint.get("stage", "joint") != "depthnet"
        median = self.checkpoint.get("train_depth_median")
        self.train_depth_median = None if median is None else float(median)
        self.model.eval()

    def dataset(self, windows: str | Path, *, split: str | None = None, full_res: bool = False,
                load_cnm: bool | str = False, verify: bool = False) -> WindowDataset:
        """The windows as samples with this model's size, preprocessing and number of sources (``verify``:
        shard checksums checked against their manifests)."""
        return WindowDataset(windows, size=self.size, num_sources=self.num_sources, preprocessing=self.preprocessing,
                             load_cnm=load_cnm, full_res=full_res, split=split, verify=verify)

    @torch.no_grad()
    def predict(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Depth (B, H, W) float32 metres and occlusion P (B, H, W) float32 (None when not refined), on CPU."""
        d = self.device
        out = self.model(batch["ref_image"].to(d), batch["src_images"].to(d), batch["K"].to(d),
                         batch["ref_cam_to_world"].to(d), batch["src_cam_to_world"].to(d), refine=self.refined)
        occlusion = None if out.occlusion is None else out.occlusion.float().cpu()
        return out.depth.float().cpu(), occlusion


def write_preview(path: Path, image: np.ndarray, depth: np.ndarray, occlusion: np.ndarray | None,
                  gt_depth: np.ndarray | None = None, title: str = "") -> None:
    """Labelled PNG panel (:func:`cnmnet.previews.write_panel`): reference image, predicted depth, the GT depth
    and the relative error map when ``gt_depth`` (H, W metres, 0 = invalid) has valid pixels, and P."""
    from cnmnet.previews import have_matplotlib, warn_no_matplotlib, write_panel

    if have_matplotlib():
        write_panel(path, image, depth, gt_depth, occlusion, title=title)
        return
    # without matplotlib: the unlabelled strip [image | depth (turbo, 0..8 m) | P], still a picture
    global _warned_strip
    if not _warned_strip:
        warn_no_matplotlib("labelled preview panels (unlabelled strips written instead)")
        _warned_strip = True
    panels = [image, _turbo(depth, 0.0, 8.0)] + ([] if occlusion is None else [_turbo(occlusion, 0.0, 1.0)])
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.concatenate(panels, axis=1)[..., ::-1]):
        raise InputError(f"{path}: cannot write the preview PNG")


_warned_strip = False


def _turbo(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) float -> (H, W, 3) uint8 RGB, turbo colour map over [lo, hi], non-finite black."""
    finite = np.isfinite(values)
    scaled = np.clip((np.where(finite, values, lo) - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    bgr[~finite] = 0
    return np.ascontiguousarray(bgr[..., ::-1])


def infer(checkpoint: str | Path, windows: str | Path, output: str | Path, *, size: tuple[int, int] | None = None,
          previews: str | Path | None = None, split: str | None = None, device: str = "auto", num_workers: int = 0,
          overwrite: bool = False, progress: bool = False, verify: bool = False) -> Path:
    """Predict every window of ``windows`` (file order) and write the predictions file (module docstring).

    Args:
        checkpoint: model checkpoint; windows: windows file; output: the ``.h5`` to write.
        size: network (width, height); default the checkpoint's.
        previews: folder for PNG previews (one per window, ``<scan>_<ref>.png``), or None.
        split: only windows of this split.
        overwrite: replace an existing output. Otherwise an existing complete output predicted with the same
            settings (:func:`prediction_request`: checkpoint, windows, split, size) is kept and returned, and one
            predicted with other settings is refused (InputError naming the file and the differences).
        verify: check each shard's sha256 against its folder's manifest first.
    Returns:
        The output path.
    """
    output = Path(output)
    if output.suffix != ".h5":
        raise InputError(f"{output}: the predictions file must end in .h5")
    request = prediction_request(checkpoint, windows, split=split, size=size)
    if output.exists() and not overwrite and predictions_complete(output):
        changes = settings_changes(_recorded_prediction_request(output, request), request)
        if changes:
            raise InputError(f"{output}: predicted with other settings ({'; '.join(changes)}); recompute with "
                             "--overwrite, or write to another output")
        return output
    predictor = Predictor(checkpoint, device=device, size=size)
    dataset = predictor.dataset(windows, split=split, verify=verify)
    n, (w, h) = len(dataset), predictor.size
    if n == 0:
        raise InputError(f"{windows}: no windows to predict (split {split!r})")
    loader = make_loader(dataset, batch_size=1, shuffle=False, drop_last=False, num_workers=num_workers)
    output.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(output)  # left by a killed run
    tmp = temporary_path(output)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n, desc="infer", unit="window", disable=None, mininterval=2.0)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs.update({"format": PREDICTIONS_FORMAT, "format_version": PREDICTIONS_VERSION,
                            "checkpoint": str(checkpoint), "windows": str(windows), "width": w, "height": h,
                            "preprocessing": predictor.preprocessing, "refined": predictor.refined,
                            "depth_units": "m", "request": json.dumps(request), "complete": False})
            chunk = {"chunks": (1, h, w), "compression": "gzip", "compression_opts": 4, "shuffle": True}
            depth_ds = f.create_dataset("depth", (n, h, w), dtype=np.float32, **chunk)
            occ_ds = f.create_dataset("occlusion", (n, h, w), dtype=np.float32, **chunk)
            refs, scans = np.zeros(n, dtype=np.int64), []
            Ks, poses = np.zeros((n, 3, 3), np.float32), np.zeros((n, 4, 4), np.float64)
            for i, batch in enumerate(loader):
                depth, occlusion = predictor.predict(batch)
                depth_ds[i] = depth[0].numpy()
                occ_ds[i] = np.full((h, w), np.nan, np.float32) if occlusion is None else occlusion[0].numpy()
                refs[i], Ks[i], poses[i] = int(batch["ref_id"][0]), batch["K"][0].numpy(), \
                    batch["ref_cam_to_world"][0].numpy()
                scans.append(batch["scan"][0])
                if previews is not None:
                    name = f"{check_scan_name(scans[-1], windows)}_{refs[i]:06d}"
                    gt = batch["depth"][0].numpy() if "depth" in batch else None
                    title = f"{name}: window {i}"
                    if gt is not None:
                        abs_rel = depth_metrics(depth[0], batch["depth"][0])["abs_rel"]
                        title += f", abs.rel {abs_rel:.3f} (network size)" if np.isfinite(abs_rel) else ""
                    write_preview(path_under(previews, f"{name}.png"), denormalize_image(batch["ref_image"][0]),
                                  depth[0].numpy(), None if occlusion is None else occlusion[0].numpy(), gt, title)
                if bar is not None:
                    bar.update(1)
            f.create_dataset("ref", data=refs)
            f.create_dataset("scan", data=np.array(scans, dtype=object), dtype=h5py.string_dtype())
            f.create_dataset("K", data=Ks)
            f.create_dataset("cam_to_world", data=poses)
            f.attrs["complete"] = True
        atomic_replace(tmp, output)
    except BaseException:
        try:  # never let the clean-up hide the real error (e.g. on a read-only folder)
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    finally:
        if bar is not None:
            bar.close()
    return output
