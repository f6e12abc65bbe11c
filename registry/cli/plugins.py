"""The ``coral`` subcommands other packages add through the ``coral.commands`` entry-point group."""

from __future__ import annotations

import sys
from importlib.metadata import entry_points

import click

#: The entry-point group other packages add ``coral`` subcommands through.
PLUGIN_GROUP = "coral.commands"


def _warn(message: str) -> None:
    print(f"coral: {message}", file=sys.stderr)


def add_plugins(group: click.Group) -> None:
    """Add the commands of the ``coral.commands`` entry points; one that fails to load is skipped with a warning."""
    for ep in entry_points(group=PLUGIN_GROUP):
        if ep.name in group.commands:  # a built-in command (or an earlier distribution's) keeps its name
            _warn(f"skipping the command {ep.name!r} of {ep.value}: `coral {ep.name}` already exists")
            continue
        try:
            command = ep.load()
        except Exception as exc:  # a broken plugin must not break `coral serve`
            _warn(f"skipping the command {ep.name!r} of {ep.value}: {type(exc).__name__}: {exc}")
            continue
        if not isinstance(command, click.Command):
            _warn(
                f"skipping the command {ep.name!r} of {ep.value}: it is a {type(command).__name__}, not a click command"
            )
            continue
        group.add_command(command, ep.name)
