"""The driver side of a shard-producing run: skip finished shards, run the rest, record the manifest.

Used by ``cnmprep convert`` and ``cnmprep build-cnm``. Tasks are any picklable objects with attributes
``scan`` (shard name), ``out_dir`` and ``source`` and a method-free job function ``fn(task) -> record``.
The driver alone writes ``manifest.json``; it does so after every finished scan so that a killed run
resumes from what is complete and verified.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cnmprep.formats.manifest import load_manifest, manifest_entry, shard_is_done, write_manifest
from cnmprep.names import path_under
from pipelines.progress import progress_echo
from pipelines.runner import run_scan_tasks

__all__ = ["run_shard_jobs", "RunSummary"]


@dataclass
class RunSummary:
    """Counts and records of one run. ``ok`` is True when no scan failed."""

    records: list[dict] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.records)

    @property
    def ok(self) -> bool:
        return self.count("failed") == 0

    @property
    def frames(self) -> int:
        return sum(int(r.get("frames", 0)) for r in self.records if r["status"] == "ok")

    def lines(self) -> list[str]:
        """Human-readable summary: one line per failure, then the totals."""
        out = [f"FAILED {r['scan']}: {r.get('error', 'unknown error')}" for r in self.records
               if r["status"] == "failed"]
        invalid = sum(int(r.get("invalid_poses", 0)) for r in self.records if r["status"] == "ok")
        fallback = sum(int(r.get("plane_fallback_frames", 0)) for r in self.records if r["status"] == "ok")
        out.append(f"summary: {self.count('ok')} written, {self.count('skipped')} already complete, "
                   f"{self.count('failed')} failed; {self.frames} frames written, {invalid} with invalid poses"
                   + (f" ({fallback} of them with per-frame planes, not the scan's)" if fallback else ""))
        return out


def run_shard_jobs(fn: Callable[[Any], dict], tasks: Sequence[Any], out_dir: str | Path, *,
                   overwrite: bool = False, workers: int | None = 1, scheduler: str | None = None,
                   settings: dict | None = None, desc: str = "scans",
                   echo: Callable[[str], None] | None = None, quiet: bool = False,
                   frame_count: Callable[[Any], int | None] | None = None) -> RunSummary:
    """Run the tasks whose shard is not already complete and verified (all of them with ``overwrite``).

    Args:
        fn: job function writing ``<out_dir>/<task.scan>.h5`` atomically and returning a record.
        tasks: one per scan.
        out_dir: folder of the shards and the manifest.
        settings: JSON-serialisable settings recorded in each manifest entry.
        echo: receives one line per finished scan (e.g. ``click.echo``); printed above the progress bars
            when they are drawn (on a terminal).
        quiet: only errors reach ``echo``; no progress bars.
        frame_count: the number of frames a task will write (None if unknown): the frame bar's total and ETA.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if echo is not None:
        echo = progress_echo(echo)
    say = None if quiet else echo  # lines that are not errors
    manifest = load_manifest(out_dir)
    summary = RunSummary()
    todo = []
    for task in tasks:
        if not overwrite and shard_is_done(out_dir, task.scan, manifest):
            summary.records.append({"scan": task.scan, "status": "skipped",
                                    "frames": manifest["shards"][task.scan]["frames"]})
            if say:
                say(f"skip {task.scan}: complete and verified")
        else:
            todo.append(task)
    sources = {t.scan: str(t.source) for t in todo}

    def record_result(record: dict) -> None:
        scan = record["scan"]
        if record["status"] == "ok":
            entry = manifest_entry(path_under(out_dir, f"{scan}.h5"), sources.get(scan, ""), settings or {})
            write_manifest(out_dir, {scan: entry})
        elif record["status"] == "failed":
            write_manifest(out_dir, {}, failures={scan: record.get("error", "")})
        if record["status"] == "failed":
            if echo:
                echo(f"error {scan}: {record.get('error')}")
        elif say:
            say(f"{record['status']} {scan}: {record.get('frames', 0)} frames in {record['seconds']:.1f} s")
        if record.get("warning") and echo:  # flagged frames are shown like errors, also with --quiet
            echo(f"warning {scan}: {record['warning']}")

    total = _total_frames(todo, frame_count) if frame_count is not None and todo else None
    summary.records.extend(run_scan_tasks(fn, todo, workers=workers, scheduler=scheduler, desc=desc,
                                          on_result=record_result, total_frames=total, quiet=quiet,
                                          echo=None if quiet else (echo or print)))
    return summary


def _total_frames(tasks: Sequence[Any], frame_count: Callable[[Any], int | None]) -> int | None:
    """Sum of ``frame_count`` over the tasks; None when any is unknown (or its source cannot be read now:
    the job itself reports that error)."""
    total = 0
    for task in tasks:
        try:
            count = frame_count(task)
        except Exception:  # noqa: BLE001 - a count is a hint for the ETA; the job reports bad sources
            return None
        if count is None:
            return None
        total += int(count)
    return total
