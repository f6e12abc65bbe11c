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
argument) is ``[usage_error]``, exit 2. The CLI is click (:mod:`manager.cli_support`).
"""

from __future__ import annotations

import functools
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from manager import constants
from manager.cli_support import CONTEXT_SETTINGS, Group, examples, run_cli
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
@dataclass(frozen=True)
class Common:
    """The options every command takes (they override the ``CORAL_*`` settings)."""

    registry: str | None
    token: str | None
    cache_dir: Path | None
    cache_budget: str | None
    offline: bool
    quiet: bool


_COMMON_OPTIONS = (
    click.option("--registry", metavar="URL", help="registry base URL (CORAL_REGISTRY_URL)"),
    click.option("--token", help="bearer token (CORAL_TOKEN)"),
    click.option("--cache-dir", type=click.Path(path_type=Path), metavar="DIR", help="cache folder (CORAL_CACHE_DIR)"),
    click.option("--cache-budget", metavar="SIZE", help="cache byte budget, e.g. 4GB (CORAL_CACHE_BUDGET)"),
    click.option("--offline", is_flag=True, help="never touch the network (CORAL_OFFLINE=1)"),
    click.option("-q", "--quiet", is_flag=True, help="no progress bar"),
)


def common_options(f: Callable[..., int]) -> Callable[..., int]:
    """Add the common options; the command receives them as one ``common: Common`` argument."""

    @functools.wraps(f)
    def command(
        *,
        registry: str | None,
        token: str | None,
        cache_dir: Path | None,
        cache_budget: str | None,
        offline: bool,
        quiet: bool,
        **kwargs: Any,
    ) -> int:
        return f(common=Common(registry, token, cache_dir, cache_budget, offline, quiet), **kwargs)

    for option in reversed(_COMMON_OPTIONS):
        command = option(command)
    return command


class SizeType(click.ParamType):
    """A byte count with units (``2MB``, ``512KiB``), read as :func:`manager.constants.parse_size` reads it."""

    name = "size"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> int:
        if isinstance(value, int):
            return value
        try:
            return parse_size(str(value), name="size")
        except ConfigError as exc:
            self.fail(exc.message, param, ctx)


def _settings_offline(common: Common) -> bool:
    return common.offline or constants.load().offline


def _cache(common: Common) -> Any:
    from manager.cache import ExpertCache

    return ExpertCache(common.cache_dir, common.cache_budget)


def _client(common: Common) -> Any:
    if _settings_offline(common):
        return None
    from manager.client import RegistryClient

    return RegistryClient(common.registry, common.token)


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


@cli.command(
    "expert",
    help="Route an instruction (or id, sha256) to an expert and fetch it; its path alone on the last line.",
    short_help="Route an instruction (or id, sha256) to an expert and fetch it.",
    epilog=examples(
        'coral-pull expert "put the bowl on the plate" --backbone $BACKBONE',
        'EXPERT=$(coral-pull expert "put the bowl on the plate" --backbone $BACKBONE | tail -n1)',
        "coral-pull expert 12 --pin",
        "coral-pull expert 3f9a0c...e1 --offline",
        'coral-pull expert "put the bowl on the plate" --backbone $BACKBONE --channel stable',
    ),
)
@click.argument("query")
@click.option("--backbone", help="backbone hash the robot runs (needed for instructions)")
@click.option(
    "--channel", metavar="NAME", help="the expert this channel points at for the task, instead of the best one"
)
@click.option("--pin", is_flag=True, help="never evict this expert")
@click.option("--threshold", type=float, help="router cosine threshold (CORAL_ROUTER_THRESHOLD)")
@click.option("--margin", type=float, help="router best-vs-runner-up margin (CORAL_ROUTER_MARGIN)")
@click.option("--limit-rate", type=SizeType(), help="download at most this many bytes per second, e.g. 2MB")
@common_options
def expert_command(
    common: Common,
    query: str,
    backbone: str | None,
    channel: str | None,
    pin: bool,
    threshold: float | None,
    margin: float | None,
    limit_rate: int | None,
) -> int:
    from manager.resolver import RegistryResolver

    cache = _cache(common)
    client = _client(common)
    opts: dict[str, Any] = {"lazy": True}  # an exact match or an id never loads the embedding model
    if threshold is not None:
        opts["threshold"] = threshold
    if margin is not None:
        opts["margin"] = margin
    resolver = RegistryResolver(
        client,
        cache,
        backbone_hash=backbone,
        offline=client is None,
        router_options=opts,
        pin=pin,
        progress=None if not common.quiet else False,
        rate_limit=limit_rate,
        mark_active=False,  # a CLI process exits at once: marking its pull active would mean nothing
        channel=channel,
    )
    try:
        res = resolver.resolve(query)
    finally:
        if client is not None:
            client.close()
    if res.path is None:
        runner = (
            f"; runner-up {res.runner_up!r} {res.runner_up_score:.3f}"
            if res.runner_up and res.runner_up_score is not None
            else ""
        )
        score = f" (best score {res.score:.3f}{runner})" if res.score is not None else ""
        _err(f"no expert for {query!r}{score}: {res.reason}")
        return EXIT_NO_MATCH
    if res.method in ("exact", "embedding"):
        runner = ""
        if res.runner_up is not None and res.runner_up_score is not None:
            runner = f"; runner-up {res.runner_up!r} {res.runner_up_score:.3f}"
        print(f"matched: {res.instruction!r} (method {res.method}, score {res.score:.3f}{runner})")
    else:
        print(f"matched: {res.method} {query.strip()} -> {res.instruction!r}")
    fetch = resolver.last_fetch
    moved = (
        "cache hit, 0 bytes downloaded"
        if fetch is None or fetch.cache_hit
        else (
            f"downloaded {format_size(fetch.downloaded_bytes)}"
            + (f" (resumed at {format_size(fetch.resumed_from)})" if fetch.resumed_from else "")
        )
    )
    pinned = ", pinned" if pin else ""
    print(
        f"expert: id {res.expert_id} sha256 {res.sha256} ({moved}{pinned}; {1000 * res.timings.get('total', 0):.0f} ms)"
    )
    print(str(res.path))
    return EXIT_OK


@cli.command(
    "sync",
    help="Fill a budget with the best expert per task, or follow a release channel (--channel); "
    "with CORAL_TRUSTED_KEYS, only experts a trusted key signed.",
    epilog=examples(
        "coral-pull sync --backbone $BACKBONE --budget 2GB",
        "coral-pull sync --backbone $BACKBONE --dry-run",
        "coral-pull sync --backbone $BACKBONE --pin --limit-rate 5MB",
        "coral-pull sync --backbone $BACKBONE --channel stable --watch",
    ),
)
@click.option("--backbone", required=True, help="backbone hash the robot runs")
@click.option(
    "--channel",
    metavar="NAME",
    help="the expert each task's channel NAME points at, instead of the best one "
    "(with CORAL_TRUSTED_KEYS: only experts a trusted key signed)",
)
@click.option(
    "--watch", is_flag=True, help="with --channel: keep running and apply every move (long poll) within seconds"
)
@click.option("--budget", "budget_size", metavar="SIZE", help="bytes to fill, e.g. 2GB (default: the cache budget)")
@click.option("--pin", is_flag=True, help="pin what is synced")
@click.option("--dry-run", is_flag=True, help="show the selection, fetch nothing")
@click.option("--limit-rate", type=SizeType(), help="download at most this many bytes per second, e.g. 2MB")
@common_options
def sync_command(
    common: Common,
    backbone: str,
    channel: str | None,
    watch: bool,
    budget_size: str | None,
    pin: bool,
    dry_run: bool,
    limit_rate: int | None,
) -> int:
    from manager.selection import select_for_budget

    if channel is not None or watch:
        return _sync_channel(
            common,
            backbone,
            channel,
            watch=watch,
            pin=pin,
            limit_rate=limit_rate,
            budget_given=budget_size is not None,
            dry_run=dry_run,
        )
    cache = _cache(common)
    budget = _sync_budget(cache, budget_size)
    client, experts, source = _sync_catalog(cache, _client(common), backbone)
    chosen = select_for_budget(experts, budget)
    tasks = len(
        {
            e["normalized_instruction"] if "normalized_instruction" in e else e["task_instruction"]
            for e in experts
            if not e.get("yanked")
        }
    )
    total = sum(int(e["size_bytes"]) for e in chosen)
    print(f"sync: {len(chosen)} of {tasks} tasks fit {format_size(budget)} ({format_size(total)}; catalog: {source})")
    refused = _untrusted(chosen, client, cache, backbone)
    # Touch what is already here first, so fetching the rest evicts other experts, not these.
    for e in chosen:
        if int(e["id"]) not in refused and cache.has(str(e["sha256"])):
            cache.touch(str(e["sha256"]))
    missing = 0
    moved = 0
    for e in chosen:
        tag = (
            f"{e['id']:>6}  v{e.get('version', '?'):<3} {_rate(e)}  {format_size(int(e['size_bytes'])):>9}  "
            f"{_short(str(e['task_instruction']), 60)}"
        )
        if int(e["id"]) in refused:
            print(f"  {'REFUSED':10s} {tag}")
            continue
        if dry_run:
            print(f"  {'cached' if cache.has(str(e['sha256'])) else 'would pull':10s} {tag}")
            continue
        try:
            res = cache.fetch(
                e,
                client,
                pin=pin,
                progress=None if not common.quiet else False,
                rate_limit=limit_rate,
                registry=client.url if client is not None else "",
            )
        except OfflineError:
            missing += 1
            print(f"  {'MISSING':10s} {tag}")
            continue
        moved += res.downloaded_bytes
        print(f"  {'cached' if res.cache_hit else 'pulled':10s} {tag}")
    if client is not None:
        client.close()
    print(
        f"downloaded {format_size(moved)}; "
        f"cache holds {format_size(cache.usage().used_bytes)} of {format_size(cache.budget)}"
    )
    for exc in refused.values():
        _err(f"[{exc.code}] {exc.message}")
    if refused:
        return EXIT_CACHE
    if missing:
        _err(f"{missing} selected expert(s) are not in the cache and the registry is not reachable")
        return EXIT_OFFLINE
    return EXIT_OK


def _sync_budget(cache: Any, budget_size: str | None) -> int:
    budget = parse_size(budget_size, name="--budget") if budget_size is not None else int(cache.budget)
    if budget > cache.budget:
        raise ConfigError(
            f"--budget {format_size(budget)} is larger than the cache budget {format_size(cache.budget)}",
            field="--budget",
            fix="Raise CORAL_CACHE_BUDGET (or --cache-budget), or sync a smaller --budget.",
        )
    return budget


def _sync_catalog(cache: Any, client: Any, backbone: str) -> tuple[Any, list[dict[str, Any]], str]:
    """(the client, None where the registry is not reachable; the backbone's experts; where they came from)."""
    try:
        if client is None:
            raise RegistryUnavailableError("offline")
        experts = list(client.list_experts(backbone_hash=backbone))
        cache.save_catalog(backbone, experts, registry=client.url)
        return client, experts, "registry"
    except RegistryUnavailableError:
        snap = cache.load_catalog(backbone)
        if snap is None:
            raise OfflineError(f"no registry and no cached catalog for backbone {backbone[:12]}…") from None
        experts, fetched_at, _ = snap
        if client is not None:
            client.close()
        return None, experts, f"cached snapshot of {time.strftime('%Y-%m-%d %H:%M', time.localtime(fetched_at))}"


def _untrusted(chosen: Sequence[Mapping[str, Any]], client: Any, cache: Any, backbone: str) -> dict[int, CoralError]:
    """With ``CORAL_TRUSTED_KEYS``: expert id -> why no trusted key approved it, checked before a byte is fetched.

    As a channel pull does: the signatures come from the registry (kept for offline use), else from
    those an earlier pull kept; without trusted keys nothing is required.
    """
    from manager.signing import TrustedKeys, check_expert

    trusted = TrustedKeys.from_settings()
    if trusted is None or not chosen:
        return {}
    from manager.channels import ChannelClient, ChannelStore
    from manager.errors import UntrustedExpertError

    store = ChannelStore(cache.root)
    signer = ChannelClient.alongside(client) if client is not None else None
    refused: dict[int, CoralError] = {}
    try:
        for e in chosen:
            sha = str(e["sha256"]).lower()
            signatures = store.signatures(sha)
            if signer is not None:
                try:
                    signatures = signer.expert_signatures(int(e["id"]))
                except RegistryUnavailableError:
                    signer.close()
                    signer = None  # the kept signatures decide, as offline
                else:
                    store.save_signatures(sha, signatures)
            try:
                check_expert(e, signatures, trusted, backbone_hash=backbone)
            except UntrustedExpertError as exc:
                refused[int(e["id"])] = exc
    finally:
        if signer is not None:
            signer.close()
        store.close()
    return refused


def _sync_channel(
    common: Common,
    backbone: str,
    channel: str | None,
    *,
    watch: bool,
    pin: bool,
    limit_rate: int | None,
    budget_given: bool,
    dry_run: bool,
) -> int:
    """``sync --channel NAME [--watch]`` (manager.channels.run_sync)."""
    if channel is None:
        raise click.UsageError("--watch follows a channel: pass --channel NAME too")
    if budget_given or dry_run:
        raise click.UsageError(
            "--budget and --dry-run choose experts by rank; a channel names them: drop them with --channel"
        )
    from manager.channels import ChannelClient, run_sync
    from manager.signing import CHANNEL_RE

    if not CHANNEL_RE.match(channel):
        raise click.BadParameter(
            f"{channel!r} is not a channel name (lowercase letters, digits, '.', '_', '-')", param_hint="--channel"
        )
    cache = _cache(common)
    client = None if _settings_offline(common) else ChannelClient(common.registry, common.token)
    try:
        return run_sync(
            client,
            cache,
            backbone.lower(),
            channel,
            watch=watch,
            pin=pin,
            progress=None if not common.quiet else False,
            rate_limit=limit_rate,
            err=_err,
        )
    finally:
        if client is not None:
            client.close()


@cli.command(
    "ls",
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
    cache = _cache(common)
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
            f"{b.sha256[:12]}… {ids:8s} {format_size(b.size):>9s}  {_ago(b.last_used):10s} "
            f"{flags or '-':6s} {_short(task, 70)}"
        )
    u = cache.usage()
    print(
        f"{u.blob_count} blob(s), {format_size(u.used_bytes)} of {format_size(u.budget_bytes)} "
        f"({format_size(u.pinned_bytes)} pinned, {format_size(u.active_bytes)} in use); cache {cache.root}"
    )
    return EXIT_OK


@cli.command(
    "rm",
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
    cache = _cache(common)
    for ref in refs:
        sha = cache.resolve_ref(ref)
        freed = cache.remove(sha, force=force)
        print(f"removed {sha} ({format_size(freed)})")
    return EXIT_OK


@cli.command(
    "prune",
    help="Evict least recently used experts down to the budget; drop leftovers.",
    epilog=examples(
        "coral-pull prune",
        "coral-pull prune --budget 1GB",
    ),
)
@click.option("--budget", metavar="SIZE", help="prune down to this size instead of the cache budget")
@common_options
def prune_command(common: Common, budget: str | None) -> int:
    cache = _cache(common)
    target = parse_size(budget, name="--budget") if budget is not None else None
    evicted = cache.prune(target)
    for sha in evicted:
        print(f"evicted {sha}")
    u = cache.usage()
    print(f"pruned {len(evicted)} blob(s); cache holds {format_size(u.used_bytes)} of {format_size(u.budget_bytes)}")
    return EXIT_OK


@cli.command(
    "verify",
    help="Hash every cached blob.",
    epilog=examples(
        "coral-pull verify",
        "coral-pull verify --repair",
    ),
)
@click.option("--repair", is_flag=True, help="delete bad blobs, fetch them again when online")
@common_options
def verify_command(common: Common, repair: bool) -> int:
    cache = _cache(common)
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
        client = _client(common)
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
    print(
        f"verified {len(report.ok)} blob(s): {len(report.corrupt)} corrupt, {len(report.missing)} missing"
        + (f", {len(report.repaired)} removed, {refetched} fetched again" if repair else "")
    )
    if bad and not repair:
        _err("run `coral-pull verify --repair` to delete them (the next pull fetches them again)")
        return EXIT_CACHE
    return EXIT_OK


def _pin(common: Common, ref: str, *, pinned: bool) -> int:
    cache = _cache(common)
    sha = cache.resolve_ref(ref)
    if not cache.has(sha):
        raise NotFoundError(
            f"{ref} is known but its file is not cached", fix="Pull it first: coral-pull expert ID --pin."
        )
    (cache.pin if pinned else cache.unpin)(sha)
    print(f"{'pinned' if pinned else 'unpinned'} {sha}")
    return EXIT_OK


@cli.command(
    "pin", help="Pin a cached expert (never evicted).", epilog=examples("coral-pull pin 12", "coral-pull pin 3f9a0c1e")
)
@click.argument("ref", metavar="ID|SHA")
@common_options
def pin_command(common: Common, ref: str) -> int:
    return _pin(common, ref, pinned=True)


@cli.command("unpin", help="Unpin a cached expert.", epilog=examples("coral-pull unpin 12"))
@click.argument("ref", metavar="ID|SHA")
@common_options
def unpin_command(common: Common, ref: str) -> int:
    return _pin(common, ref, pinned=False)


def _usage_error(exc: click.ClickException) -> None:
    """Bad usage in the documented error format (``[usage_error]``), then click's usage line and hint."""
    _err(f"[usage_error] {exc.format_message()}")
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
            interrupted=lambda: _err("interrupted; an unfinished download is kept and resumes on the next pull"),
        )
    except CoralError as exc:
        _err(f"[{exc.code}] {exc}")
        return _exit_code(exc)


if __name__ == "__main__":
    raise SystemExit(main())
