"""The windows file: JSON Lines records, the settings side file that marks it complete, resume state, reading."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cnmprep import __version__
from cnmprep.errors import DatasetError
from cnmprep.files import atomic_replace, file_sha256, temporary_path
from cnmprep.formats.splits import Split
from cnmprep.limits import MAX_WINDOW_LINE_BYTES
from cnmprep.names import scan_name_problem
from cnmprep.windows.config import WINDOWS_FORMAT, WINDOWS_FORMAT_VERSION, WindowConfig
from cnmprep.windows.generate import ScanWindows, WindowsSummary

__all__ = ["WINDOW_KEYS", "iter_window_records", "read_windows", "run_settings", "settings_path", "Window",
           "shard_fingerprints", "window_lines", "window_records", "windows_output_state", "write_windows"]


def window_lines(windows: ScanWindows, shard_field: str, split_name: str) -> Iterator[str]:
    """The JSON Lines text of one scan's windows (no newline): ``json.dumps(record, separators=(",", ":"))``
    of each :func:`window_records` object, formatted directly (several times faster on millions of lines)."""
    head = (f'{{"scan":{json.dumps(windows.scan)},"shard":{json.dumps(shard_field)},"ref":')
    tail_split = f',"split":{json.dumps(split_name)},"ref_valid_depth":'
    for ref, sources, motion, valid in zip(windows.refs.tolist(), windows.sources.tolist(),
                                           np.round(windows.motion, 4).tolist(),
                                           np.round(windows.ref_valid_depth, 4).tolist()):
        yield (f'{head}{ref},"sources":[{",".join(map(str, sources))}]{tail_split}{valid!r},'
               f'"motion":[{",".join(map(repr, motion))}]}}')


def window_records(windows: ScanWindows, shard_field: str, split_name: str) -> Iterator[dict]:
    """The JSON Lines objects of one scan's windows (``shard_field``: the shard path to write)."""
    for ref, sources, motion, valid in zip(windows.refs.tolist(), windows.sources.tolist(),
                                           np.round(windows.motion, 4).tolist(),
                                           np.round(windows.ref_valid_depth, 4).tolist()):
        yield {"scan": windows.scan, "shard": shard_field, "ref": ref, "sources": sources, "split": split_name,
               "ref_valid_depth": valid, "motion": motion}


def settings_path(output: str | Path) -> Path:
    """The side file of a windows output: ``<output stem>.settings.json`` in the same folder."""
    output = Path(output)
    return output.with_name(f"{output.stem}.settings.json")


def run_settings(config: WindowConfig, split: Split, shard_dir: str | Path) -> dict:
    """The settings recorded in the side file; a re-run with equal settings resumes (skips)."""
    return {"window": asdict(config), "split": split.describe(), "shard_dir": str(Path(shard_dir).resolve()),
            "source_offsets": list(config.source_offsets()), "selection": config.rule()}


def shard_fingerprints(shards: list[Path]) -> dict[str, list[int]]:
    """``{file name: [size in bytes, mtime in ns]}`` of the input shards: a windows output made from other
    files (a shard added, removed or written again) is stale."""
    out = {}
    for path in sorted(Path(p) for p in shards):
        stat = path.stat()
        out[path.name] = [int(stat.st_size), int(stat.st_mtime_ns)]
    return out


