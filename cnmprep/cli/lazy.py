"""A click group that imports each command's module only when it is run (fast ``--help``, light start)."""

from __future__ import annotations

import importlib

import click

from cnmprep.cli.errors import guarded_invoke

__all__ = ["LazyGroup"]


class LazyGroup(click.Group):
    """``commands`` maps a command name to ``"module.path:attribute"``. Every command runs through
    :func:`cnmprep.cli.errors.guarded_invoke` (one-line errors, never a raw traceback)."""

    def __init__(self, *args, lazy_commands: dict[str, str] | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lazy_commands = lazy_commands or {}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.lazy_commands))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in self.lazy_commands:
            module_name, attr = self.lazy_commands[name].split(":")
            return getattr(importlib.import_module(module_name), attr)
        return super().get_command(ctx, name)

    def invoke(self, ctx: click.Context):
        return guarded_invoke(super().invoke, ctx)
