"""The log of a training run: ``log.jsonl`` (one JSON object per record, appended in one write) and, where
tensorboard is importable, TensorBoard events under ``tensorboard/``; and reading the log back (curves, plots).

A record has ``kind`` ("train" or "val"), ``stage``, ``step`` and float values. A kill can tear only the last
line; a resumed run drops the records written after the checkpoint it resumes from.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from cnmprep.errors import InputError
from cnmprep.files import atomic_write_text

__all__ = ["LOG_NAME", "RunLog", "read_log"]

LOG_NAME = "log.jsonl"


class RunLog:
    """JSON-lines log of the run (main process only) and a TensorBoard log when tensorboard is importable."""

    def __init__(self, run_dir: Path, enabled: bool, resume_step: int | None, drop_val_of: str | None = None
                 ) -> None:
        """``resume_step``: the step of the checkpoint a resumed run continues from (None: a new run, the log
        starts empty); ``drop_val_of``: a stage whose validation at ``resume_step`` will be redone (a stage
        resumed with no step left runs its end again), so its record there is dropped too."""
        self.path = run_dir / LOG_NAME
        self.enabled = enabled
        self.tensorboard = None
        if not enabled:
            return
        if resume_step is not None and self.path.exists():
            # drop records written after the checkpoint we resume from (they will be recomputed) and a line
            # torn by a kill in the middle of a write
            def keep(record: dict) -> bool:
                step = record.get("step", 0)
                redone = (drop_val_of is not None and record.get("kind") == "val" and step == resume_step
                          and record.get("stage") == drop_val_of)
                return step <= resume_step and not redone

            kept = [line for line, record in _log_lines(self.path) if record is not None and keep(record)]
            atomic_write_text(self.path, "".join(line + "\n" for line in kept))
        elif resume_step is None:
            self.path.write_text("")
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # a dependency; an environment without it still trains, and says so
            print(f"warning: tensorboard is not installed: no TensorBoard events in {run_dir} "
                  "(log.jsonl and curves.png are still written)", flush=True)
        else:
            self.tensorboard = SummaryWriter(str(run_dir / "tensorboard"))

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
        if self.tensorboard is not None:
            for k, v in record.items():
                if isinstance(v, float) and k != "time" and math.isfinite(v):
                    self.tensorboard.add_scalar(f"{record['kind']}/{record['stage']}/{k}", v, record["step"])

    def close(self) -> None:
        if self.tensorboard is not None:
            self.tensorboard.close()


def _log_lines(path: Path) -> list[tuple[str, dict | None]]:
    """(line, record) of every non-blank line of a log; record None for a line that is not a JSON object
    (a line torn by a kill: only the last line can be, as each record is appended in one write)."""
    out = []
    for line in path.read_bytes().decode("utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            record = None
        out.append((line, record if isinstance(record, dict) else None))
    return out


def read_log(run_dir: str | Path, kind: str = "train") -> list[dict[str, Any]]:
    """The records of one kind ("train" or "val") from a run's ``log.jsonl`` (a torn last line is skipped;
    a damaged line elsewhere raises InputError naming it)."""
    path = Path(run_dir) / LOG_NAME
    if not path.exists():
        raise InputError(f"{path}: no training log")
    lines = _log_lines(path)
    for number, (_, record) in enumerate(lines[:-1], start=1):
        if record is None:
            raise InputError(f"{path}: record {number} is not a JSON object (damaged log)")
    return [r for _, r in lines if r is not None and r.get("kind") == kind]
