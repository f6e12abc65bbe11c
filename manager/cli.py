"""``coral-pull``: put the right experts on a robot's disk, and keep them there.

::

    coral-pull expert "put the bowl on the plate" --backbone H   # route, fetch, verify; last line: the path
    coral-pull expert 42 --backbone H                           # by expert id
    coral-pull expert 3f9a…e1                                   # by sha256
    coral-pull sync --backbone H --budget 2GB                   # best expert per task, as many as fit
    coral-pull ls | rm ID|SHA | prune | verify [--repair] | pin REF | unpin REF

Every command works offline from the cache (``CORAL_OFFLINE=1`` or ``--offline``: no
network call at all; an unreachable registry also falls back to the cache). Settings:
``CORAL_REGISTRY_URL``, ``CORAL_TOKEN``, ``CORAL_CACHE_DIR``, ``CORAL_CACHE_BUDGET``,
``CORAL_OFFLINE`` (options override them).

Exit status: 0 done; 1 no expert matched (the reason is on stderr: the robot runs the
base model); 2 bad usage or settings; 3 not available offline / registry unreachable;
4 refused by the registry (token, scope, not found); 5 cache, disk or integrity trouble.
An error's first stderr line is ``coral-pull: [<code>] <message>``, where ``<code>`` is the
error's stable machine-readable name (``integrity_error``, ``offline``, ...): scripts match
on it and the exit status, never on the wording.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from manager import constants
from manager.constants import format_size, parse_size
from manager.errors import (
    AuthenticationError,
    CacheError,
    ConfigError,
    CoralError,
    NotFoundError,
    OfflineError,
    PermissionDeniedError,
    RegistryError,
    RegistryUnavailableError,
    RoutingError,
)

EXIT_OK, EXIT_NO_MATCH, EXIT_USAGE, EXIT_OFFLINE, EXIT_REFUSED, EXIT_CACHE = 0, 1, 2, 3, 4, 5


def _exit_code(exc: CoralError) -> int:
    if isinstance(exc, (OfflineError, RegistryUnavailableError)):
        return EXIT_OFFLINE
    if isinstance(exc, CacheError):
        return EXIT_CACHE
    if isinstance(exc, RoutingError):
        return EXIT_NO_MATCH
    if isinstance(exc, (AuthenticationError, PermissionDeniedError, NotFoundError, RegistryError)):
        return EXIT_REFUSED
    if isinstance(exc, ConfigError):
        return EXIT_USAGE
    return EXIT_CACHE


def _err(msg: str) -> None:
    print(f"coral-pull: {msg}", file=sys.stderr)


# --------------------------------------------------------------------------- plumbing
def _settings_offline(args: argparse.Namespace) -> bool:
    return bool(args.offline) or constants.load().offline


def _cache(args: argparse.Namespace) -> Any:
    from manager.cache import ExpertCache

    return ExpertCache(args.cache_dir, args.cache_budget)


def _client(args: argparse.Namespace) -> Any:
    if _settings_offline(args):
        return None
    from manager.client import RegistryClient

    return RegistryClient(args.registry, args.token)


def _rate(e: Mapping[str, Any]) -> str:
    r = e.get("success_rate")
    return "  -  " if r is None else f"{float(r):.2f}"


def _short(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _ago(ts: float) -> str:
    d = max(0.0, time.time() - ts)
    for unit, secs in (("d", 86400), ("h", 3600), ("m", 60)):
        if d >= secs:
            return f"{int(d // secs)}{unit} ago"
    return f"{int(d)}s ago"


# --------------------------------------------------------------------------- commands
def cmd_expert(args: argparse.Namespace) -> int:
    from manager.resolver import RegistryResolver

    cache = _cache(args)
    client = _client(args)
    opts: dict[str, Any] = {"lazy": True}  # an exact match or an id never loads the embedding model
    if args.threshold is not None:
        opts["threshold"] = args.threshold
    if args.margin is not None:
        opts["margin"] = args.margin
    resolver = RegistryResolver(
        client, cache, backbone_hash=args.backbone, offline=client is None, router_options=opts, pin=args.pin,
        progress=None if not args.quiet else False, rate_limit=args.limit_rate,
        mark_active=False,  # a CLI process exits at once: marking its pull active would mean nothing
    )
    try:
        res = resolver.resolve(args.query)
    finally:
        if client is not None:
            client.close()
    if res.path is None:
        runner = f"; runner-up {res.runner_up!r} {res.runner_up_score:.3f}" if res.runner_up and res.runner_up_score is not None else ""
        score = f" (best score {res.score:.3f}{runner})" if res.score is not None else ""
        _err(f"no expert for {args.query!r}{score}: {res.reason}")
        return EXIT_NO_MATCH
    if res.method in ("exact", "embedding"):
        runner = ""
        if res.runner_up is not None and res.runner_up_score is not None:
            runner = f"; runner-up {res.runner_up!r} {res.runner_up_score:.3f}"
        print(f"matched: {res.instruction!r} (method {res.method}, score {res.score:.3f}{runner})")
    else:
        print(f"matched: {res.method} {args.query.strip()} -> {res.instruction!r}")
    fetch = resolver.last_fetch
    moved = "cache hit, 0 bytes downloaded" if fetch is None or fetch.cache_hit else (
        f"downloaded {format_size(fetch.downloaded_bytes)}" + (f" (resumed at {format_size(fetch.resumed_from)})" if fetch.resumed_from else "")
    )
    pinned = ", pinned" if args.pin else ""
    print(f"expert: id {res.expert_id} sha256 {res.sha256} ({moved}{pinned}; {1000 * res.timings.get('total', 0):.0f} ms)")
    print(str(res.path))
    return EXIT_OK


def cmd_sync(args: argparse.Namespace) -> int:
    from manager.cache import select_for_budget

    cache = _cache(args)
    budget = parse_size(args.budget, name="--budget") if args.budget is not None else cache.budget
    if budget > cache.budget:
        raise ConfigError(
            f"--budget {format_size(budget)} is larger than the cache budget {format_size(cache.budget)}",
            field="--budget", fix="Raise CORAL_CACHE_BUDGET (or --cache-budget), or sync a smaller --budget.",
        )
    client = _client(args)
    source = "registry"
    experts: list[dict[str, Any]]
    try:
        if client is None:
            raise RegistryUnavailableError("offline")
        experts = list(client.list_experts(backbone_hash=args.backbone))
        cache.save_catalog(args.backbone, experts, registry=client.url)
    except RegistryUnavailableError:
        snap = cache.load_catalog(args.backbone)
        if snap is None:
            raise OfflineError(f"no registry and no cached catalog for backbone {args.backbone[:12]}…") from None
        experts, fetched_at, _ = snap
        source = f"cached snapshot of {time.strftime('%Y-%m-%d %H:%M', time.localtime(fetched_at))}"
        if client is not None:
            client.close()
        client = None
    chosen = select_for_budget(experts, budget)
    tasks = len({e["normalized_instruction"] if "normalized_instruction" in e else e["task_instruction"] for e in experts if not e.get("yanked")})
    total = sum(int(e["size_bytes"]) for e in chosen)
    print(f"sync: {len(chosen)} of {tasks} tasks fit {format_size(budget)} ({format_size(total)}; catalog: {source})")
    # Touch what is already here first, so fetching the rest evicts other experts, not these.
    for e in chosen:
        if cache.has(str(e["sha256"])):
            cache.touch(str(e["sha256"]))
    missing = 0
    moved = 0
    for e in chosen:
        tag = f"{e['id']:>6}  v{e.get('version', '?'):<3} {_rate(e)}  {format_size(int(e['size_bytes'])):>9}  {_short(str(e['task_instruction']), 60)}"
        if args.dry_run:
            print(f"  {'cached' if cache.has(str(e['sha256'])) else 'would pull':10s} {tag}")
            continue
        try:
            res = cache.fetch(e, client, pin=args.pin, progress=None if not args.quiet else False,
                              rate_limit=args.limit_rate, registry=client.url if client is not None else "")
        except OfflineError:
            missing += 1
            print(f"  {'MISSING':10s} {tag}")
            continue
        moved += res.downloaded_bytes
        print(f"  {'cached' if res.cache_hit else 'pulled':10s} {tag}")
    if client is not None:
        client.close()
    print(f"downloaded {format_size(moved)}; cache holds {format_size(cache.usage().used_bytes)} of {format_size(cache.budget)}")
    if missing:
        _err(f"{missing} selected expert(s) are not in the cache and the registry is not reachable")
        return EXIT_OFFLINE
    return EXIT_OK


def cmd_ls(args: argparse.Namespace) -> int:
    cache = _cache(args)
    entries = cache.entries()
    if args.backbone:
        entries = [b for b in entries if any(e.get("backbone_hash") == args.backbone for e in b.experts)]
    if args.json:
        print(json.dumps([b.to_dict() for b in entries], indent=2, default=str))
        return EXIT_OK
    print(f"{'SHA256':14s} {'IDS':8s} {'SIZE':>9s}  {'LAST USED':10s} {'FLAGS':6s} TASK")
    for b in entries:
        ids = ",".join(str(e["id"]) for e in b.experts) or "-"
        task = str(b.experts[0].get("task_instruction", "")) if b.experts else "(unknown: run coral-pull verify --repair)"
        flags = ("P" if b.pinned else "") + ("A" if b.active else "")
        print(f"{b.sha256[:12]}… {ids:8s} {format_size(b.size):>9s}  {_ago(b.last_used):10s} {flags or '-':6s} {_short(task, 70)}")
    u = cache.usage()
    print(f"{u.blob_count} blob(s), {format_size(u.used_bytes)} of {format_size(u.budget_bytes)} "
          f"({format_size(u.pinned_bytes)} pinned, {format_size(u.active_bytes)} in use); cache {cache.root}")
    return EXIT_OK


def cmd_rm(args: argparse.Namespace) -> int:
    cache = _cache(args)
    for ref in args.refs:
        sha = cache.resolve_ref(ref)
        freed = cache.remove(sha, force=args.force)
        print(f"removed {sha} ({format_size(freed)})")
    return EXIT_OK


def cmd_prune(args: argparse.Namespace) -> int:
    cache = _cache(args)
    target = parse_size(args.budget, name="--budget") if args.budget is not None else None
    evicted = cache.prune(target)
    for sha in evicted:
        print(f"evicted {sha}")
    u = cache.usage()
    print(f"pruned {len(evicted)} blob(s); cache holds {format_size(u.used_bytes)} of {format_size(u.budget_bytes)}")
    return EXIT_OK


def cmd_verify(args: argparse.Namespace) -> int:
    cache = _cache(args)
    known = {e["sha256"]: e for e in cache.experts()}
    report = cache.verify(repair=args.repair)
    for sha in report.corrupt:
        print(f"CORRUPT  {sha}")
    for sha in report.missing:
        print(f"MISSING  {sha}")
    for sha in report.adopted:
        print(f"ORPHAN   {sha} (intact file without an index row{'; adopted' if args.repair else ''})")
    refetched = 0
    if args.repair and (report.corrupt or report.missing):
        client = _client(args)
        if client is not None:
            for sha in report.corrupt + report.missing:
                rec = known.get(sha)
                if rec is None:
                    continue
                try:
                    cache.fetch(rec, client, progress=False, registry=client.url)
                    refetched += 1
                    print(f"REFETCHED {sha}")
                except (RegistryError, CacheError) as exc:
                    _err(f"could not refetch {sha[:12]}…: {exc.message}")
            client.close()
    bad = len(report.corrupt) + len(report.missing)
    print(f"verified {len(report.ok)} blob(s): {len(report.corrupt)} corrupt, {len(report.missing)} missing"
          + (f", {len(report.repaired)} removed, {refetched} fetched again" if args.repair else ""))
    if bad and not args.repair:
        _err("run `coral-pull verify --repair` to delete them (the next pull fetches them again)")
        return EXIT_CACHE
    return EXIT_OK


def cmd_pin(args: argparse.Namespace) -> int:
    cache = _cache(args)
    sha = cache.resolve_ref(args.ref)
    if not cache.has(sha):
        raise NotFoundError(f"{args.ref} is known but its file is not cached", fix="Pull it first: coral-pull expert ID --pin.")
    (cache.pin if args.command == "pin" else cache.unpin)(sha)
    print(f"{'pinned' if args.command == 'pin' else 'unpinned'} {sha}")
    return EXIT_OK


# --------------------------------------------------------------------------- parser
def _size_arg(value: str) -> int:
    try:
        return parse_size(value, name="size")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(exc.message) from None


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--registry", help="registry base URL (CORAL_REGISTRY_URL)")
    common.add_argument("--token", help="bearer token (CORAL_TOKEN)")
    common.add_argument("--cache-dir", type=Path, help="cache folder (CORAL_CACHE_DIR)")
    common.add_argument("--cache-budget", help="cache byte budget, e.g. 4GB (CORAL_CACHE_BUDGET)")
    common.add_argument("--offline", action="store_true", help="never touch the network (CORAL_OFFLINE=1)")
    common.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    ap = argparse.ArgumentParser(prog="coral-pull", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("expert", parents=[common], help="route an instruction (or id, sha256) to an expert and fetch it")
    p.add_argument("query", help="a task instruction, an expert id, or a sha256")
    p.add_argument("--backbone", help="backbone hash the robot runs (needed for instructions)")
    p.add_argument("--pin", action="store_true", help="never evict this expert")
    p.add_argument("--threshold", type=float, help="router cosine threshold (CORAL_ROUTER_THRESHOLD)")
    p.add_argument("--margin", type=float, help="router best-vs-runner-up margin (CORAL_ROUTER_MARGIN)")
    p.add_argument("--limit-rate", type=_size_arg, help="download at most this many bytes per second, e.g. 2MB")
    p.set_defaults(func=cmd_expert)

    p = sub.add_parser("sync", parents=[common], help="fill a budget with the best expert per task")
    p.add_argument("--backbone", required=True)
    p.add_argument("--budget", help="bytes to fill, e.g. 2GB (default: the cache budget)")
    p.add_argument("--pin", action="store_true", help="pin what is synced")
    p.add_argument("--dry-run", action="store_true", help="show the selection, fetch nothing")
    p.add_argument("--limit-rate", type=_size_arg)
    p.set_defaults(func=cmd_sync)

    p = sub.add_parser("ls", parents=[common], help="list the cached experts")
    p.add_argument("--backbone")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_ls)

    p = sub.add_parser("rm", parents=[common], help="remove cached experts by id or sha256")
    p.add_argument("refs", nargs="+", metavar="ID|SHA")
    p.add_argument("--force", action="store_true", help="even if a running process uses it")
    p.set_defaults(func=cmd_rm)

    p = sub.add_parser("prune", parents=[common], help="evict least recently used experts down to the budget; drop leftovers")
    p.add_argument("--budget", help="prune down to this size instead of the cache budget")
    p.set_defaults(func=cmd_prune)

    p = sub.add_parser("verify", parents=[common], help="hash every cached blob")
    p.add_argument("--repair", action="store_true", help="delete bad blobs, fetch them again when online")
    p.set_defaults(func=cmd_verify)

    for name in ("pin", "unpin"):
        p = sub.add_parser(name, parents=[common], help=f"{name} a cached expert")
        p.add_argument("ref", metavar="ID|SHA")
        p.set_defaults(func=cmd_pin)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CoralError as exc:
        _err(f"[{exc.code}] {exc}")
        return _exit_code(exc)
    except KeyboardInterrupt:
        _err("interrupted; an unfinished download is kept and resumes on the next pull")
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
