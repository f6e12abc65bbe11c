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

Other packages add subcommands: a module listed in :data:`PLUGINS` that exists
provides ``register(subparsers)``, adding parsers whose ``func(args)`` returns
the exit code.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import importlib.util
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from manager.errors import CoralError
from registry.cli_common import load_settings, open_db, redact

#: Modules that add ``coral`` subcommands when installed (``manager.tools``: import, backbone-hash; ``sim_eval.demo``: demo).
PLUGINS = ("manager.tools", "sim_eval.demo")
DEFAULT_REGISTRY_URL = "http://127.0.0.1:8000"


# =========================================================================== server-side commands
def _settings(args: argparse.Namespace, **extra: Any) -> Any:
    return load_settings(getattr(args, "data_dir", None), getattr(args, "database_url", None), **extra)


def _http_protocol(parser: str) -> Any:
    """httptools with the head bounded (registry.api.uvicorn_adapter), or h11 where asked or httptools is missing."""
    if parser == "httptools":
        try:
            from registry.api.uvicorn_adapter import BoundedHttpToolsProtocol
        except ImportError:  # uvicorn without its [standard] extra
            return "h11"
        return BoundedHttpToolsProtocol
    return "h11"


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from registry import migrate

    settings = _settings(args, host=args.host, port=args.port, workers=args.workers, log_level=args.log_level)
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
    log_config["loggers"]["registry"] = {"handlers": ["default"], "level": settings.log_level.upper(), "propagate": False}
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


def cmd_db(args: argparse.Namespace) -> int:
    from registry import migrate

    settings = _settings(args)
    if args.db_command == "upgrade":
        before, after = migrate.upgrade(settings.database_url)
        state = "already at" if before == after else f"upgraded from {before or 'empty'} to"
        print(f"{redact(settings.database_url)}: {state} revision {after}")
    else:
        current = migrate.current_revision(settings.database_url)
        head = migrate.head_revision()
        note = "(head)" if current == head else f"(head is {head}; run `coral db upgrade`)"
        print(f"{current or 'empty'} {note}")
    return 0


def cmd_token(args: argparse.Namespace) -> int:
    from registry import crud

    _, db = open_db(args.data_dir, args.database_url)
    try:
        if args.token_command == "create":
            with db.write() as session:
                row, secret = crud.create_token(session, name=args.name, scope=args.scope)
                scopes = row.scopes.replace(" ", ", ")
            print(f"Created token {args.name!r} with scopes {scopes}. Store it now: it is not shown again.")
            print(secret)
        elif args.token_command == "list":
            with db.read() as session:
                rows = crud.list_tokens(session)
                for row in rows:
                    state = f"revoked {row.revoked_at:%Y-%m-%d %H:%M}" if row.revoked and row.revoked_at else "active"
                    print(f"{row.name:<32} {row.scopes:<20} {row.created_at:%Y-%m-%d %H:%M}  {state}")
                if not rows:
                    print("no tokens; create one with `coral token create --name admin --scope admin`")
        else:
            with db.write() as session:
                crud.revoke_token(session, name=args.name)
            print(f"Revoked token {args.name!r}.")
    finally:
        db.dispose()
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    from registry.gc import collect_garbage
    from registry.store import open_store

    settings, db = open_db(args.data_dir, args.database_url)
    try:
        grace = settings.gc_grace_seconds if args.grace_seconds is None else args.grace_seconds
        report = collect_garbage(db=db, store=open_store(settings), grace_seconds=grace, dry_run=args.dry_run)
    finally:
        db.dispose()
    verb = "would remove" if args.dry_run else "removed"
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
def _client(args: argparse.Namespace) -> Any:
    import httpx

    url = (args.registry or os.environ.get("CORAL_REGISTRY_URL") or DEFAULT_REGISTRY_URL).rstrip("/")
    token = args.token or os.environ.get("CORAL_TOKEN")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    timeout = httpx.Timeout(30.0, read=600.0, write=600.0)
    return httpx.Client(base_url=url + "/api/v1", headers=headers, timeout=timeout)


def _check(response: Any) -> Any:
    if response.status_code >= 400:
        try:
            body = response.json()
            message = f"{body.get('error')}: {body.get('detail')}"
        except ValueError:
            message = response.text[:500]
        print(f"coral: the registry answered {response.status_code}: {message}", file=sys.stderr)
        raise SystemExit(1)
    return response.json()


