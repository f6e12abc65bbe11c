"""Following a channel (its state as the catalog, a background long poll) and the trust check before a fetch."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from manager.errors import ConfigError
from manager.resolver.base import ResolverBase
from manager.signing import check_expert
from manager.text import normalize_instruction


class ChannelFollowing(ResolverBase):
    """The channel's state as the catalog, :meth:`follow` in the background, and :meth:`_authenticate`."""

    def _channels(self) -> tuple[Any, Any]:
        """(ChannelClient or None, ChannelStore), made on first use."""
        from manager.channels import ChannelClient, ChannelStore

        if self._store is None:
            self._store = ChannelStore(self.cache.root)
        if self._channel_client is None and self.client is not None:
            self._channel_client = ChannelClient.alongside(self.client)
        return (self._channel_client if self._online() else None), self._store

    def _channel_catalog(self) -> list[dict[str, Any]]:
        from manager.channels import fetch_state

        assert self.channel is not None and self.backbone_hash is not None
        client, store = self._channels()
        state, _etag, source, _changed = fetch_state(client, store, self.backbone_hash, self.channel)
        if client is not None and source != "registry":
            self._mark_down()
        self._entries = {str(e["normalized_instruction"]): e for e in state.get("entries") or () if e.get("expert")}
        self._catalog = [dict(e["expert"]) for e in self._entries.values()]
        self._catalog_at = time.monotonic()
        self._catalog_source = f"channel {self.channel!r}: " + ("the registry" if source == "registry" else source)
        return self._catalog

    def follow(self, on_change: Callable[[Any], None] | None = None, *, wait: float | None = None) -> threading.Thread:
        """Long-poll the channel in a background thread: each move is fetched (checked, then downloaded) at once
        and the next :meth:`resolve` uses it; ``on_change(report)`` is called after each (then re-``activate``).
        ``wait``: seconds each poll is held (default ``manager.channels.WATCH_WAIT_SECONDS``); the thread stops
        within that long of :meth:`stop_following`."""
        from manager.channels import WATCH_WAIT_SECONDS, ChannelClient, ChannelStore, watch_channel

        if self.channel is None or self.backbone_hash is None or self.client is None:
            raise ConfigError(
                "following needs a channel, a backbone and a registry client",
                field="channel",
                fix="RegistryResolver(client, cache, backbone_hash=H, channel='stable').follow()",
            )
        if self._follower is not None and self._follower.is_alive():
            return self._follower
        client = ChannelClient.alongside(self.client)
        store = ChannelStore(self.cache.root)

        def changed(report: Any) -> None:
            self._catalog_at = 0.0  # the next resolve reads the state the watch just saved
            if on_change is not None:
                on_change(report)

        def run() -> None:
            try:
                watch_channel(
                    client,
                    self.cache,
                    store,
                    self.backbone_hash or "",
                    self.channel or "",
                    trusted=self.trusted,
                    on_report=changed,
                    stop=self._stop_following,
                    pin=self.pin,
                    wait=WATCH_WAIT_SECONDS if wait is None else wait,
                )
            finally:
                client.close()
                store.close()

        self._stop_following.clear()
        self._follower = threading.Thread(target=run, name=f"coral-follow-{self.channel}", daemon=True)
        self._follower.start()
        return self._follower

    def stop_following(self, timeout: float | None = 60.0) -> None:
        """Stop the background watch; waits up to ``timeout`` for the poll in flight to end (a daemon thread)."""
        self._stop_following.set()
        if self._follower is not None:
            self._follower.join(timeout=timeout)
            self._follower = None

    def _authenticate(self, expert: Mapping[str, Any], task: str | None = None) -> None:
        """With trusted keys: the expert's approval for ``task`` (default: its own), checked before a byte of it
        is fetched (module docstring)."""
        if self.trusted is None:
            return
        task = task or normalize_instruction(str(expert.get("task_instruction", "")))
        entry = self._entries.get(task) if self.channel is not None else None
        if entry is not None and int(entry["expert"]["id"]) == int(expert["id"]):
            check_expert(
                expert,
                list(entry.get("signatures") or ()),
                self.trusted,
                backbone_hash=self.backbone_hash,
                channel=self.channel,
                task=task,
            )
            return
        from manager.channels import fetch_signatures

        client, store = self._channels()
        signatures, answered = fetch_signatures(expert, client, store)
        if client is not None and not answered:
            self._mark_down()
        check_expert(
            expert, signatures, self.trusted, backbone_hash=self.backbone_hash, channel=self.channel, task=task
        )


__all__ = ["ChannelFollowing"]
