"""``cnmprep info``: a human-readable summary of shards."""

from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from cnmprep.cli.options import CONTEXT_SETTINGS
from cnmprep.errors import ShardError
from cnmprep.formats.manifest import list_shards
from cnmprep.formats.reader import Shard, open_shard

__all__ = ["command", "describe_shard"]


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def describe_shard(shard: Shard) -> list[str]:
    """Summary lines of an open shard: identity, frames, size, poses, settings, CNM settings and stats."""
    n = len(shard)
    size = shard.path.stat().st_size
    native = shard.config.get("native_size")
    lines = [
        f"shard          {shard.path}",
        f"scan           {shard.scan}",
        f"dataset        {shard.dataset}",
        f"source         {shard.source}",
        f"frames         {n}" + (f" (frame ids {int(shard.frame_ids.min())}..{int(shard.frame_ids.max())})"
                                  if n else ""),
        f"size           {shard.width}x{shard.height}" + (f" (native {native[0]}x{native[1]})" if native else ""),
        f"colour         {shard.color_encoding}",
        f"invalid poses  {int((~shard.pose_valid).sum())} of {n}",
        f"file size      {_human_bytes(size)} ({_human_bytes(size / max(n, 1))} per frame)",
        f"settings       {json.dumps(shard.config, sort_keys=True)}",
    ]
    if n:
        fx, fy, cx, cy = shard.K[0, 0, 0], shard.K[0, 1, 1], shard.K[0, 0, 2], shard.K[0, 1, 2]
        lines.insert(6, f"intrinsics     fx {fx:.3f} fy {fy:.3f} cx {cx:.3f} cy {cy:.3f} (first frame)")
    if shard.has_cnm:
        lines.append(f"CNM settings   {json.dumps(shard.cnm_config, sort_keys=True)}")
        for name, values in sorted(shard.stats.items()):
            finite = values[np.isfinite(values)]
            if finite.size:
                lines.append(f"stat {name:<18} mean {finite.mean():.4g}  min {finite.min():.4g}  "
                             f"max {finite.max():.4g}")
            else:
                lines.append(f"stat {name:<18} no finite values")
    else:
        lines.append("CNM            none (run `cnmprep build-cnm` to add it)")
    return lines


@click.command("info", context_settings=CONTEXT_SETTINGS)
@click.argument("shards", nargs=-1, required=True, type=click.Path(exists=True))
def command(shards) -> None:
    """Print a summary of each SHARD (.h5 file, or every shard of a folder)."""
    failed = False
    try:
        paths = list_shards([Path(p) for p in shards])
    except ShardError as exc:
        raise click.ClickException(str(exc)) from exc
    if not paths:
        raise click.ClickException(f"no shard files in {', '.join(shards)}")
    for i, path in enumerate(paths):
        if i:
            click.echo("")
        try:
            with open_shard(path) as shard:
                for line in describe_shard(shard):
                    click.echo(line)
        except ShardError as exc:
            click.echo(f"error: {exc}", err=True)
            failed = True
    if failed:
        raise SystemExit(1)
