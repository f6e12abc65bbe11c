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

import copy
import json
import os
import sys
from collections.abc import Sequence
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import click

from manager.cli_support import CONTEXT_SETTINGS, Command, Group, examples, run_cli
from manager.errors import CoralError
from registry.backup import backup_command, restore_command
from registry.cli_common import load_settings, local_options, open_db, redact, remote_options
from registry.fsck import fsck_command

#: The entry-point group other packages add ``coral`` subcommands through.
PLUGIN_GROUP = "coral.commands"


# =========================================================================== server-side commands
def _http_protocol(parser: str) -> Any:
    """httptools with the head bounded (registry.api.uvicorn_adapter), or h11 where asked or httptools is missing."""
    if parser == "httptools":
        try:
            from registry.api.uvicorn_adapter import BoundedHttpToolsProtocol
        except ImportError:  # uvicorn without its [standard] extra
            return "h11"
        return BoundedHttpToolsProtocol
    return "h11"


@click.command(
    "serve",
    cls=Command,
    help="Run the registry (applies migrations first).",
    epilog=examples(
        "coral serve --data-dir /srv/coral",
        "coral serve --host 0.0.0.0 --port 8000 --workers 4 --database-url postgresql+psycopg://coral@db/coral",
        "CORAL_DATA_DIR=/srv/coral CORAL_PORT=9000 coral serve",
    ),
)
@local_options
@click.option("--host", help="CORAL_HOST (default 127.0.0.1)")
@click.option("--port", type=int, help="CORAL_PORT (default 8000)")
@click.option("--workers", type=int, help="uvicorn worker processes (CORAL_WORKERS, default 1)")
@click.option("--log-level", help="CORAL_LOG_LEVEL (default info)")
def serve_command(
    data_dir: Path | None,
    database_url: str | None,
    host: str | None,
    port: int | None,
    workers: int | None,
    log_level: str | None,
) -> int:
    import uvicorn

    from registry import migrate

    settings = load_settings(data_dir, database_url, host=host, port=port, workers=workers, log_level=log_level)
    # Worker processes rebuild Settings from the environment: hand them exactly ours.
    os.environ.update(settings.child_env())
    _, revision = migrate.upgrade(settings.database_url)
    print(
        f"coral: catalog {redact(settings.database_url)} at revision {revision}; blobs in {settings.storage_url}",
        flush=True,
    )
    # uvicorn's logging setup plus our "registry.*" loggers on the same handler.
    from uvicorn.config import LOGGING_CONFIG

    log_config = copy.deepcopy(LOGGING_CONFIG)
    log_config["loggers"]["registry"] = {
        "handlers": ["default"],
        "level": settings.log_level.upper(),
        "propagate": False,
    }
    uvicorn.run(
        "registry.app:create_app_from_env",
        log_config=log_config,
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_level=settings.log_level,
        http=_http_protocol(settings.http_parser),
        h11_max_incomplete_event_size=settings.max_http_header_bytes,
        timeout_graceful_shutdown=10,
        server_header=False,
    )
    return 0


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


@click.command(
    "gc",
    cls=Command,
    help="Delete orphan blobs and stale upload temp files.",
    epilog=examples(
        "coral gc --dry-run --data-dir /srv/coral",
        "coral gc --grace-seconds 600",
    ),
)
@local_options
@click.option("--dry-run", is_flag=True, help="only list what would be removed")
@click.option("--grace-seconds", type=float, help="keep files younger than this (CORAL_GC_GRACE_SECONDS, default 3600)")
def gc_command(data_dir: Path | None, database_url: str | None, dry_run: bool, grace_seconds: float | None) -> int:
    from registry.gc import collect_garbage
    from registry.store import open_store

    settings, db = open_db(data_dir, database_url)
    try:
        grace = settings.gc_grace_seconds if grace_seconds is None else grace_seconds
        report = collect_garbage(db=db, store=open_store(settings), grace_seconds=grace, dry_run=dry_run)
    finally:
        db.dispose()
    verb = "would remove" if dry_run else "removed"
    for sha in report.orphan_blobs:
        print(f"{verb} orphan blob {sha}")
    for name in report.temp_files:
        print(f"{verb} stale upload {name}")
    for intent in report.stale_intents:
        print(f"{verb} stale upload intent {intent}")
    print(
        f"gc: {verb} {len(report.orphan_blobs)} orphan blobs ({report.orphan_bytes} bytes) and "
        f"{len(report.temp_files)} stale temp files; kept {report.kept_young} blobs younger than {grace:g}s "
        f"and {report.kept_in_flight} uploads in flight; {verb} {len(report.stale_intents)} stale upload intents, "
        f"kept {report.kept_intent} blobs named by the {report.live_intents} live ones"
    )
    return 0


# =========================================================================== HTTP clients
# Through manager.client.RegistryClient, as everything else that talks to the registry: the same settings
# (--registry/--token, else CORAL_REGISTRY_URL/CORAL_TOKEN or CORAL_CONFIG), retries and error classes.


@click.group(
    "backbone",
    cls=Group,
    help="Backbones (client of the API).",
    epilog=examples(
        "coral backbone register --hash $(coral backbone-hash ./my-vla | tail -n1) --name my-vla-0.8b --token $TOKEN",
    ),
)
def backbone_group() -> None:
    pass


