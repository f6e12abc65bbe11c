"""The cache's upkeep from a shell: ``coral-pull ls``, ``rm``, ``prune``, ``verify``, ``pin`` and ``unpin``."""

from __future__ import annotations

import json

import click

from manager.cli.columns import ago, short
from manager.cli.exits import EXIT_CACHE, EXIT_OK, err
from manager.cli.options import Common, common_options, open_cache, open_client
from manager.cli_support import Command, examples
from manager.constants import format_size, parse_size
from manager.errors import CacheError, NotFoundError, RegistryError


@click.command(
    "ls",
    cls=Command,
    help="List the cached experts.",
    epilog=examples(
        "coral-pull ls",
        "coral-pull ls --backbone $BACKBONE --json",
    ),
)
@click.option("--backbone", help="only experts of this backbone")
@click.option("--json", "as_json", is_flag=True, help="print the cache entries as JSON")
@common_options
def ls_command(common: Common, backbone: str | None, as_json: bool) -> int:
    cache = open_cache(common)
    entries = cache.entries()
    if backbone:
        entries = [b for b in entries if any(e.get("backbone_hash") == backbone for e in b.experts)]
    if as_json:
        print(json.dumps([b.to_dict() for b in entries], indent=2, default=str))
        return EXIT_OK
    print(f"{'SHA256':14s} {'IDS':8s} {'SIZE':>9s}  {'LAST USED':10s} {'FLAGS':6s} TASK")
    for b in entries:
        ids = ",".join(str(e["id"]) for e in b.experts) or "-"
        task = (
            str(b.experts[0].get("task_instruction", "")) if b.experts else "(unknown: run coral-pull verify --repair)"
        )
        flags = ("P" if b.pinned else "") + ("A" if b.active else "")
        print(
            f"{b.sha256[:12]}… {ids:8s} {format_size(b.size):>9s}  {ago(b.last_used):10s} "
            f"{flags or '-':6s} {short(task, 70)}"
        )
    u = cache.usage()
    print(
        f"{u.blob_count} blob(s), {format_size(u.used_bytes)} of {format_size(u.budget_bytes)} "
        f"({format_size(u.pinned_bytes)} pinned, {format_size(u.active_bytes)} in use); cache {cache.root}"
    )
    return EXIT_OK


@click.command(
    "rm",
    cls=Command,
    help="Remove cached experts by id or sha256.",
    epilog=examples(
        "coral-pull rm 12",
        "coral-pull rm 12 3f9a0c1e --force",
    ),
)
@click.argument("refs", nargs=-1, required=True, metavar="ID|SHA...")
@click.option("--force", is_flag=True, help="even if a running process uses it")
@common_options
def rm_command(common: Common, refs: tuple[str, ...], force: bool) -> int:
    cache = open_cache(common)
    for ref in refs:
        sha = cache.resolve_ref(ref)
        freed = cache.remove(sha, force=force)
        print(f"removed {sha} ({format_size(freed)})")
    return EXIT_OK


@click.command(
    "prune",
    cls=Command,
    help="Evict least recently used experts down to the budget; drop leftovers.",
    epilog=examples(
        "coral-pull prune",
        "coral-pull prune --budget 1GB",
    ),
)
@click.option("--budget", metavar="SIZE", help="prune down to this size instead of the cache budget")
@common_options
def prune_command(common: Common, budget: str | None) -> int:
    cache = open_cache(common)
    target = parse_size(budget, name="--budget") if budget is not None else None
    evicted = cache.prune(target)
    for sha in evicted:
        print(f"evicted {sha}")
    u = cache.usage()
    print(f"pruned {len(evicted)} blob(s); cache holds {format_size(u.used_bytes)} of {format_size(u.budget_bytes)}")
    return EXIT_OK


@click.command(
    "verify",
    cls=Command,
    help="Hash every cached blob.",
    epilog=examples(
        "coral-pull verify",
        "coral-pull verify --repair",
    ),
)
@click.option("--repair", is_flag=True, help="delete bad blobs, fetch them again when online")
@common_options
def verify_command(common: Common, repair: bool) -> int:
    cache = open_cache(common)
    known = {e["sha256"]: e for e in cache.experts()}
    report = cache.verify(repair=repair)
    for sha in report.corrupt:
        print(f"CORRUPT  {sha}")
    for sha in report.missing:
        print(f"MISSING  {sha}")
    for sha in report.adopted:
        print(f"ORPHAN   {sha} (intact file without an index row{'; adopted' if repair else ''})")
    refetched = 0
    if repair and (report.corrupt or report.missing):
        client = open_client(common)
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
                    err(f"could not refetch {sha[:12]}…: {exc.message}")
            client.close()
    bad = len(report.corrupt) + len(report.missing)
    print(
        f"verified {len(report.ok)} blob(s): {len(report.corrupt)} corrupt, {len(report.missing)} missing"
        + (f", {len(report.repaired)} removed, {refetched} fetched again" if repair else "")
    )
    if bad and not repair:
        err("run `coral-pull verify --repair` to delete them (the next pull fetches them again)")
        return EXIT_CACHE
    return EXIT_OK


def _pin(common: Common, ref: str, *, pinned: bool) -> int:
    cache = open_cache(common)
    sha = cache.resolve_ref(ref)
    if not cache.has(sha):
        raise NotFoundError(
            f"{ref} is known but its file is not cached", fix="Pull it first: coral-pull expert ID --pin."
        )
    (cache.pin if pinned else cache.unpin)(sha)
    print(f"{'pinned' if pinned else 'unpinned'} {sha}")
    return EXIT_OK


@click.command(
    "pin",
    cls=Command,
    help="Pin a cached expert (never evicted).",
    epilog=examples("coral-pull pin 12", "coral-pull pin 3f9a0c1e"),
)
@click.argument("ref", metavar="ID|SHA")
@common_options
def pin_command(common: Common, ref: str) -> int:
    return _pin(common, ref, pinned=True)


@click.command("unpin", cls=Command, help="Unpin a cached expert.", epilog=examples("coral-pull unpin 12"))
@click.argument("ref", metavar="ID|SHA")
@common_options
def unpin_command(common: Common, ref: str) -> int:
    return _pin(common, ref, pinned=False)


__all__ = ["ls_command", "pin_command", "prune_command", "rm_command", "unpin_command", "verify_command"]
