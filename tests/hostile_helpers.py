"""Shared makers of hostile inputs for the tests/test_hostile_*.py suite."""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))
from test_fusion import write_room_shard  # noqa: E402

from cnmnet.cli.main import cli as cnmnet_cli  # noqa: E402
from cnmprep.cli.main import cli as cnmprep_cli  # noqa: E402

HOSTILE_NAMES = ("..", "/abs/path", "a/b", "javascript:alert(1)", "../../x", "<script>x</script>", ".hidden", "")


def good_shard(path: Path, frames: int = 3, with_cnm: bool = False) -> Path:
    """A small valid shard of the analytic room (64x48, raw colour)."""
    write_room_shard(path, num_frames=frames, width=64, height=48, with_cnm=with_cnm)
    return path


def set_attr(path: Path, name: str, value) -> None:
    with h5py.File(path, "r+") as f:
        f.attrs[name] = value


def edit_dataset(path: Path, name: str, edit) -> None:
    """Replace dataset ``name`` by ``edit(array)`` (None deletes it)."""
    with h5py.File(path, "r+") as f:
        data = f[name][()]
        del f[name]
        new = edit(data)
        if new is not None:
            f.create_dataset(name, data=new)


def run(cli, args: list[str]):
    """Invoke a CLI group like a user would (through the group, so its one error path applies)."""
    return CliRunner().invoke(cli, args, catch_exceptions=False)


def assert_one_line_error(result, *needles: str) -> None:
    """Exit 1, no traceback on the output, and an error line naming every needle."""
    out = result.output
    assert result.exit_code == 1, out
    assert "Traceback" not in out, out
    assert any(all(n in line for n in needles) for line in out.splitlines()), (needles, out)


__all__ = ["HOSTILE_NAMES", "assert_one_line_error", "cnmnet_cli", "cnmprep_cli", "edit_dataset", "good_shard", "np",
           "run", "set_attr"]