@backbone_group.command(
    "register",
    help="POST /api/v1/backbones (needs scope write).",
    epilog=examples(
        "coral backbone register --hash $BACKBONE --name my-vla-0.8b --param-count 800000000 --size-bytes 3200000000",
        "coral backbone register --hash $(coral backbone-hash ./my-vla | tail -n1) --name my-vla-0.8b "
        "--registry http://registry:8000 --token $TOKEN",
    ),
)
@remote_options
@click.option("--hash", "backbone_hash", required=True, help="64-hex backbone hash (`coral backbone-hash MODEL`)")
@click.option("--name", required=True)
@click.option("--architecture")
@click.option("--param-count", type=int)
@click.option("--size-bytes", type=int, help="bytes of a full checkpoint")
def backbone_register_command(
    registry: str | None,
    token: str | None,
    backbone_hash: str,
    name: str,
    architecture: str | None,
    param_count: int | None,
    size_bytes: int | None,
) -> int:
    from manager.client import RegistryClient

    with RegistryClient(registry, token) as client:
        data, created = client.register_backbone(
            hash=backbone_hash, name=name, architecture=architecture, param_count=param_count, size_bytes=size_bytes
        )
    print(f"{'registered' if created else 'already registered'}: {data['hash']} {data['name']}")
    return 0


@click.command(
    "push",
    cls=Command,
    help="Upload an expert file (needs scope write).",
    epilog=examples(
        "coral push stack-blocks.safetensors --tag libero --token $TOKEN",
        'coral push e.safetensors --instruction "put the bowl on the plate" --backbone $BACKBONE --alpha 32 --json',
    ),
)
@remote_options
@click.argument("file")
@click.option("--instruction", help="task instruction (else read from the file header)")
@click.option("--backbone", help="backbone hash (else read from the file header)")
@click.option("--alpha", type=float, help="LoRA alpha (else read from the file header)")
@click.option("--name")
@click.option("--tag", multiple=True, help="repeatable")
@click.option("--json", "as_json", is_flag=True, help="print the expert record as JSON")
def push_command(
    registry: str | None,
    token: str | None,
    file: str,
    instruction: str | None,
    backbone: str | None,
    alpha: float | None,
    name: str | None,
    tag: tuple[str, ...],
    as_json: bool,
) -> int:
    path = Path(file)
    if not path.is_file():
        print(f"coral: {path} is not a file", file=sys.stderr)
        return 1
    metadata: dict[str, Any] = {}
    for key, value in (
        ("task_instruction", instruction),
        ("backbone_hash", backbone),
        ("alpha", alpha),
        ("name", name),
    ):
        if value is not None:
            metadata[key] = value
    if tag:
        metadata["tags"] = list(tag)
    from manager.client import RegistryClient

    with RegistryClient(registry, token) as client:
        data, created = client.upload_expert(path, metadata)  # streamed from disk, never read whole
    state = "uploaded" if created else "already there"
    if as_json:
        print(json.dumps(data, indent=2))
    else:
        print(f"{state}: expert {data['id']} v{data['version']} {data['name']!r} sha256 {data['sha256']}")
    return 0


@click.command(
    "ls",
    cls=Command,
    help="List experts.",
    epilog=examples(
        "coral ls --backbone $BACKBONE",
        'coral ls --instruction "put the bowl on the plate" --include-yanked',
        "coral ls -q bowl --tag libero --sort -success_rate --limit 20 --json",
    ),
)
@remote_options
@click.option("--instruction", help="exact task (normalized)")
@click.option("--backbone", help="backbone hash")
@click.option("-q", "q", metavar="TEXT", help="substring of instruction or name")
@click.option("--tag", multiple=True, help="repeatable")
@click.option("--include-yanked", is_flag=True)
@click.option("--sort", default="-created_at", show_default=True)
@click.option("--limit", type=int, default=100, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="print the API's page as JSON")
def ls_command(
    registry: str | None,
    token: str | None,
    instruction: str | None,
    backbone: str | None,
    q: str | None,
    tag: tuple[str, ...],
    include_yanked: bool,
    sort: str,
    limit: int,
    as_json: bool,
) -> int:
    from manager.client import RegistryClient
    from manager.constants import format_size

    with RegistryClient(registry, token) as client:
        data = client.list_experts_page(
            limit=limit,
            sort=sort,
            instruction=instruction or None,
            backbone_hash=backbone or None,
            q=q or None,
            tag=list(tag) or None,
            include_yanked=include_yanked or None,
        )
    if as_json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"{'id':>6} {'ver':>4} {'rank':>4} {'size':>9} {'success':>7}  {'backbone':<12}  instruction")
    for e in data["data"]:
        rate = "-" if e["success_rate"] is None else f"{e['success_rate']:.2f}"
        flag = " (yanked)" if e["yanked"] else ""
        print(
            f"{e['id']:>6} {e['version']:>4} {e['rank']:>4} {format_size(e['size_bytes']):>9} {rate:>7}  "
            f"{e['backbone_hash'][:12]:<12}  {e['task_instruction']}{flag}"
        )
    more = " (more: use --limit)" if data.get("next") else ""
    print(f"{len(data['data'])} of {data['count']} experts{more}")
    return 0


# =========================================================================== the group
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


if __name__ == "__main__":
    sys.exit(main())
