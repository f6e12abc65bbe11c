"""``coral-pull sync --channel NAME [--watch]``: what each task's channel points at, checked, then fetched."""

from __future__ import annotations

import click

from manager.cli.exits import err
from manager.cli.options import Common, open_cache, settings_offline


def sync_channel(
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
    cache = open_cache(common)
    client = None if settings_offline(common) else ChannelClient(common.registry, common.token)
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
            err=err,
        )
    finally:
        if client is not None:
            client.close()


__all__ = ["sync_channel"]