def cmd_backbone_register(args: argparse.Namespace) -> int:
    body = {
        "hash": args.hash,
        "name": args.name,
        "architecture": args.architecture,
        "param_count": args.param_count,
        "size_bytes": args.size_bytes,
    }
    with _client(args) as client:
        res = client.post("/backbones", json={k: v for k, v in body.items() if v is not None})
        data = _check(res)
    print(f"{'registered' if res.status_code == 201 else 'already registered'}: {data['hash']} {data['name']}")
    return 0


def cmd_push(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.is_file():
        print(f"coral: {path} is not a file", file=sys.stderr)
        return 1
    metadata: dict[str, Any] = {}
    for key, value in (("task_instruction", args.instruction), ("backbone_hash", args.backbone), ("alpha", args.alpha), ("name", args.name)):
        if value is not None:
            metadata[key] = value
    if args.tag:
        metadata["tags"] = list(args.tag)
    with _client(args) as client, open(path, "rb") as fh:
        # httpx streams the file part from disk in chunks; it is never read whole.
        res = client.post(
            "/experts",
            data={"metadata": json.dumps(metadata)},
            files={"file": (path.name, fh, "application/octet-stream")},
        )
        data = _check(res)
    state = "uploaded" if res.status_code == 201 else "already there"
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print(f"{state}: expert {data['id']} v{data['version']} {data['name']!r} sha256 {data['sha256']}")
    return 0


def _fmt_size(n: int) -> str:
    from manager.constants import format_size

    return format_size(n)


def cmd_ls(args: argparse.Namespace) -> int:
    params: list[tuple[str, Any]] = [("limit", args.limit), ("sort", args.sort)]
    for key, value in (("instruction", args.instruction), ("backbone_hash", args.backbone), ("q", args.q)):
        if value:
            params.append((key, value))
    for tag in args.tag or ():
        params.append(("tag", tag))
    if args.include_yanked:
        params.append(("include_yanked", "true"))
    with _client(args) as client:
        data = _check(client.get("/experts", params=params))
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"{'id':>6} {'ver':>4} {'rank':>4} {'size':>9} {'success':>7}  {'backbone':<12}  instruction")
    for e in data["data"]:
        rate = "-" if e["success_rate"] is None else f"{e['success_rate']:.2f}"
        flag = " (yanked)" if e["yanked"] else ""
        print(
            f"{e['id']:>6} {e['version']:>4} {e['rank']:>4} {_fmt_size(e['size_bytes']):>9} {rate:>7}  "
            f"{e['backbone_hash'][:12]:<12}  {e['task_instruction']}{flag}"
        )
    more = " (more: use --limit)" if data.get("next") else ""
    print(f"{len(data['data'])} of {data['count']} experts{more}")
    return 0


