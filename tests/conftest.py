"""Shared fixtures. Real-data tests read ../shared/data and skip with a reason when it is absent."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
SHARED_REFERENCE = ROOT.parent / "shared" / "reference"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real sample data not found at {path} (only present in the project's workspace)")
    return path


@pytest.fixture
def sevenscenes_seq() -> Path:
    """The 50 real 7-Scenes RedKitchen frames (frame-000150..199) in the raw layout."""
    return _need(SHARED_DATA / "7scenes" / "redkitchen" / "seq-01")


@pytest.fixture
def sun3d_frame() -> Path:
    return _need(SHARED_DATA / "sun3d-frame")


@pytest.fixture
def tum_frame() -> Path:
    return _need(SHARED_DATA / "tum-frame")


@pytest.fixture
def reference_dir() -> Path:
    return _need(SHARED_REFERENCE)
