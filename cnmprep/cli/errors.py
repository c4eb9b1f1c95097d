"""One error path for every command of ``cnmprep`` and ``cnmnet``.

An expected failure (a :class:`~cnmprep.errors.CnmprepError`: bad input, a lock held; an ``OSError``: disk
full, read-only folder, permission, missing file) is one line naming the path and the cause, exit status 1.
Anything else is a bug: the traceback goes to a file and the terminal gets ``internal error: ...`` with
that file's path, exit status 1. Usage errors stay click's (exit 2).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import click

from cnmprep.errors import CnmprepError, describe_os_error

__all__ = ["as_click_error", "guarded_invoke", "TRACEBACK_DIR_ENV", "write_traceback"]

TRACEBACK_DIR_ENV = "CNMPREP_TRACEBACK_DIR"
"""Environment variable naming the folder of traceback files (default: the system's temporary folder)."""

def write_traceback(exc: BaseException) -> Path | None:
    """Write the traceback of ``exc`` (and the command line) to a new file; its path, or None if that fails."""
    folder = Path(os.environ.get(TRACEBACK_DIR_ENV) or tempfile.gettempdir())
    name = f"cnmprep-internal-error-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.txt"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / name
        path.write_text(f"command: {' '.join(sys.argv)}\n\n"
                        + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
        return path
    except OSError:
        return None


def as_click_error(exc: BaseException) -> click.ClickException:
    """The one-line error a command reports for ``exc`` (not for click's own exceptions)."""
    if isinstance(exc, CnmprepError):
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return click.ClickException(text)
    if isinstance(exc, OSError):
        return click.ClickException(describe_os_error(exc))
    if isinstance(exc, MemoryError):
        return click.ClickException("out of memory (the input or --size is too large for this machine)")
    path = write_traceback(exc)
    where = f"traceback in {path}" if path is not None else "the traceback could not be written"
    first = str(exc).splitlines()[0] if str(exc) else ""
    return click.ClickException(f"internal error: {type(exc).__name__}{': ' + first if first else ''} ({where})")


def guarded_invoke(invoke, ctx: click.Context):
    """Run ``invoke(ctx)``, turning every non-click exception into :func:`as_click_error`."""
    try:
        return invoke(ctx)
    except (click.exceptions.Exit, click.ClickException, click.Abort, SystemExit, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - the one place every command's failures are reported
        raise as_click_error(exc) from exc
