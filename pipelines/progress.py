"""The driver's progress display: tqdm bars over scans and frames, on a terminal only.

The jobs report frames through :mod:`cnmprep.progress`; the runners (``pipelines.runner`` in-process,
``pipelines.cluster`` on dask) feed these bars from those reports.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

__all__ = ["progress_bar", "progress_echo", "progress_shown"]


def progress_bar(total: int | None, desc: str, unit: str, position: int = 0, quiet: bool = False) -> Any:
    """A tqdm bar on the terminal: count, rate and, with a ``total``, the ETA. Disabled when stderr is not a
    terminal (tqdm's ``disable=None``) and with ``quiet``."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, position=position, disable=True if quiet else None,
                leave=True, dynamic_ncols=True, smoothing=0.1)


def progress_shown(quiet: bool = False) -> bool:
    """Whether the progress bars are drawn: stderr is a terminal and not ``quiet``."""
    return not quiet and sys.stderr.isatty()


def progress_echo(echo: Callable[[str], None]) -> Callable[[str], None]:
    """``echo`` for lines printed while progress bars may be drawn: above the bars (tqdm.write) when they are."""
    if not progress_shown():
        return echo

    def write(line: str) -> None:
        from tqdm import tqdm

        tqdm.write(line)

    return write
