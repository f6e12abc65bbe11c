"""Following a channel: long polls in a loop, each move applied as it lands, backoff while the registry is away."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from manager.channels.client import ChannelClient
from manager.channels.store import ChannelStore
from manager.channels.sync import SyncReport, sync_channel
from manager.errors import CoralError, OfflineError, RegistryUnavailableError
from manager.signing import TrustedKeys

if TYPE_CHECKING:  # pragma: no cover
    from manager.cache import ExpertCache

#: Seconds a watching robot asks the registry to hold each long poll (below common proxies' 60 s timeouts).
WATCH_WAIT_SECONDS = 25.0


def watch_channel(
    client: ChannelClient,
    cache: ExpertCache,
    store: ChannelStore,
    backbone_hash: str,
    channel: str,
    *,
    trusted: TrustedKeys | None,
    on_report: Callable[[SyncReport], None],
    stop: threading.Event | None = None,
    wait: float = WATCH_WAIT_SECONDS,
    pin: bool = False,
    on_error: Callable[[CoralError], None] | None = None,
    max_backoff: float = 10.0,
) -> None:
    """Long-poll the channel until ``stop`` is set, calling ``on_report`` after the first sync and after each move."""
    stop = stop or threading.Event()
    etag: str | None = None
    backoff = 0.5
    first = True
    while not stop.is_set():
        try:
            report, etag = sync_channel(
                client,
                cache,
                store,
                backbone_hash,
                channel,
                trusted=trusted,
                pin=pin,
                wait=0 if first else wait,
                etag=etag,
                apply_unchanged=first,
            )
        except (RegistryUnavailableError, OfflineError) as exc:
            if on_error is not None:
                on_error(exc)
            stop.wait(backoff)
            backoff = min(max_backoff, backoff * 2)
            continue
        if report.source != "registry":  # the registry could not be reached: back off, keep the last state
            if first:
                on_report(report)
            stop.wait(backoff)
            backoff = min(max_backoff, backoff * 2)
            first = False
            continue
        backoff = 0.5
        if first or report.changed:
            on_report(report)
        first = False


__all__ = ["WATCH_WAIT_SECONDS", "watch_channel"]
