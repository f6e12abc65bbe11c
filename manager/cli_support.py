"""What the project's three click CLIs share: ``coral``, ``coral-pull`` and ``coral-eval``.

* :func:`run_cli` runs a click command in-process the way each module's
  ``main(argv) -> int`` promises: the exit status is returned, never raised; bad usage
  exits 2 with click's message on stderr; a bare group (no subcommand) prints its help on
  stdout and exits 2; Ctrl-C exits 130. The project's own errors
  (:class:`~manager.errors.CoralError` and what else a CLI maps) pass through to the
  caller, who maps them to its exit codes.
* :func:`examples` writes the "Examples:" block every command's help ends with (a test
  checks that each command has one that starts with the command itself).
* :class:`Command` and :func:`multi_value_option`: an option taking all the values that
  follow it (``--tasks a b c``, argparse's ``nargs="*"``), as well as repeated
  (``--tasks a --tasks b``). click options take a fixed number of values, so the command
  spreads ``--tasks a b c`` into ``--tasks a --tasks b --tasks c`` before click parses.

click is a base dependency (pure Python), so ``coral-pull`` has it on every robot.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import click

F = TypeVar("F", bound=Callable[..., Any])

#: click's help screens: ``-h`` as well as ``--help``, and lines up to 100 columns.
CONTEXT_SETTINGS: dict[str, Any] = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


def examples(*lines: str) -> str:
    """An epilog listing example command lines, kept line by line (click's ``\\b`` paragraph)."""
    return "\b\nExamples:\n" + "\n".join(f"  {line}" for line in lines)


class MultiValueOption(click.Option):
    """A repeatable option that also takes every value after it, up to the next option (see :class:`Command`)."""


class Command(click.Command):
    """A click command whose :class:`MultiValueOption` options take all the values that follow them."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        names = {name for p in self.params if isinstance(p, MultiValueOption) for name in p.opts}
        return super().parse_args(ctx, spread_values(args, names) if names else args)


class Group(click.Group):
    """A click group whose commands are :class:`Command` (and whose subgroups are this class)."""

    command_class = Command
    group_class = type


def spread_values(args: Sequence[str], names: set[str]) -> list[str]:
    """``--tasks a b --x`` -> ``--tasks a --tasks b --x`` for the option names given; ``--`` ends it."""
    out: list[str] = []
    current: str | None = None
    for i, arg in enumerate(args):
        if arg == "--":
            out.extend(args[i:])
            return out
        if current is not None and not arg.startswith("-"):
            out += [current, arg]
            continue
        current = arg if arg in names else None
        if current is None:
            out.append(arg)
    return out


def multi_value_option(*decls: str, **attrs: Any) -> Callable[[F], F]:
    """``@multi_value_option("--tasks", help=...)``: the values come as a tuple (empty when not given)."""
    return click.option(*decls, cls=MultiValueOption, multiple=True, **attrs)


def run_cli(
    command: click.Command,
    argv: Sequence[str] | None,
    *,
    prog: str,
    report: Callable[[click.ClickException], None] | None = None,
    interrupted: Callable[[], None] | None = None,
) -> int:
    """Run ``command`` on ``argv`` (None: ``sys.argv[1:]``) and return its exit status; see the module docstring.

    ``report`` writes a usage error instead of click's own message; ``interrupted`` runs on Ctrl-C.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        result = command.main(args=args, prog_name=prog, standalone_mode=False)
    except click.exceptions.NoArgsIsHelpError as exc:
        print(exc.format_message())
        return 2
    except click.ClickException as exc:
        if report is not None:
            report(exc)
        else:
            exc.show()
        return exc.exit_code
    except click.Abort:  # Ctrl-C (click turns KeyboardInterrupt into Abort)
        if interrupted is not None:
            interrupted()
        return 130
    return int(result or 0)


def iter_commands(group: click.Group, ctx: click.Context | None = None) -> Iterator[tuple[list[str], click.Command]]:
    """Every command under ``group``, depth first, with its path of names below the group (the group itself: [])."""
    ctx = ctx or click.Context(group)
    yield [], group
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        if cmd is None:
            continue
        if isinstance(cmd, click.Group):
            for path, sub in iter_commands(cmd, click.Context(cmd, parent=ctx, info_name=name)):
                yield [name, *path], sub
        else:
            yield [name], cmd


__all__ = [
    "CONTEXT_SETTINGS",
    "Command",
    "Group",
    "MultiValueOption",
    "examples",
    "iter_commands",
    "multi_value_option",
    "run_cli",
    "spread_values",
]
