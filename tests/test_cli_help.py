"""Every command of both CLIs answers --help, and both groups --version (exit 0)."""

import pytest
from click.testing import CliRunner

from cnmnet.cli.main import COMMANDS as CNMNET_COMMANDS
from cnmnet.cli.main import cli as cnmnet_cli
from cnmprep.cli.main import COMMANDS as CNMPREP_COMMANDS
from cnmprep.cli.main import cli as cnmprep_cli


@pytest.mark.parametrize("group", [cnmprep_cli, cnmnet_cli])
def test_version(group):
    result = CliRunner().invoke(group, ["--version"])
    assert result.exit_code == 0 and "0.1.0" in result.output


@pytest.mark.parametrize("name", sorted(CNMPREP_COMMANDS))
def test_cnmprep_command_help(name):
    result = CliRunner().invoke(cnmprep_cli, [name, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output


@pytest.mark.parametrize("name", sorted(CNMNET_COMMANDS))
def test_cnmnet_command_help(name):
    result = CliRunner().invoke(cnmnet_cli, [name, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output


def test_unknown_command_is_a_usage_error():
    assert CliRunner().invoke(cnmprep_cli, ["no-such-command"]).exit_code == 2


def test_cli_reference_in_sync():
    """docs/cli.md is generated from the commands' help; regenerate with
    `python -m tools.cli_reference > docs/cli.md` after changing a command."""
    from pathlib import Path

    from tools.cli_reference import reference

    committed = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    assert committed == reference(), "docs/cli.md is out of date: python -m tools.cli_reference > docs/cli.md"


def test_config_files_are_the_presets():
    """configs/*.yaml are generated from cnmnet.config.PRESETS (`python -m tools.write_configs`), one per
    preset, and read back as the preset."""
    from cnmnet.config import PRESETS, load_config, preset
    from tools.write_configs import CONFIG_DIR, config_text

    assert sorted(p.stem for p in CONFIG_DIR.glob("*.yaml")) == sorted(PRESETS)
    for name in PRESETS:
        path = CONFIG_DIR / f"{name}.yaml"
        assert path.read_text() == config_text(name), f"{path.name} is stale: python -m tools.write_configs"
        assert load_config(path).to_dict() == preset(name).to_dict()