# =========================================================================== parser
def build_parser() -> tuple[argparse.ArgumentParser, Any]:
    parser = argparse.ArgumentParser(prog="coral", description="CORAL registry: serve, administer, upload and list experts.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    local = argparse.ArgumentParser(add_help=False)
    local.add_argument("--data-dir", type=Path, help="holds coral.db and blobs/ (CORAL_DATA_DIR; default ~/.local/share/coral)")
    local.add_argument("--database-url", help="SQLAlchemy URL, overrides the data dir's SQLite (CORAL_DATABASE_URL)")

    remote = argparse.ArgumentParser(add_help=False)
    remote.add_argument("--registry", help=f"registry base URL (CORAL_REGISTRY_URL; default {DEFAULT_REGISTRY_URL})")
    remote.add_argument("--token", help="bearer token (CORAL_TOKEN)")
    # Accepted so the same test helper can run every command; clients have no local state.
    remote.add_argument("--data-dir", help=argparse.SUPPRESS)

    p = sub.add_parser("serve", parents=[local], help="run the registry (applies migrations first)")
    p.add_argument("--host", help="CORAL_HOST (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="CORAL_PORT (default 8000)")
    p.add_argument("--workers", type=int, help="uvicorn worker processes (CORAL_WORKERS, default 1)")
    p.add_argument("--log-level", help="CORAL_LOG_LEVEL (default info)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("db", help="catalog schema migrations")
    dbsub = p.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    dbsub.add_parser("upgrade", parents=[local], help="apply pending migrations (safe to run concurrently)").set_defaults(func=cmd_db)
    dbsub.add_parser("current", parents=[local], help="print the catalog's revision").set_defaults(func=cmd_db)

    p = sub.add_parser("token", help="API tokens (on the server's machine)")
    tsub = p.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    c = tsub.add_parser("create", parents=[local], help="create a token; prints it alone on the last line")
    c.add_argument("--name", required=True)
    c.add_argument("--scope", choices=("read", "write", "admin"), default="read")
    c.set_defaults(func=cmd_token)
    tsub.add_parser("list", parents=[local], help="list tokens (never their secrets)").set_defaults(func=cmd_token)
    r = tsub.add_parser("revoke", parents=[local], help="revoke a token by name")
    r.add_argument("name")
    r.set_defaults(func=cmd_token)

    p = sub.add_parser("gc", parents=[local], help="delete orphan blobs and stale upload temp files")
    p.add_argument("--dry-run", action="store_true", help="only list what would be removed")
    p.add_argument("--grace-seconds", type=float, help="keep files younger than this (CORAL_GC_GRACE_SECONDS, default 3600)")
    p.set_defaults(func=cmd_gc)

    from registry import backup, fsck

    fsck.add_subcommand(sub, local)
    backup.add_subcommands(sub, local)

    p = sub.add_parser("backbone", help="backbones (client of the API)")
    bsub = p.add_subparsers(dest="backbone_command", metavar="ACTION", required=True)
    b = bsub.add_parser("register", parents=[remote], help="POST /api/v1/backbones (needs scope write)")
    b.add_argument("--hash", required=True, help="64-hex backbone hash (`coral backbone-hash MODEL`)")
    b.add_argument("--name", required=True)
    b.add_argument("--architecture")
    b.add_argument("--param-count", type=int)
    b.add_argument("--size-bytes", type=int, help="bytes of a full checkpoint")
    b.set_defaults(func=cmd_backbone_register)

    p = sub.add_parser("push", parents=[remote], help="upload an expert file (needs scope write)")
    p.add_argument("file")
    p.add_argument("--instruction", help="task instruction (else read from the file header)")
    p.add_argument("--backbone", help="backbone hash (else read from the file header)")
    p.add_argument("--alpha", type=float, help="LoRA alpha (else read from the file header)")
    p.add_argument("--name")
    p.add_argument("--tag", action="append", help="repeatable")
    p.add_argument("--json", action="store_true", help="print the expert record as JSON")
    p.set_defaults(func=cmd_push)

    p = sub.add_parser("ls", parents=[remote], help="list experts")
    p.add_argument("--instruction", help="exact task (normalized)")
    p.add_argument("--backbone", help="backbone hash")
    p.add_argument("-q", help="substring of instruction or name")
    p.add_argument("--tag", action="append")
    p.add_argument("--include-yanked", action="store_true")
    p.add_argument("--sort", default="-created_at")
    p.add_argument("--limit", type=int, default=100)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_ls)
    return parser, sub


def _register_plugins(subparsers: Any) -> None:
    for name in PLUGINS:
        try:
            if importlib.util.find_spec(name) is None:
                continue
            module = importlib.import_module(name)
        except Exception as exc:  # a broken plugin must not break `coral serve`
            print(f"coral: skipping subcommands of {name}: {exc}", file=sys.stderr)
            continue
        register = getattr(module, "register", None)
        if callable(register):
            register(subparsers)


def main(argv: Sequence[str] | None = None) -> int:
    parser, subparsers = build_parser()
    _register_plugins(subparsers)
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    from pydantic import ValidationError

    try:
        return int(func(args) or 0)
    except CoralError as exc:
        print(f"coral: {exc}", file=sys.stderr)
        return 1
    except ValidationError as exc:  # a CORAL_* setting or option that Settings refuses
        problems = "; ".join(f"CORAL_{'_'.join(str(p) for p in e['loc']).upper()}: {e['msg']}" for e in exc.errors())
        print(f"coral: invalid setting: {problems}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
