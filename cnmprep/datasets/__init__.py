"""Dataset readers behind one interface (:class:`~cnmprep.datasets.base.ScanReader`) and scan discovery.

``find_scans(src)`` accepts a dataset root (every scan under it), one scan folder, or one ``.sens`` file,
detects the dataset unless told, and returns one reader per scan.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from cnmprep.datasets.base import Frame, ScanReader
from cnmprep.datasets.scannet import ScanNetReader
from cnmprep.datasets.sevenscenes import SevenScenesReader, sevenscenes_split
from cnmprep.datasets.simplerecon import SimpleReconReader
from cnmprep.datasets.sun3d import Sun3dReader
from cnmprep.datasets.tum import TumReader
from cnmprep.errors import DatasetError, InputError

READERS: dict[str, type[ScanReader]] = {"scannet": ScanNetReader, "7scenes": SevenScenesReader, "sun3d": Sun3dReader,
                                        "tum": TumReader, "simplerecon": SimpleReconReader}
LAYOUT_HINT = ("a ScanNet .sens file or export folder (color/, depth/, pose/), a 7-Scenes seq-XX folder, "
               "a SUN3D sequence (image/, depth/, extrinsics/), a TUM RGB-D sequence (rgb.txt, depth.txt), "
               "a SimpleRecon-layout scan (sensor_data/, <scan>.txt), or a root holding such scans")

__all__ = ["READERS", "Frame", "ScanNetReader", "ScanReader", "SevenScenesReader", "SimpleReconReader", "Sun3dReader",
           "TumReader", "detect_dataset", "find_scans", "reader_for", "sevenscenes_split"]


def _check_dataset(dataset: str) -> None:
    if dataset != "auto" and dataset not in READERS:
        raise InputError(f"dataset must be 'auto' or one of {sorted(READERS)}, got {dataset!r}")


def detect_dataset(path: str | Path) -> str | None:
    """Name of the dataset of which ``path`` is one scan, or None (looks at names only)."""
    path = Path(path)
    for name, reader in READERS.items():
        if reader.detect(path):
            return name
    return None


def reader_for(path: str | Path, dataset: str = "auto") -> ScanReader:
    """The reader of one scan (a scan folder or a ``.sens`` file).

    Raises DatasetError if ``path`` is missing, is not a scan of ``dataset``, or matches no layout.
    """
    _check_dataset(dataset)
    path = Path(path)
    if not path.exists():
        raise DatasetError(path, "does not exist")
    detected = detect_dataset(path)
    if detected is None:
        raise DatasetError(path, f"matches no known dataset layout (expected {LAYOUT_HINT})")
    if dataset != "auto" and detected != dataset:
        if READERS[dataset].detect(path):
            detected = dataset
        else:
            raise DatasetError(path, f"is not a {dataset} scan (--dataset {dataset}); it looks like {detected}")
    return READERS[detected](path)


def find_scans(src: str | Path, dataset: str = "auto", split_names: Iterable[str] | None = None, *,
               split: Iterable[str] | None = None) -> list[ScanReader]:
    """Readers for every scan ``src`` denotes, in sorted order.

    Args:
        src: a dataset root (every scan under it, of one dataset or several), one scan folder, or one
            ``.sens`` file.
        dataset: ``"auto"`` (detect) or one of ``READERS``; with a name, only that dataset's layouts count.
        split_names: if given, keep only scans whose name is in it (for roots; a single scan given directly
            must be in it too). ``split`` is the same argument under its other name.
    Returns:
        Non-empty list of readers (construction is cheap; files are read when frames are streamed).
    Raises:
        DatasetError: ``src`` is missing, matches no layout, is not of ``dataset``, or no scan is in the split.
    """
    _check_dataset(dataset)
    if split_names is not None and split is not None:
        raise InputError("give split_names or split, not both")
    names = split_names if split_names is not None else split
    wanted = None if names is None else {str(n).strip() for n in names if str(n).strip()}
    src = Path(src)
    if not src.exists():
        raise DatasetError(src, "does not exist")
    if detect_dataset(src) is not None:
        readers = [reader_for(src, dataset)]
    else:
        candidates = READERS if dataset == "auto" else {dataset: READERS[dataset]}
        readers = [cls(path) for cls in candidates.values() for path in cls.discover(src)]
        if not readers:
            if dataset != "auto":
                others = [name for name, cls in READERS.items() if name != dataset and cls.discover(src)]
                if others:
                    raise DatasetError(src, f"holds no {dataset} scans (--dataset {dataset}); it holds "
                                       f"{', '.join(others)} scans")
            raise DatasetError(src, f"matches no known dataset layout and holds no scans (expected {LAYOUT_HINT})")
    if wanted is not None:
        kept = [r for r in readers if r.name in wanted]
        if not kept:
            raise DatasetError(src, f"none of its {len(readers)} scans is in the split ({len(wanted)} names)")
        readers = kept
    return sorted(readers, key=lambda r: (r.dataset, r.name, str(r.path)))
