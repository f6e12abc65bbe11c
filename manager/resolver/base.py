"""What every part of :class:`~manager.resolver.RegistryResolver` shares: its settings, its state, the link's health.

After a failure the registry is not asked again for ``retry_after`` seconds, so a robot on a dead
link does not pay connection timeouts at every switch.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from typing import Any

from manager import constants
from manager.cache import ExpertCache, FetchResult
from manager.client import RegistryClient
from manager.errors import ConfigError
from manager.router import InstructionRouter, RouteResult
from manager.signing import TrustedKeys


class ResolverBase:
    """The resolver's options and state (see :class:`~manager.resolver.RegistryResolver` for what they mean)."""

    def __init__(
        self,
        client: RegistryClient | None,
        cache: ExpertCache,
        router: InstructionRouter | None = None,
        *,
        backbone_hash: str | None,
        offline: bool | None = None,
        catalog_ttl: float = 60.0,
        retry_after: float = 30.0,
        router_options: Mapping[str, Any] | None = None,
        pin: bool = False,
        progress: bool | None = False,
        rate_limit: int | None = None,
        mark_active: bool = True,
        channel: str | None = None,
        trusted_keys: TrustedKeys | None = None,
    ) -> None:
        settings = constants.load()
        self.offline = settings.offline if offline is None else offline
        self.client = None if self.offline else client
        self.cache = cache
        self.backbone_hash = backbone_hash.lower() if backbone_hash else None
        self.catalog_ttl = catalog_ttl
        self.retry_after = retry_after
        self.router_options = dict(router_options or {})
        self.router_options.setdefault("cache_dir", cache.root / "embeddings")
        self.pin = pin
        self.progress = progress
        self.rate_limit = rate_limit
        self.mark_active = mark_active
        self._fixed_router = router
        self._router: InstructionRouter | None = router
        self._router_key: tuple[str, ...] | None = None
        self._catalog: list[dict[str, Any]] | None = None
        self._catalog_at = 0.0
        self._catalog_etag: str | None = None
        self._catalog_source = ""
        self._down_until = 0.0
        self.last_fetch: FetchResult | None = None
        self.last_route: RouteResult | None = None
        self.channel = channel
        self.trusted = trusted_keys if trusted_keys is not None else TrustedKeys.from_settings()
        #: Channel mode: normalized task -> the channel's entry (expert and signatures), from the last state read.
        self._entries: dict[str, Mapping[str, Any]] = {}
        self._store: Any = None
        self._channel_client: Any = None
        self._follower: threading.Thread | None = None
        self._stop_following = threading.Event()
        if channel is not None:
            from manager.signing import CHANNEL_RE

            if not CHANNEL_RE.match(channel):
                raise ConfigError(
                    f"{channel!r} is not a channel name",
                    field="channel",
                    fix="Channel names are lowercase letters, digits, '.', '_' or '-' (e.g. stable).",
                )

    @property
    def registry_key(self) -> str:
        return self.client.url if self.client is not None else ""

    # ------------------------------------------------------------------ catalog
    def _online(self) -> bool:
        return self.client is not None and time.monotonic() >= self._down_until

    def _mark_down(self) -> None:
        self._down_until = time.monotonic() + self.retry_after


__all__ = ["ResolverBase"]
