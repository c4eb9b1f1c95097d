"""``cnmprep verify``: schema and checksums of a shard folder against its manifest."""

from __future__ import annotations

from pathlib import Path

import click

from cnmprep.cli.options import CONTEXT_SETTINGS
from cnmprep.errors import ShardError
from cnmprep.formats.manifest import MANIFEST_NAME, list_shards, load_manifest
from cnmprep.formats.reader import open_shard
from cnmprep.formats.verify import verify_shard
from cnmprep.locking import lock_path_for
from cnmprep.names import path_under

__all__ = ["command", "verify_folder"]


def verify_folder(out_dir: Path, deep: bool = True) -> tuple[list[str], list[str], int]:
    """Check every shard the manifest of ``out_dir`` lists, and every shard file it does not.

    Returns:
        (problems, warnings, number of shards that passed). Problems: unreadable manifest, a listed shard
        missing, size/frames/sha256 differing from the manifest, any schema problem of
        :func:`~cnmprep.formats.verify.verify_shard`, a shard file the manifest does not list. Warnings:
        failures recorded by the last run, leftover temporary files.
    """
    problems: list[str] = []
    warnings: list[str] = []
    try:
        manifest = load_manifest(out_dir)
    except ShardError as exc:
        return [str(exc)], warnings, 0
    if not (out_dir / MANIFEST_NAME).exists():
        problems.append(f"{out_dir / MANIFEST_NAME}: manifest not found")
    passed = 0
    listed = set()
    for scan, entry in sorted(manifest["shards"].items()):
        path = path_under(out_dir, f"{scan}.h5")  # load_manifest refused any other file name
        listed.add(path.name)
        if not path.is_file():
            problems.append(f"{path}: listed in the manifest but missing")
            continue
        found = []
        if path.stat().st_size != entry.get("bytes"):
            found.append(f"{path}: {path.stat().st_size} bytes, the manifest says {entry.get('bytes')}")
        found += verify_shard(path, expected_sha256=entry.get("sha256"), deep=deep)
        if not found:
            try:
                with open_shard(path) as shard:
                    if len(shard) != entry.get("frames"):
                        found.append(f"{path}: {len(shard)} frames, the manifest says {entry.get('frames')}")
            except ShardError as exc:
                found.append(str(exc))
        problems += found
        passed += not found
    for path in list_shards([out_dir]):
        if path.name not in listed:
            problems.append(f"{path}: shard file not listed in the manifest")
    for scan, error in sorted(manifest.get("failures", {}).items()):
        warnings.append(f"{scan}: the last run failed on it: {error}")
    lock = lock_path_for(out_dir)
    if lock.exists():
        warnings.append(f"{lock}: a writer holds the folder (or was killed: the next run recovers a stale lock)")
    for tmp in sorted(out_dir.glob(".*.tmp")):
        warnings.append(f"{tmp}: temporary file of an unfinished write (a running or killed convert)")
    return problems, warnings, passed


@click.command("verify", context_settings=CONTEXT_SETTINGS)
@click.argument("target", type=click.Path(exists=True))
@click.option("--quick", is_flag=True, help="Skip decoding every frame (schema and checksums only).")
def command(target, quick) -> None:
    """Verify the shards of folder TARGET against its manifest (or one shard file TARGET).

    Every problem is printed; the exit status is 1 if there is any.
    """
    target = Path(target)
    if target.is_dir():
        problems, warnings, passed = verify_folder(target, deep=not quick)
    else:
        problems, warnings = verify_shard(target, deep=not quick), []
        passed = int(not problems)
    for line in warnings:
        click.echo(f"warning: {line}")
    for line in problems:
        click.echo(f"problem: {line}")
    click.echo(f"verified {target}: {passed} shards ok, {len(problems)} problems, {len(warnings)} warnings")
    if problems:
        raise SystemExit(1)
