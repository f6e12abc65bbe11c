"""``coral token create``, ``list`` and ``revoke``: API tokens, on the server's machine."""

from __future__ import annotations

from pathlib import Path

import click

from manager.cli_support import Group, examples
from registry.cli_common import local_options, open_db


@click.group(
    "token",
    cls=Group,
    help="API tokens (on the server's machine).",
    epilog=examples(
        "coral token create --name robot-07 --scope read",
        "coral token list --data-dir /srv/coral",
        "coral token revoke robot-07",
    ),
)
def token_group() -> None:
    pass


@token_group.command(
    "create",
    help="Create a token; prints it alone on the last line.",
    epilog=examples(
        "coral token create --name admin --scope admin --data-dir /srv/coral",
        "TOKEN=$(coral token create --name trainer --scope write | tail -n1)",
    ),
)
@local_options
@click.option("--name", required=True, help="a unique name (revoke it by this name)")
@click.option("--scope", type=click.Choice(["read", "write", "admin"]), default="read", show_default=True)
def token_create_command(data_dir: Path | None, database_url: str | None, name: str, scope: str) -> int:
    from registry import crud

    _, db = open_db(data_dir, database_url)
    try:
        with db.write() as session:
            row, secret = crud.create_token(session, name=name, scope=scope)
            scopes = row.scopes.replace(" ", ", ")
        print(f"Created token {name!r} with scopes {scopes}. Store it now: it is not shown again.")
        print(secret)
    finally:
        db.dispose()
    return 0


@token_group.command(
    "list",
    help="List tokens (never their secrets).",
    epilog=examples(
        "coral token list --data-dir /srv/coral",
    ),
)
@local_options
def token_list_command(data_dir: Path | None, database_url: str | None) -> int:
    from registry import crud

    _, db = open_db(data_dir, database_url)
    try:
        with db.read() as session:
            rows = crud.list_tokens(session)
            for row in rows:
                state = f"revoked {row.revoked_at:%Y-%m-%d %H:%M}" if row.revoked and row.revoked_at else "active"
                print(f"{row.name:<32} {row.scopes:<20} {row.created_at:%Y-%m-%d %H:%M}  {state}")
            if not rows:
                print("no tokens; create one with `coral token create --name admin --scope admin`")
    finally:
        db.dispose()
    return 0


@token_group.command(
    "revoke",
    help="Revoke a token by name.",
    epilog=examples(
        "coral token revoke robot-07 --data-dir /srv/coral",
    ),
)
@local_options
@click.argument("name")
def token_revoke_command(data_dir: Path | None, database_url: str | None, name: str) -> int:
    from registry import crud

    _, db = open_db(data_dir, database_url)
    try:
        with db.write() as session:
            crud.revoke_token(session, name=name)
        print(f"Revoked token {name!r}.")
    finally:
        db.dispose()
    return 0
