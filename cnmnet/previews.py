"""Pictures people look at: labelled preview panels of one prediction, and the per-frame error histogram.

A panel (:func:`write_panel`) shows, side by side and titled: the reference image, the predicted depth, the
ground-truth depth on the same colour scale (when the shard has depth), the relative error map
``|pred - gt| / gt`` on valid GT pixels (0 .. 0.5), and the occlusion probability P (0 .. 1) when the model
refines; each map has its colour bar with units. Maps are shown at the network size, enlarged with
nearest-neighbour pixels to a readable figure. matplotlib (Agg backend) draws them; writes are atomic.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cnmprep.errors import InputError

__all__ = ["ERROR_MAX", "have_matplotlib", "warn_no_matplotlib", "write_histogram", "write_panel"]

ERROR_MAX = 0.5
"""Upper end of the relative-error colour scale."""


def have_matplotlib() -> bool:
    """Whether matplotlib (a dependency) can be imported; callers that only add pictures skip them without it."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def warn_no_matplotlib(what: str) -> None:
    """One line on stderr: ``what`` was not drawn because matplotlib is missing."""
    import sys

    print(f"warning: matplotlib is not installed: {what} not drawn (pip install matplotlib)", file=sys.stderr)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    _pyplot().close(fig)
    tmp.replace(path)
    return path


def write_panel(path: str | Path, image: np.ndarray, pred_depth: np.ndarray, gt_depth: np.ndarray | None = None,
                occlusion: np.ndarray | None = None, *, title: str = "", min_depth: float | None = None,
                max_depth: float | None = None) -> Path:
    """Write one labelled preview panel as PNG.

    Args:
        path: PNG to write.
        image: (H, W, 3) uint8 RGB reference image.
        pred_depth: (H, W) float predicted depth, metres (same size as ``image``).
        gt_depth: optional (H, W) float ground-truth depth, metres, 0 = invalid; adds the GT and error maps.
        occlusion: optional (H, W) float P in [0, 1] (NaN = not predicted, then left out).
        title: figure title (e.g. scan, frame and its abs.rel).
        min_depth, max_depth: ends of the depth colour scale in metres (default: the 1st and 99th percentiles of
            the GT and the prediction together; both maps share the scale).
    Returns:
        The path written.
    """
    image = np.asarray(image)
    pred_depth = np.asarray(pred_depth, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"write_panel: image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if pred_depth.shape != image.shape[:2]:
        raise InputError(f"write_panel: pred_depth must be {image.shape[:2]}, got {pred_depth.shape}")
    for name, value in (("gt_depth", gt_depth), ("occlusion", occlusion)):
        if value is not None and np.asarray(value).shape != image.shape[:2]:
            raise InputError(f"write_panel: {name} must be {image.shape[:2]}, got {np.asarray(value).shape}")
    gt: tuple[np.ndarray, np.ndarray] | None = None  # (depth, valid) when the GT has valid pixels
    if gt_depth is not None:
        depth = np.asarray(gt_depth, dtype=np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        if valid.any():
            gt = depth, valid
    if occlusion is not None and not np.isfinite(occlusion).any():
        occlusion = None
    values = np.concatenate([pred_depth[np.isfinite(pred_depth)]] + ([gt[0][gt[1]]] if gt is not None else []))
    if max_depth is None:
        max_depth = float(np.percentile(values, 99)) if values.size else 1.0
    if min_depth is None:
        min_depth = float(np.percentile(values, 1)) if values.size else 0.0
    max_depth = max(max_depth, 1e-3)
    min_depth = min(max(min_depth, 0.0), 0.9 * max_depth)
    panels: list[tuple[str, np.ndarray, str, float, float, str]] = [("reference image", image, "", 0, 0, "")]
    panels.append(("predicted depth", pred_depth, "turbo", min_depth, max_depth, "m"))
    if gt is not None:
        depth, valid = gt
        panels.append(("ground-truth depth", np.where(valid, depth, np.nan), "turbo", min_depth, max_depth, "m"))
        error = np.where(valid, np.abs(pred_depth - depth) / np.where(valid, depth, 1.0), np.nan)
        panels.append(("|pred - gt| / gt", error, "magma", 0.0, ERROR_MAX, ""))
    if occlusion is not None:
        panels.append(("occlusion probability P", np.asarray(occlusion, np.float32), "viridis", 0.0, 1.0, ""))
    plt = _pyplot()
    h, w = image.shape[:2]
    panel_w = 3.2
    fig, axes = plt.subplots(1, len(panels), figsize=(panel_w * len(panels), panel_w * h / w + 0.9), dpi=80,
                             squeeze=False)
    for ax, (label, data, cmap, lo, hi, unit) in zip(axes[0], panels):
        if cmap:
            colormap = plt.get_cmap(cmap).with_extremes(bad="black")
            shown = ax.imshow(np.ma.masked_invalid(data), cmap=colormap, vmin=lo, vmax=hi, interpolation="nearest")
            bar = fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.03)
            if unit:
                bar.set_label(unit)
            bar.ax.tick_params(labelsize=7)
        else:
            ax.imshow(data, interpolation="nearest")
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, Path(path))


def write_histogram(path: str | Path, values: np.ndarray, *, label: str = "abs.rel per frame",
                    marks: dict[str, float] | None = None, title: str = "") -> Path:
    """Histogram PNG of a per-frame metric, with optional vertical marks (e.g. the mean, a baseline).

    Args:
        path: PNG to write.
        values: (N,) per-frame values (non-finite ones are left out and counted in the title).
        label: x-axis label.
        marks: name -> x value of labelled vertical lines.
        title: figure title.
    Returns:
        The path written.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    finite = values[np.isfinite(values)]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=90)
    if finite.size:
        ax.hist(finite, bins=min(30, max(5, finite.size // 3)), color="C0", alpha=0.8)
    for index, (name, x) in enumerate((marks or {}).items()):
        ax.axvline(x, color=f"C{index + 1}", linestyle="--", linewidth=1.2, label=f"{name} {x:.3f}")
    if marks:
        ax.legend(fontsize=8)
    ax.set_xlabel(label)
    ax.set_ylabel("frames")
    missing = values.size - finite.size
    ax.set_title((title + " " if title else "") + f"({finite.size} frames"
                 + (f", {missing} without a value)" if missing else ")"), fontsize=9)
    fig.tight_layout()
    return _save(fig, Path(path))
