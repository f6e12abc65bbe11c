"""``coral``: run and administer the registry, and thin HTTP clients of its API.

On the server's machine (read ``--data-dir`` / ``CORAL_*``; no token needed)::

    coral serve --host 127.0.0.1 --port 8000 --data-dir DIR [--workers N]
    coral db upgrade | current
    coral token create --name N --scope read|write|admin     # the token alone on the last line
    coral token list | revoke NAME
    coral gc [--dry-run] [--grace-seconds S]
    coral fsck [--repair]                 # every blob against the catalog (registry/fsck.py)
    coral backup OUT | restore ARCHIVE --data-dir NEW [--force]   (registry/backup.py)

Anywhere (``--registry URL`` / ``CORAL_REGISTRY_URL``, ``--token`` / ``CORAL_TOKEN``)::

    coral backbone register --hash H --name NAME [--architecture A] [--param-count N] [--size-bytes N]
    coral push FILE --instruction TEXT --backbone HASH [--alpha A] [--name N] [--tag T ...]
    coral ls [--instruction TEXT] [--backbone HASH] [-q TEXT] [--tag T] [--json]

Other packages add subcommands through the ``coral.commands`` entry-point group
(``pyproject.toml``: ``import = "manager.tools:import_command"``): each entry point
names a click command, added under the entry point's name. A plugin that fails to
load is skipped with a warning on stderr, so it never breaks ``coral serve``.

The CLI is click (:mod:`manager.cli_support`); :func:`main` returns the exit status:
1 on a :class:`~manager.errors.CoralError`, 2 on bad usage or an invalid setting.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import click

from manager.cli_support import CONTEXT_SETTINGS, Group, examples, run_cli
from manager.errors import CoralError
from registry.backup import backup_command, restore_command
from registry.cli.backbones import backbone_group, backbone_register_command
from registry.cli.db import db_current_command, db_group, db_upgrade_command
from registry.cli.experts import ls_command, push_command
from registry.cli.gc import gc_command
from registry.cli.plugins import PLUGIN_GROUP, add_plugins
from registry.cli.serve import serve_command
from registry.cli.tokens import token_create_command, token_group, token_list_command, token_revoke_command
from registry.fsck import fsck_command

BUILTIN_COMMANDS: tuple[click.Command, ...] = (
    serve_command,
    db_group,
    token_group,
    gc_command,
    fsck_command,
    backup_command,
    restore_command,
    backbone_group,
    push_command,
    ls_command,
)


def build_cli() -> click.Group:
    """The ``coral`` group: the built-in commands and the plugins installed now."""
    group = Group(
        "coral",
        help="CORAL registry: serve, administer, upload and list experts.",
        epilog=examples(
            "coral serve --data-dir /srv/coral",
            "TOKEN=$(coral token create --name admin --scope admin | tail -n1)",
            'coral push bowl.safetensors --instruction "put the bowl on the plate" --backbone $BACKBONE --token $TOKEN',
            "coral ls --backbone $BACKBONE",
        ),
        context_settings=CONTEXT_SETTINGS,
    )
    for command in BUILTIN_COMMANDS:
        group.add_command(command)
    add_plugins(group)
    return group


def main(argv: Sequence[str] | None = None) -> int:
    from pydantic import ValidationError

    try:
        return run_cli(build_cli(), argv, prog="coral")
    except CoralError as exc:
        print(f"coral: {exc}", file=sys.stderr)
        return 1
    except ValidationError as exc:  # a CORAL_* setting or option that Settings refuses
        problems = "; ".join(f"CORAL_{'_'.join(str(p) for p in e['loc']).upper()}: {e['msg']}" for e in exc.errors())
        print(f"coral: invalid setting: {problems}", file=sys.stderr)
        return 2


__all__ = [
    "BUILTIN_COMMANDS",
    "PLUGIN_GROUP",
    "add_plugins",
    "backbone_group",
    "backbone_register_command",
    "build_cli",
    "db_current_command",
    "db_group",
    "db_upgrade_command",
    "gc_command",
    "ls_command",
    "main",
    "push_command",
    "serve_command",
    "token_create_command",
    "token_group",
    "token_list_command",
    "token_revoke_command",
]
