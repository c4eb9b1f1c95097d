"""``cnmprep fuse``: TSDF fusion of a shard's ground-truth depth into a mesh, for checking poses."""

from __future__ import annotations

from pathlib import Path

import click

from cnmprep.cli.options import CONTEXT_SETTINGS, every, overwrite
from cnmprep.errors import CnmprepError
from cnmprep.fusion import BACKENDS, FusionConfig, fuse_shard, mesh_is_done, write_mesh

__all__ = ["command", "fusion_options", "make_config", "mesh_output"]


def fusion_options(f):
    """--voxel, --trunc, --depth-max, --backend, --threads: the TSDF settings shared by both fuse commands."""
    f = click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
                     help="CPU threads of the torch integrator (more threads contend with Open3D's).")(f)
    f = click.option("--backend", type=click.Choice(BACKENDS), default="torch", show_default=True,
                     help="Own torch integrator (per-pixel weights) or Open3D's (masks only).")(f)
    f = click.option("--depth-max", type=click.FloatRange(min=0, min_open=True), default=5.0, show_default=True,
                     help="Ignore depth beyond this many metres.")(f)
    f = click.option("--trunc", type=click.FloatRange(min=0, min_open=True), default=None,
                     help="Truncation distance in metres [default: 4 voxels].")(f)
    f = click.option("--voxel", type=click.FloatRange(min=0, min_open=True), default=0.01, show_default=True,
                     help="Voxel size in metres.")(f)
    return f


def make_config(voxel: float, trunc: float | None, depth_max: float, backend: str,
                threads: int | None = 1) -> FusionConfig:
    """The FusionConfig of the shared options; a bad combination is a usage error (exit 2)."""
    try:
        return FusionConfig(voxel_size=voxel, trunc=trunc, depth_max=depth_max, backend=backend,
                            torch_threads=threads)
    except CnmprepError as exc:
        raise click.UsageError(str(exc)) from exc


def mesh_output(output: str, settings: dict, overwrite: bool) -> Path | None:
    """The mesh path of ``-o``, or None when it already holds a mesh of these ``settings`` (a resumed run:
    says so and skips). A name other than .ply is a usage error; a mesh of other settings is a failure
    unless ``--overwrite``."""
    out = Path(output)
    if out.suffix.lower() != ".ply":
        raise click.UsageError(f"-o must name a .ply file, got {output}")
    if not overwrite and mesh_is_done(out, settings):
        click.echo(f"{out} exists with the same settings; skipping (use --overwrite to recompute)")
        return None
    if not overwrite and out.exists():
        raise click.ClickException(f"{out} exists with other settings; use --overwrite to replace it")
    return out


@click.command("fuse", context_settings=CONTEXT_SETTINGS)
@click.argument("shard", type=click.Path(dir_okay=False))
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="Mesh to write (.ply); a .ply.json summary is written beside it.")
@fusion_options
@every
@overwrite
def command(shard: str, output: str, voxel: float, trunc: float | None, depth_max: float, backend: str,
            threads: int | None, every: int, overwrite: bool) -> None:
    """Fuse the ground-truth depth of SHARD into a mesh (TSDF), to check poses and depth by eye."""
    config = make_config(voxel, trunc, depth_max, backend, threads)
    settings = {"source": str(shard), "every": every, "config": config}
    out = mesh_output(output, settings, overwrite)
    if out is None:
        return
    try:
        result = fuse_shard(shard, config, every=every)
        result.extra["every"] = every
        write_mesh(result, out, settings)
    except CnmprepError as exc:
        raise click.ClickException(str(exc)) from exc
    s = result.summary()
    click.echo(f"{out}: {s['vertices']} vertices, {s['triangles']} triangles from {s['frames_fused']} frames "
               f"({s['frames_invalid_pose']} skipped for invalid poses) in {s['seconds']:.1f} s")
