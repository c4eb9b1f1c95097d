"""One writer per output: a lock file beside the outputs, with stale-lock recovery.

``convert``, ``build-cnm``, ``qa``, ``make-windows``, ``train`` and ``infer`` hold a lock on their output
while they run: ``<folder>/.cnmprep.lock`` for an output folder, ``<folder>/.<name>.lock`` for an output file.
The file is created with ``O_CREAT | O_EXCL`` (atomic on local file systems and NFSv3+) and holds the
writer's host, pid, command and start time as JSON. A second writer waits up to ``wait`` seconds, then
refuses with a :class:`~cnmprep.errors.LockError` naming the holder. A lock is stale, and is removed, when
its host is this host and its pid is no longer running (a killed run), or when it is empty or unreadable
and older than :data:`TORN_LOCK_SECONDS` (a writer killed between creating and filling it). A lock held by
another host is never broken automatically: the message says which file to remove.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from cnmprep.errors import LockError

__all__ = ["FOLDER_LOCK_NAME", "TORN_LOCK_SECONDS", "lock_path_for", "OutputLock", "process_alive"]

FOLDER_LOCK_NAME = ".cnmprep.lock"
TORN_LOCK_SECONDS = 30.0


def process_alive(pid: int) -> bool:
    """True if a process with this id runs on this host (also when it belongs to another user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def lock_path_for(output: str | Path, is_folder: bool = True) -> Path:
    """The lock file of an output folder (``<folder>/.cnmprep.lock``) or file (``<parent>/.<name>.lock``)."""
    output = Path(output)
    return output / FOLDER_LOCK_NAME if is_folder else output.with_name(f".{output.name}.lock")


class OutputLock:
    """Exclusive lock of one output (a context manager).

    Args:
        output: the output folder (``is_folder``) or file.
        command: what holds it, for the message a second writer gets (e.g. ``"cnmprep convert"``).
        wait: seconds to wait for a live holder before refusing (0 = refuse at once).
        poll: seconds between attempts while waiting.
    """

    def __init__(self, output: str | Path, command: str, *, is_folder: bool = True, wait: float = 0.0,
                 poll: float = 0.2) -> None:
        self.output = Path(output)
        self.is_folder = is_folder
        self.path = lock_path_for(self.output, is_folder)
        self.command = command
        self.wait = float(wait)
        self.poll = float(poll)
        self.held = False
        self.recovered: list[dict] = []

    def _holder(self) -> dict | None:
        try:
            text = self.path.read_text()
            return json.loads(text) if text.strip() else None
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return None

    def _is_stale(self, holder: dict | None) -> bool:
        if holder is None or not isinstance(holder, dict):
            try:
                age = time.time() - self.path.stat().st_mtime
            except FileNotFoundError:
                return False  # released meanwhile; the next attempt takes it
            return age > TORN_LOCK_SECONDS
        pid = holder.get("pid")
        return holder.get("host") == socket.gethostname() and isinstance(pid, int) and not process_alive(pid)

    def acquire(self) -> OutputLock:
        """Take the lock; LockError if another live writer holds it after ``wait`` seconds."""
        (self.output if self.is_folder else self.output.parent).mkdir(parents=True, exist_ok=True)
        deadline = time.monotonic() + self.wait
        record = {"host": socket.gethostname(), "pid": os.getpid(), "command": self.command,
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        while True:
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if self._is_stale(holder):
                    self.recovered.append(holder or {})
                    self.path.unlink(missing_ok=True)
                    continue
                if time.monotonic() >= deadline:
                    who = (f"{holder.get('command', '?')} (pid {holder.get('pid')} on {holder.get('host')}, since "
                           f"{holder.get('started')})" if holder else "a writer that is starting")
                    raise LockError(f"{self.output}: another writer is using it: {who}; wait for it to finish, "
                                    f"or remove {self.path} if that process is gone") from None
                time.sleep(self.poll)
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(record))
            self.held = True
            return self

    def release(self) -> None:
        """Remove the lock file if this process holds it."""
        if not self.held:
            return
        holder = self._holder()
        if holder is None or holder.get("pid") == os.getpid():
            self.path.unlink(missing_ok=True)
        self.held = False

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
