"""The backbone's catalog: online from the registry (conditional, kept as a snapshot), else the cached snapshot;
and the router over its instructions."""

from __future__ import annotations

import time
from typing import Any

from manager.errors import ConfigError, OfflineError, RegistryUnavailableError
from manager.resolver.channel import ChannelFollowing
from manager.router import InstructionRouter
from manager.text import normalize_instruction


class CatalogReading(ChannelFollowing):
    """:meth:`catalog` (registry, snapshot or channel state) and :meth:`router` over it."""

    def catalog(self, *, refresh: bool = False) -> list[dict[str, Any]]:
        """The backbone's experts (yanked ones excluded), as API records."""
        if self.backbone_hash is None:
            raise ConfigError(
                "routing an instruction needs the backbone it runs on",
                field="backbone_hash",
                fix="Pass --backbone H (coral-pull) or backbone_hash=... (RegistryResolver).",
            )
        fresh = self._catalog is not None and time.monotonic() - self._catalog_at < self.catalog_ttl
        if fresh and not refresh:
            assert self._catalog is not None
            return self._catalog
        if self.channel is not None:
            return self._channel_catalog()
        if self._online():
            assert self.client is not None
            try:
                cond = self.client.list_experts_conditional(self._catalog_etag, backbone_hash=self.backbone_hash)
            except RegistryUnavailableError:
                self._mark_down()
            else:
                if not cond.not_modified:
                    self._catalog = list(cond.data)
                    self._catalog_etag = cond.etag
                    self.cache.save_catalog(
                        self.backbone_hash, self._catalog, registry=self.registry_key, etag=cond.etag
                    )
                self._catalog_at = time.monotonic()
                self._catalog_source = "registry"
                assert self._catalog is not None
                return self._catalog
        snap = self.cache.load_catalog(self.backbone_hash, registry=self.registry_key or None)
        if snap is None and self.registry_key:
            snap = self.cache.load_catalog(self.backbone_hash)
        if snap is None:
            why = "offline (CORAL_OFFLINE=1)" if self.client is None else "the registry is unreachable"
            raise OfflineError(
                f"{why} and the cache at {self.cache.root} has no catalog snapshot "
                f"for backbone {self.backbone_hash[:12]}…",
                field="backbone_hash",
            )
        self._catalog = [e for e in snap[0] if not e.get("yanked")]
        self._catalog_at = time.monotonic()
        self._catalog_source = f"cached snapshot from {time.strftime('%Y-%m-%d %H:%M', time.localtime(snap[1]))}"
        return self._catalog

    def router(self) -> InstructionRouter:
        catalog = [e for e in self.catalog() if not e.get("yanked")]
        if self._fixed_router is not None:
            return self._fixed_router
        if self.channel is not None:
            # The channel's tasks are what it routes to (each entry names its task; the expert it points at
            # must be approved for that very task, see _authenticate).
            catalog = [{"id": 0, "task_instruction": e["task_instruction"]} for e in self._entries.values()]
        key = tuple(sorted({normalize_instruction(str(e["task_instruction"])) for e in catalog}))
        if self._router is None or key != self._router_key:
            spelled: dict[str, str] = {}
            for e in sorted(catalog, key=lambda e: int(e["id"])):
                spelled.setdefault(normalize_instruction(str(e["task_instruction"])), str(e["task_instruction"]))
            self._router = InstructionRouter.from_instructions([spelled[k] for k in key], **self.router_options)
            self._router_key = key
        return self._router


__all__ = ["CatalogReading"]
