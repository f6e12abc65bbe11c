"""``coral-pull expert``: route an instruction (or an id, a sha256) to an expert and fetch it."""

from __future__ import annotations

from typing import Any

import click

from manager.cli.exits import EXIT_NO_MATCH, EXIT_OK, err
from manager.cli.options import Common, SizeType, common_options, open_cache, open_client
from manager.cli_support import Command, examples
from manager.constants import format_size


@click.command(
    "expert",
    cls=Command,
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

    cache = open_cache(common)
    client = open_client(common)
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
        err(f"no expert for {query!r}{score}: {res.reason}")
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


__all__ = ["expert_command"]
