"""``coral-pull``: put the right experts on a robot's disk, and keep them there.

::

    coral-pull expert "put the bowl on the plate" --backbone H   # route, fetch, verify; last line: the path
    coral-pull expert 42 --backbone H                           # by expert id
    coral-pull expert 3f9a…e1                                   # by sha256
    coral-pull sync --backbone H --budget 2GB                   # best expert per task, as many as fit
    coral-pull sync --backbone H --channel stable [--watch]     # what each task's channel points at; --watch: follow it
    coral-pull ls | rm ID|SHA | prune | verify [--repair] | pin REF | unpin REF

Every command works offline from the cache (``CORAL_OFFLINE=1`` or ``--offline``: no
network call at all; an unreachable registry also falls back to the cache). Settings:
``CORAL_REGISTRY_URL``, ``CORAL_TOKEN``, ``CORAL_CACHE_DIR``, ``CORAL_CACHE_BUDGET``,
``CORAL_OFFLINE`` (options override them).

Exit status: 0 done; 1 no expert matched (the reason is on stderr: the robot runs the
base model); 2 bad usage or settings; 3 not available offline / registry unreachable;
4 refused by the registry (token, scope, not found); 5 cache, disk or integrity trouble (an
expert without a valid signature by a key of ``CORAL_TRUSTED_KEYS`` included: ``untrusted_expert``).
An error's first stderr line is ``coral-pull: [<code>] <message>``, where ``<code>`` is the
error's stable machine-readable name (``integrity_error``, ``offline``, ...): scripts match
on it and the exit status, never on the wording. Bad usage (an unknown option, a missing
argument) is ``[usage_error]``, exit 2. The CLI is click (:mod:`manager.cli_support`), one
module per command family: :mod:`~manager.cli.pull` (``expert``), :mod:`~manager.cli.sync` and
:mod:`~manager.cli.channel` (``sync``), :mod:`~manager.cli.maintenance` (``ls``, ``rm``,
``prune``, ``verify``, ``pin``, ``unpin``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import click

from manager.cli.exits import (
    EXIT_CACHE,
    EXIT_NO_MATCH,
    EXIT_OFFLINE,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_USAGE,
    err,
    exit_code,
)
from manager.cli.maintenance import (
    ls_command,
    pin_command,
    prune_command,
    rm_command,
    unpin_command,
    verify_command,
)
from manager.cli.options import Common, SizeType, common_options
from manager.cli.pull import expert_command
from manager.cli.sync import sync_command
from manager.cli_support import CONTEXT_SETTINGS, Group, examples, run_cli
from manager.errors import CoralError

HELP = """Put the right experts on a robot's disk, and keep them there.

Every command works offline from the cache (CORAL_OFFLINE=1 or --offline: no network call at all; an unreachable
registry also falls back to the cache). Settings: CORAL_REGISTRY_URL, CORAL_TOKEN, CORAL_CACHE_DIR,
CORAL_CACHE_BUDGET, CORAL_OFFLINE (options override them).

\b
Exit status:
  0  done
  1  no expert matched (the reason is on stderr: the robot runs the base model)
  2  bad usage or settings
  3  not available offline / registry unreachable
  4  refused by the registry (token, scope, not found)
  5  cache, disk or integrity trouble

An error's first stderr line is `coral-pull: [<code>] <message>`, where <code> is the error's stable
machine-readable name (integrity_error, offline, ...): scripts match on it and the exit status, never on the wording.
"""

cli = Group(
    "coral-pull",
    help=HELP,
    context_settings=CONTEXT_SETTINGS,
    epilog=examples(
        'coral-pull expert "put the bowl on the plate" --backbone $BACKBONE',
        "coral-pull sync --backbone $BACKBONE --budget 2GB",
        "coral-pull ls",
        "coral-pull verify --repair",
    ),
)

_COMMANDS = (
    expert_command,
    sync_command,
    ls_command,
    rm_command,
    prune_command,
    verify_command,
    pin_command,
    unpin_command,
)
for _command in _COMMANDS:
    cli.add_command(_command)


def _usage_error(exc: click.ClickException) -> None:
    """Bad usage in the documented error format (``[usage_error]``), then click's usage line and hint."""
    err(f"[usage_error] {exc.format_message()}")
    ctx = getattr(exc, "ctx", None)
    if ctx is not None:
        print(f"{ctx.get_usage()}\nTry '{ctx.command_path} --help' for help.", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return run_cli(
            cli,
            argv,
            prog="coral-pull",
            report=_usage_error,
            interrupted=lambda: err("interrupted; an unfinished download is kept and resumes on the next pull"),
        )
    except CoralError as exc:
        err(f"[{exc.code}] {exc}")
        return exit_code(exc)


__all__ = [
    "EXIT_CACHE",
    "EXIT_NO_MATCH",
    "EXIT_OFFLINE",
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_USAGE",
    "HELP",
    "Common",
    "SizeType",
    "cli",
    "common_options",
    "main",
]