def write_windows(output: str | Path, windows: list[ScanWindows], summary: WindowsSummary, settings: dict,
                  split_name: str, inputs: dict[str, list[int]] | None = None) -> Path:
    """Write the JSON Lines file and then its settings side file, each atomically.

    The first line of the JSON Lines file is a header object (``format``, ``format_version``, ``split`` and
    ``selection``: the rule that chose the sources, :meth:`WindowConfig.rule`); it has no ``ref`` key, so
    :func:`iter_window_records` skips it. Every other line is one window.

    ``shard`` fields are written relative to the output's folder (POSIX separators). The side file holds
    ``format``, ``format_version``, ``settings``, ``counters``, ``per_scan``, the scan counts, ``failed``,
    ``windows`` (line count), ``sha256`` of the JSON Lines file, ``complete`` (True when no scan failed) and
    ``inputs`` (:func:`shard_fingerprints` of the shards read, when given). Returns the side file's path.
    """
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(output)
    base = output.parent.resolve()
    count = 0
    header = {"format": WINDOWS_FORMAT, "format_version": WINDOWS_FORMAT_VERSION, "split": split_name,
              "selection": settings.get("selection")}
    with open(tmp, "w") as fh:
        fh.write(json.dumps(header, separators=(",", ":"), sort_keys=True) + "\n")  # no "ref": not a window
        for scan_windows in windows:
            rel = Path(os.path.relpath(Path(scan_windows.shard).resolve(), base)).as_posix()
            for line in window_lines(scan_windows, rel, split_name):
                fh.write(line)
                fh.write("\n")
                count += 1
    atomic_replace(tmp, output)
    side = {
        "format": WINDOWS_FORMAT, "format_version": WINDOWS_FORMAT_VERSION, "output": output.name,
        "settings": settings, "counters": summary.counters, "scans": summary.scans,
        "scans_not_in_split": summary.scans_not_in_split,
        "split_scans_without_shard": summary.split_scans_without_shard, "failed": summary.failed,
        "per_scan": summary.per_scan, "windows": count, "sha256": file_sha256(output),
        "complete": not summary.failed, "created_by": f"cnmprep {__version__}", "inputs": inputs,
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path = settings_path(output)
    tmp_side = temporary_path(path)
    tmp_side.write_text(json.dumps(side, indent=2, sort_keys=True))
    atomic_replace(tmp_side, path)
    return path


def windows_output_state(output: str | Path, settings: dict, inputs: dict[str, list[int]] | None = None) -> str:
    """What is already at ``output``.

    Returns:
        ``"absent"``; ``"done"`` (complete, same settings, checksum matches, and made from the same ``inputs``
        (:func:`shard_fingerprints`) when given: a re-run skips it); ``"different"`` (complete but made with
        other settings: only ``--overwrite`` replaces it); ``"incomplete"`` (a run that had failed scans, a
        file without its side file, a checksum mismatch, an unreadable side file, or windows made from other
        shard files than ``inputs``: a re-run recomputes it).
    """
    output = Path(output)
    side = settings_path(output)
    if not output.exists() and not side.exists():
        return "absent"
    try:
        data = json.loads(side.read_text())
    except (OSError, json.JSONDecodeError):
        return "incomplete"
    if (data.get("format") != WINDOWS_FORMAT or not data.get("complete") or not output.exists()
            or file_sha256(output) != data.get("sha256")):
        return "incomplete"
    if data.get("settings") != settings:
        return "different"
    return "incomplete" if inputs is not None and data.get("inputs") != inputs else "done"


WINDOW_KEYS = ("scan", "shard", "ref", "sources")  # the keys every reader of a windows file needs


def iter_window_records(path: str | Path, required: Iterable[str] = WINDOW_KEYS) -> Iterator[tuple[int, dict]]:
    """(line number, record) of every window of a windows JSON Lines file, in file order.

    Blank lines and a leading header object without ``ref`` (settings) are skipped. Every other line must be
    a UTF-8 JSON object (at most :data:`MAX_WINDOW_LINE_BYTES`) with the ``required`` keys, a valid scan
    name in ``scan``, an int ``ref`` and a list of int ``sources`` (not booleans), none equal to ``ref`` and
    no two equal. Raises :class:`~cnmprep.errors.DatasetError` naming the file and line otherwise.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "windows file not found")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DatasetError(path, f"cannot read windows file: {exc.strerror or exc}") from exc
    required = tuple(required)
    seen_data = False
    for number, data in enumerate(raw.splitlines(), start=1):
        if len(data) > MAX_WINDOW_LINE_BYTES:
            raise DatasetError(path, f"line {number}: {len(data)} bytes, more than a window line can hold "
                                     f"({MAX_WINDOW_LINE_BYTES})")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise DatasetError(path, f"line {number}: not UTF-8 text (byte {exc.start})") from None
        if not text.strip():
            continue
        try:
            record = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DatasetError(path, f"line {number}: not valid JSON ({exc.msg})") from None
        except RecursionError:
            raise DatasetError(path, f"line {number}: JSON nested too deeply") from None
        if not isinstance(record, dict):
            raise DatasetError(path, f"line {number}: expected a JSON object, got {type(record).__name__}")
        if not seen_data and "ref" not in record:
            continue  # header line with the settings
        seen_data = True
        missing = [k for k in required if k not in record]
        if missing:
            raise DatasetError(path, f"line {number}: missing key(s) {', '.join(missing)}")
        sources = record["sources"]
        if not isinstance(sources, list) or not all(isinstance(s, int) and not isinstance(s, bool) for s in sources):
            raise DatasetError(path, f"line {number}: 'sources' must be a list of frame ids, got {sources!r}"[:300])
        ref = record["ref"]
        if not isinstance(ref, int) or isinstance(ref, bool):
            raise DatasetError(path, f"line {number}: 'ref' must be a frame id, got {ref!r}"[:300])
        if ref in sources:
            raise DatasetError(path, f"line {number}: source frame {ref} is the reference itself")
        if len(set(sources)) != len(sources):
            raise DatasetError(path, f"line {number}: 'sources' lists a frame twice: {sources}")
        if "scan" in record:
            problem = scan_name_problem(record["scan"])
            if problem is not None:
                raise DatasetError(path, f"line {number}: {problem}")
        for key in ("shard", "split"):
            if key in record and not isinstance(record[key], str):
                raise DatasetError(path, f"line {number}: {key!r} must be a string, got {type(record[key]).__name__}")
        yield number, record


@dataclass(frozen=True)
class Window:
    """One window: ``shard`` is an absolute path; ``ref`` and ``sources`` are frame ids."""

    scan: str
    shard: Path
    ref: int
    sources: tuple[int, ...]
    split: str
    line: int


def read_windows(path: str | Path, split: str | None = None) -> list[Window]:
    """The windows of a JSON Lines windows file, in file order.

    Args:
        path: the ``.jsonl`` file. Blank lines and a leading header object without ``ref`` (settings) are
            skipped; every other line must be an object with ``scan``, ``shard``, ``ref``, ``sources``.
        split: keep only windows whose ``split`` equals this (None or "" keeps all).
    Returns:
        list of :class:`Window` with shard paths resolved against the file's folder.
    Raises:
        DatasetError naming the file and line on a malformed line.
    """
    path = Path(path)
    out: list[Window] = []
    for lineno, obj in iter_window_records(path):
        win_split = str(obj.get("split", ""))
        if split and win_split != split:
            continue
        out.append(Window(scan=str(obj["scan"]), shard=(path.parent / obj["shard"]).resolve(), ref=obj["ref"],
                          sources=tuple(obj["sources"]), split=win_split, line=lineno))
    return out
