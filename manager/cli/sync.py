"""``coral-pull sync``: fill a budget with the best expert per task (``--channel``: see :mod:`manager.cli.channel`)."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import click

from manager.cli.channel import sync_channel
from manager.cli.columns import rate, short
from manager.cli.exits import EXIT_CACHE, EXIT_OFFLINE, EXIT_OK, err
from manager.cli.options import Common, SizeType, common_options, open_cache, open_client
from manager.cli_support import Command, examples
from manager.constants import format_size, parse_size
from manager.errors import ConfigError, CoralError, OfflineError, RegistryUnavailableError


@click.command(
    "sync",
    cls=Command,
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
        return sync_channel(
            common,
            backbone,
            channel,
            watch=watch,
            pin=pin,
            limit_rate=limit_rate,
            budget_given=budget_size is not None,
            dry_run=dry_run,
        )
    cache = open_cache(common)
    budget = _sync_budget(cache, budget_size)
    client, experts, source = _sync_catalog(cache, open_client(common), backbone)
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
            f"{e['id']:>6}  v{e.get('version', '?'):<3} {rate(e)}  {format_size(int(e['size_bytes'])):>9}  "
            f"{short(str(e['task_instruction']), 60)}"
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
        err(f"[{exc.code}] {exc.message}")
    if refused:
        return EXIT_CACHE
    if missing:
        err(f"{missing} selected expert(s) are not in the cache and the registry is not reachable")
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
    from manager.channels import ChannelClient, ChannelStore, fetch_signatures
    from manager.errors import UntrustedExpertError

    store = ChannelStore(cache.root)
    signer = ChannelClient.alongside(client) if client is not None else None
    refused: dict[int, CoralError] = {}
    try:
        for e in chosen:
            signatures, answered = fetch_signatures(e, signer, store)
            if signer is not None and not answered:
                signer.close()
                signer = None  # the kept signatures decide, as offline
            try:
                check_expert(e, signatures, trusted, backbone_hash=backbone)
            except UntrustedExpertError as exc:
                refused[int(e["id"])] = exc
    finally:
        if signer is not None:
            signer.close()
        store.close()
    return refused


__all__ = ["sync_command"]
