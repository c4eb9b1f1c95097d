"""``cnmnet evaluate --checkpoint CKPT --windows W.jsonl [-o OUT_DIR]``: the release's evaluation protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from cnmnet.data import WindowDataset
from cnmnet.evaluate import (
    BASELINES,
    METRICS_NAME,
    evaluate,
    evaluation_changes,
    evaluation_request,
    format_table,
    load_results,
)
from cnmprep.cli.options import CONTEXT_SETTINGS, overwrite, parse_size
from cnmprep.errors import CnmprepError, InputError

__all__ = ["command"]


@click.command("evaluate", context_settings=CONTEXT_SETTINGS)
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Model checkpoint (cnmnet train or import-official).")
@click.option("--windows", required=True, type=click.Path(exists=True, dir_okay=False), help="Test windows file.")
@click.option("-o", "--output", "output", type=click.Path(file_okay=False), default=None,
              help="Folder for metrics.json and per_frame.csv.")
@click.option("--split", default=None, help="Only windows of this split.")
@click.option("--baseline", type=click.Choice(BASELINES), default=None,
              help="Evaluate a trivial baseline instead of the model.")
@click.option("--with-baseline", is_flag=True,
              help="Also evaluate the constant-median baseline and print it side by side.")
@click.option("--compare-baseline", "baseline_windows", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Like --with-baseline, with the median depth of these (training) windows.")
@click.option("--median", type=float, default=None,
              help="Depth (m) of the constant-median baseline (default: the checkpoint's training median).")
@click.option("--size", default=None, help="Network input WxH (default: the checkpoint's).")
@click.option("--min-depth", type=float, default=0.3, show_default=True)
@click.option("--max-depth", type=float, default=8.0, show_default=True)
@click.option("--max-windows", type=click.IntRange(min=0), default=0, help="Evaluate at most N windows (0 = all).")
@click.option("--no-normals", is_flag=True, help="Skip the normal metrics.")
@click.option("--device", default="auto", show_default=True)
@click.option("--workers", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--verify/--no-verify", default=True, show_default=True,
              help="Check each shard's sha256 against the manifest.json of its folder before using it.")
@overwrite
def command(checkpoint: str | None, windows: str, output: str | None, split: str | None, baseline: str | None,
            with_baseline: bool, baseline_windows: str | None, median: float | None, size: str | None,
            min_depth: float, max_depth: float,
            max_windows: int, no_normals: bool, device: str, workers: int, verify: bool, overwrite: bool) -> None:
    """Depth metrics (abs.rel, sq.rel, rmse, rmse log, scale.inv, delta, l1) and normal metrics per frame,
    averaged over frames; writes OUT_DIR/metrics.json and OUT_DIR/per_frame.csv. An OUT_DIR that already
    holds metrics.json is shown, not recomputed, unless --overwrite."""
    if checkpoint is None and baseline is None:
        raise click.UsageError("give --checkpoint, or --baseline constant-median with --median")
    parsed = None
    if size is not None:
        parsed = parse_size(size)
        if parsed is None:
            raise click.BadParameter("expected WxH", param_hint="--size")
    name = baseline or "model"
    with_baseline = with_baseline or baseline_windows is not None
    computed = False
    try:
        if baseline_windows is not None and median is None:
            median = WindowDataset(baseline_windows, load_cnm=False).depth_median()
        asked: dict[str, Any] = {"split": split, "size": parsed, "min_depth": min_depth, "max_depth": max_depth,
                                 "normals": not no_normals, "max_windows": max_windows, "median": median}
        kwargs: dict[str, Any] = {**asked, "device": device, "num_workers": workers, "verify": verify}
        results = {}
        kept = _earlier(output, evaluation_request(checkpoint, windows, baseline=baseline, **asked), overwrite)
        if kept is not None:
            results[name] = kept
            click.echo(f"{output}: already evaluated (use --overwrite to recompute)")
        else:
            results[name] = evaluate(checkpoint, windows, output, baseline=baseline, progress=True, **kwargs)
            computed = True
            if median is not None and baseline is None:
                click.echo(f"constant-median baseline depth: {median:.3f} m")
        if with_baseline and baseline is None:
            folder = None if output is None else Path(output) / "baseline"
            kept = _earlier(folder, evaluation_request(checkpoint, windows, baseline="constant-median", **asked),
                            overwrite)
            if kept is None:
                kept = evaluate(checkpoint, windows, folder, baseline="constant-median", **kwargs)
                computed = True
            results["constant median"] = kept
    except CnmprepError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(format_table(results))
    if output is not None and computed:
        click.echo(f"wrote {Path(output) / METRICS_NAME} and per_frame.csv")


def _earlier(folder: str | Path | None, request: dict[str, Any], overwrite: bool) -> dict[str, Any] | None:
    """The results of an earlier evaluation in ``folder`` asked with the same settings (None: none there, or
    ``overwrite``); one asked with other settings is refused, naming the file and the differences: a re-run
    into the same folder resumes, --overwrite recomputes, nothing else replaces finished work."""
    if folder is None or overwrite or not (Path(folder) / METRICS_NAME).exists():
        return None
    results = load_results(folder)
    changes = evaluation_changes(results.get("settings") or {}, request)
    if changes:
        raise InputError(f"{Path(folder) / METRICS_NAME}: evaluated with other settings ({'; '.join(changes)}); "
                         "use --overwrite to recompute, or another -o folder")
    return results
