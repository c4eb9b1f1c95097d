"""``make-windows`` over a folder of shards: one task per shard through the runner, then one windows file.

The window logic (generation, filters, the file and its settings side file) is :mod:`cnmprep.windows`;
this module only distributes the shards' frame tables and writes the result.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from cnmprep.errors import InputError
from cnmprep.formats.manifest import list_shards
from cnmprep.formats.splits import Split, all_scans
from cnmprep.windows import (
    FrameTableTask,
    WindowConfig,
    WindowsSummary,
    frame_table_job,
    generate_windows,
    run_settings,
    settings_path,
    shard_fingerprints,
    windows_output_state,
    write_windows,
)
from pipelines.runner import run_scan_tasks

__all__ = ["make_windows"]


def make_windows(shard_dir: str | Path, output: str | Path, config: WindowConfig, split: Split | None = None, *,
                 workers: int | None = 1, scheduler: str | None = None, overwrite: bool = False,
                 echo: Callable[[str], None] | None = None) -> WindowsSummary | None:
    """Read every shard of ``shard_dir`` the split includes (one task per shard, through the pipeline
    runner), generate and filter windows and write ``output`` and its settings side file.

    Returns the summary, or None when ``output`` is already complete with the same settings (and not
    ``overwrite``). Raises :class:`InputError` when ``output`` holds a complete result of other settings and
    ``overwrite`` is False, or when ``shard_dir`` holds no shard.
    """
    split = split or all_scans()
    output = Path(output)
    settings = run_settings(config, split, shard_dir)
    shards = list_shards([shard_dir])
    if not shards:
        raise InputError(f"{shard_dir}: expected a folder of shards (*.h5), found none")
    included = [p for p in shards if split.includes(p.stem)]
    inputs = shard_fingerprints(included)
    state = windows_output_state(output, settings, inputs)
    if state == "done" and not overwrite:
        if echo:
            echo(f"skip {output}: complete with the same settings and shards")
        return None
    if state == "different" and not overwrite:
        raise InputError(f"{output}: already holds windows made with other settings (see "
                         f"{settings_path(output).name}); pass --overwrite to replace them")
    tasks = [FrameTableTask(scan=p.stem, source=str(p)) for p in included]
    records = run_scan_tasks(frame_table_job, tasks, workers=workers, scheduler=scheduler, desc="shards")
    tables = [r["table"] for r in records if r["status"] == "ok"]
    failed = {r["scan"]: r.get("error", "unknown error") for r in records if r["status"] != "ok"}
    windows, summary = generate_windows(tables, config, split, shard_scans=failed)
    summary.scans_not_in_split = len(shards) - len(tasks)
    summary.failed = failed
    write_windows(output, windows, summary, settings, split.name, inputs)
    return summary
