"""Splits: which scans (and, for frame lists, which reference frames) a set of windows is drawn from.

Three kinds, all represented by :class:`Split`:

* a list of scan names, one per line (the ScanNet official ``scannetv2_{train,val,test}.txt`` or any
  such file): windows are generated on every frame of the listed scans;
* a frame list of ``scan frame`` lines (the CNMNet training list ``cnmnet_train_list.txt``): the listed
  frames are the references, sources are taken by frame id as for any window;
* the 7-Scenes test protocol of the CNMNet release (``7scenes-test``): 18 sequences, references at list
  positions ``i`` with ``10 <= i < N - 10`` and ``i % 3 == 0``, sources at positions ``i + 10`` and ``i - 10``.

Blank lines and lines starting with ``#`` are ignored in list files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cnmprep.errors import DatasetError, InputError

__all__ = ["ALL_SCANS", "NAMED_SPLITS", "SEVEN_SCENES_PROTOCOL", "SEVEN_SCENES_TEST_SEQUENCES", "all_scans",
           "load_split", "read_split_file", "restrict_split", "seven_scenes_test_split", "Split"]

#: The 18 test sequences of the release's 7-Scenes evaluation, named as the 7-Scenes reader names scans.
SEVEN_SCENES_TEST_SEQUENCES: tuple[str, ...] = (
    "chess_seq-03", "chess_seq-05", "fire_seq-03", "fire_seq-04", "heads_seq-01",
    "office_seq-02", "office_seq-06", "office_seq-07", "office_seq-09", "pumpkin_seq-01", "pumpkin_seq-07",
    "redkitchen_seq-03", "redkitchen_seq-04", "redkitchen_seq-06", "redkitchen_seq-12", "redkitchen_seq-14",
    "stairs_seq-01", "stairs_seq-04",
)
SEVEN_SCENES_PROTOCOL = "7scenes-test"
ALL_SCANS = "all"


@dataclass(frozen=True)
class Split:
    """A named selection of scans and, optionally, of reference frames.

    Attributes:
        name: the label written into every window's ``split`` field.
        scans: scan names to keep, in the file's order; None keeps every scan.
        frames: for frame lists, scan -> sorted unique reference frame ids; None otherwise.
        units: ``"frame_id"`` (sources at reference frame id +- k * interval) or ``"position"`` (sources at
            reference list position +- k * interval, the 7-Scenes protocol).
        ref_step: default step between reference candidates (frame ids divisible by it, or positions
            divisible by it for ``units="position"``); None leaves it to the window settings.
        source: the file the split was read from, or ``"builtin"``.
    """

    name: str
    scans: tuple[str, ...] | None = None
    frames: dict[str, tuple[int, ...]] | None = None
    units: str = "frame_id"
    ref_step: int | None = None
    source: str = "builtin"
    _scan_set: frozenset[str] = field(default=frozenset(), init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.units not in ("frame_id", "position"):
            raise InputError(f"split units must be 'frame_id' or 'position', got {self.units!r}")
        if self.ref_step is not None and self.ref_step < 1:
            raise InputError(f"split ref_step must be >= 1, got {self.ref_step}")
        object.__setattr__(self, "_scan_set", frozenset(self.scans or ()))

    def includes(self, scan: str) -> bool:
        """True if windows are drawn from ``scan``."""
        return self.scans is None or scan in self._scan_set

    def describe(self) -> dict:
        """JSON-serialisable description for settings files (no frame lists)."""
        return {"name": self.name, "source": self.source, "units": self.units, "ref_step": self.ref_step,
                "num_scans": None if self.scans is None else len(self.scans),
                "num_frames": None if self.frames is None else sum(len(v) for v in self.frames.values())}


def all_scans() -> Split:
    """The split that keeps every scan (label ``"all"``)."""
    return Split(name=ALL_SCANS)


def seven_scenes_test_split() -> Split:
    """The release's 7-Scenes test protocol: 18 sequences, reference positions divisible by 3.

    With the default window settings (interval 10, 3 views, middle reference) it yields exactly the
    release's evaluated frames: positions ``10 <= i < N - 10`` with ``i % 3 == 0`` and sources ``[i + 10,
    i - 10]``. Positions are those of the shard's frames sorted by frame id, so the shard must hold every
    frame of the sequence (convert with ``--every 1``).
    """
    return Split(name=SEVEN_SCENES_PROTOCOL, scans=SEVEN_SCENES_TEST_SEQUENCES, units="position", ref_step=3)


def restrict_split(split: Split, scans: list[str] | tuple[str, ...]) -> Split:
    """``split`` limited to the scans named in ``scans`` (in ``scans``' order).

    The label stays the split's, except for the every-scan split, which becomes ``"scans"``.
    """
    if not scans:
        raise InputError("scans: expected at least one scan name, got none")
    wanted = [s for s in dict.fromkeys(scans) if split.includes(s)]
    frames = None if split.frames is None else {s: split.frames[s] for s in wanted if s in split.frames}
    name = "scans" if split.scans is None and split.name == ALL_SCANS else split.name
    return Split(name=name, scans=tuple(wanted), frames=frames, units=split.units, ref_step=split.ref_step,
                 source=split.source)


NAMED_SPLITS = {SEVEN_SCENES_PROTOCOL: seven_scenes_test_split, ALL_SCANS: all_scans}


def _content_lines(path: Path) -> list[tuple[int, list[str]]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(path, f"cannot read split file: {exc}") from exc
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            out.append((number, stripped.split()))
    return out


def read_split_file(path: str | Path, name: str | None = None) -> Split:
    """Read a scan list (one name per line) or a frame list (``scan frame`` per line) into a :class:`Split`.

    The format is detected from the first content line and every line must follow it. The split is named
    ``name`` or the file's stem (``scannetv2_train.txt`` -> ``"scannetv2_train"``).

    Raises:
        DatasetError: naming the file and line when it is empty, mixes formats or a frame is not an integer.
    """
    path = Path(path)
    lines = _content_lines(path)
    if not lines:
        raise DatasetError(path, "split file lists no scans")
    width = len(lines[0][1])
    if width not in (1, 2):
        raise DatasetError(path, f"line {lines[0][0]}: expected 'scan' or 'scan frame', got {len(lines[0][1])} fields")
    label = name or path.stem
    if width == 1:
        scans: list[str] = []
        seen: set[str] = set()
        for number, fields in lines:
            if len(fields) != 1:
                raise DatasetError(path, f"line {number}: expected one scan name (like line {lines[0][0]}), "
                                         f"got {len(fields)} fields")
            if fields[0] not in seen:
                seen.add(fields[0])
                scans.append(fields[0])
        return Split(name=label, scans=tuple(scans), source=str(path))
    frames: dict[str, set[int]] = {}
    for number, fields in lines:
        if len(fields) != 2:
            raise DatasetError(path, f"line {number}: expected 'scan frame' (like line {lines[0][0]}), "
                                     f"got {len(fields)} fields")
        try:
            frame = int(fields[1])
        except ValueError:
            raise DatasetError(path, f"line {number}: frame {fields[1]!r} is not an integer") from None
        if frame < 0:
            raise DatasetError(path, f"line {number}: frame {frame} is negative")
        frames.setdefault(fields[0], set()).add(frame)
    return Split(name=label, scans=tuple(frames), frames={s: tuple(sorted(f)) for s, f in frames.items()},
                 source=str(path))


def load_split(spec: str | Path | None) -> Split:
    """A split from a name (``"7scenes-test"``, ``"all"``), a list file, or None (every scan)."""
    if spec is None:
        return all_scans()
    if str(spec) in NAMED_SPLITS:
        return NAMED_SPLITS[str(spec)]()
    path = Path(spec)
    if not path.is_file():
        raise InputError(f"split: expected a list file or one of {sorted(NAMED_SPLITS)}, got {str(spec)!r} "
                         f"(no such file)")
    return read_split_file(path)
