"""``coral db upgrade`` and ``coral db current``: the catalog's schema migrations."""

from __future__ import annotations

from pathlib import Path

import click

from manager.cli_support import Group, examples
from registry.cli_common import load_settings, local_options, redact


@click.group(
    "db",
    cls=Group,
    help="Catalog schema migrations.",
    epilog=examples(
        "coral db upgrade --data-dir /srv/coral",
        "coral db current --database-url postgresql+psycopg://coral@db/coral",
    ),
)
def db_group() -> None:
    pass


@db_group.command(
    "upgrade",
    help="Apply pending migrations (safe to run concurrently).",
    epilog=examples(
        "coral db upgrade --data-dir /srv/coral",
        "CORAL_DATABASE_URL=postgresql+psycopg://coral@db/coral coral db upgrade",
    ),
)
@local_options
def db_upgrade_command(data_dir: Path | None, database_url: str | None) -> int:
    from registry import migrate

    settings = load_settings(data_dir, database_url)
    before, after = migrate.upgrade(settings.database_url)
    state = "already at" if before == after else f"upgraded from {before or 'empty'} to"
    print(f"{redact(settings.database_url)}: {state} revision {after}")
    return 0


@db_group.command(
    "current",
    help="Print the catalog's revision.",
    epilog=examples(
        "coral db current --data-dir /srv/coral",
    ),
)
@local_options
def db_current_command(data_dir: Path | None, database_url: str | None) -> int:
    from registry import migrate

    settings = load_settings(data_dir, database_url)
    current = migrate.current_revision(settings.database_url)
    head = migrate.head_revision()
    note = "(head)" if current == head else f"(head is {head}; run `coral db upgrade`)"
    print(f"{current or 'empty'} {note}")
    return 0
