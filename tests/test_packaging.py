"""Packaging metadata: SPDX licence, the dashboard dependency, PEP 561 markers shipped as package data."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_license_dependencies_and_typed_markers():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["license"] == "MIT"  # an SPDX expression, not the deprecated table
    assert any(dep.startswith("bokeh") for dep in project["project"]["dependencies"])
    assert project["tool"]["setuptools"]["package-data"]["*"] == ["py.typed"]
    requires = project["build-system"]["requires"]
    assert any(r.startswith("setuptools>=") and int(r.split(">=")[1].split(".")[0]) >= 77 for r in requires)
    for package in ("cnmprep", "cnmnet", "pipelines"):
        assert (ROOT / package / "py.typed").is_file(), package
