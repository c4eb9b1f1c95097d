"""``cnmnet fuse``: TSDF fusion of predicted depth, weighted by the predicted occlusion map."""

from __future__ import annotations

import click

from cnmprep.cli.fuse import fusion_options, make_config, mesh_output
from cnmprep.cli.options import CONTEXT_SETTINGS, overwrite
from cnmprep.errors import CnmprepError
from cnmprep.formats.predictions import prediction_scans
from cnmprep.fusion import WEIGHT_MODES, fuse_predictions, write_mesh

__all__ = ["command"]


@click.command("fuse", context_settings=CONTEXT_SETTINGS)
@click.option("--pred", "pred", required=True, type=click.Path(dir_okay=False),
              help="Prediction file of `cnmnet infer` (depth, occlusion, ref, scan, K).")
@click.option("--shards", "shards", required=True, type=click.Path(file_okay=False),
              help="Folder of the scan's shard (poses, intrinsics, colour).")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="Mesh to write (.ply); a .ply.json summary is written beside it.")
@click.option("--scan", default=None, help="Scan to fuse when the prediction file holds several.")
@click.option("--weights", type=click.Choice(WEIGHT_MODES), default="prob", show_default=True,
              help="Per-pixel weights: 1 - P (prob), P <= threshold (mask), or none.")
@click.option("--prob-threshold", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="Occlusion probability above which --weights mask drops a pixel.")
@fusion_options
@overwrite
def command(pred: str, shards: str, output: str, scan: str | None, weights: str, prob_threshold: float,
            voxel: float, trunc: float | None, depth_max: float, backend: str, threads: int | None,
            overwrite: bool) -> None:
    """Fuse predicted depth maps into a mesh, down-weighting pixels the model marks as occluded."""
    config = make_config(voxel, trunc, depth_max, backend, threads)
    if backend == "open3d" and weights == "prob":
        raise click.UsageError("--backend open3d takes only masks: use --weights mask or none, or --backend torch")
    settings = {"source": str(pred), "scan": scan, "weights": weights, "prob_threshold": prob_threshold,
                "config": config}
    out = mesh_output(output, settings, overwrite)
    if out is None:
        return
    if scan is None:
        names = prediction_scans(pred)
        if len(names) > 1:
            raise click.UsageError(f"{pred} holds {len(names)} scans; choose one with --scan ({', '.join(names[:8])})")
    try:
        result = fuse_predictions(pred, shards, config, weights=weights, prob_threshold=prob_threshold, scan=scan)
        write_mesh(result, out, settings)
    except CnmprepError as exc:
        raise click.ClickException(str(exc)) from exc
    s = result.summary()
    click.echo(f"{out}: {s['vertices']} vertices, {s['triangles']} triangles from {s['frames_fused']} predictions "
               f"of {s['scan']} ({s['frames_invalid_pose']} skipped for invalid poses), weights {weights}")
