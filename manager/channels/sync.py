"""One pass over a channel: its state (the registry's, else the one kept), each task's expert checked, then fetched."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from manager.channels.client import ChannelClient
from manager.channels.store import ChannelStore
from manager.channels.trust import verify_entry
from manager.client import RegistryClient
from manager.errors import CoralError, IntegrityError, OfflineError, RegistryUnavailableError, UntrustedExpertError
from manager.signing import TrustedKeys

if TYPE_CHECKING:  # pragma: no cover
    from manager.cache import ExpertCache


@dataclass
class EntryOutcome:
    task: str
    expert: dict[str, Any] | None
    status: str  # "cached", "pulled", "refused", "missing", "empty"
    detail: str = ""
    error: CoralError | None = None
    downloaded_bytes: int = 0


@dataclass
class SyncReport:
    backbone_hash: str
    channel: str
    source: str  # "registry" or "cached state of <time>"
    changed: bool
    outcomes: list[EntryOutcome] = field(default_factory=list)
    downloaded_bytes: int = 0

    @property
    def refused(self) -> list[EntryOutcome]:
        return [o for o in self.outcomes if o.status == "refused"]

    @property
    def missing(self) -> list[EntryOutcome]:
        return [o for o in self.outcomes if o.status == "missing"]


def fetch_state(
    client: ChannelClient | None,
    store: ChannelStore,
    backbone_hash: str,
    channel: str,
    *,
    wait: float = 0,
    etag: str | None = None,
) -> tuple[dict[str, Any], str | None, str, bool]:
    """``(state, etag, source, changed)``: from the registry (conditional on the stored ETag), else the stored state."""
    registry = client.url if client is not None else None
    stored = store.load_state(backbone_hash, channel, registry=registry)
    if client is not None:
        known = etag if etag is not None else (stored[1] if stored else None)
        try:
            cond = client.channel_state(backbone_hash, channel, etag=known, wait=wait if known else 0)
        except RegistryUnavailableError:
            pass
        else:
            if not cond.not_modified:
                store.save_state(cond.data, etag=cond.etag, registry=client.url)
                return dict(cond.data), cond.etag, "registry", True
            if stored is not None:
                return stored[0], stored[1], "registry", False
            # A 304 without a stored state (another registry's ETag): ask again for the body.
            cond = client.channel_state(backbone_hash, channel)
            store.save_state(cond.data, etag=cond.etag, registry=client.url)
            return dict(cond.data), cond.etag, "registry", True
    if stored is None:
        stored = store.load_state(backbone_hash, channel)
    if stored is None:
        why = "offline" if client is None else "the registry is unreachable"
        raise OfflineError(
            f"{why} and no state of channel {channel!r} for backbone {backbone_hash[:12]}… was synced before",
            field="channel",
            fix="Run `coral-pull sync --backbone H --channel NAME` once while online.",
        )
    when = time.strftime("%Y-%m-%d %H:%M", time.localtime(stored[2]))
    return stored[0], stored[1], f"cached state of {when}", False


def apply_state(
    state: Mapping[str, Any],
    cache: ExpertCache,
    client: RegistryClient | None,
    *,
    trusted: TrustedKeys | None,
    pin: bool = False,
    progress: bool | None = False,
    rate_limit: int | None = None,
) -> list[EntryOutcome]:
    """Check and fetch every task's expert of ``state``: signatures first, bytes after (module docstring)."""
    backbone, channel = str(state["backbone_hash"]), str(state["channel"])
    outcomes: list[EntryOutcome] = []
    for entry in sorted(state.get("entries") or (), key=lambda e: str(e["normalized_instruction"])):
        task = str(entry["task_instruction"])
        expert = entry.get("expert")
        if expert is None:
            outcomes.append(EntryOutcome(task, None, "empty", "the expert was purged: the base model runs"))
            continue
        try:
            verify_entry(entry, trusted, backbone_hash=backbone, channel=channel)
            fetched = cache.fetch(
                expert,
                client,
                pin=pin,
                progress=progress,
                rate_limit=rate_limit,
                registry=client.url if client is not None else "",
            )
        except (UntrustedExpertError, IntegrityError) as exc:
            outcomes.append(EntryOutcome(task, dict(expert), "refused", exc.message, exc))
            continue
        except OfflineError as exc:
            outcomes.append(EntryOutcome(task, dict(expert), "missing", exc.message, exc))
            continue
        outcomes.append(
            EntryOutcome(
                task,
                dict(expert),
                "cached" if fetched.cache_hit else "pulled",
                downloaded_bytes=fetched.downloaded_bytes,
            )
        )
    return outcomes


def sync_channel(
    client: ChannelClient | None,
    cache: ExpertCache,
    store: ChannelStore,
    backbone_hash: str,
    channel: str,
    *,
    trusted: TrustedKeys | None,
    pin: bool = False,
    progress: bool | None = False,
    rate_limit: int | None = None,
    wait: float = 0,
    etag: str | None = None,
    apply_unchanged: bool = True,
) -> tuple[SyncReport, str | None]:
    """Fetch the channel's state (a long poll with ``wait``), then check and fetch its experts; returns the new ETag.

    ``apply_unchanged=False`` skips the second step when the state did not change (a watch's idle polls).
    """
    state, new_etag, source, changed = fetch_state(client, store, backbone_hash, channel, wait=wait, etag=etag)
    report = SyncReport(backbone_hash, channel, source, changed)
    if changed or apply_unchanged:
        online = client if source == "registry" else None
        report.outcomes = apply_state(
            state, cache, online, trusted=trusted, pin=pin, progress=progress, rate_limit=rate_limit
        )
        report.downloaded_bytes = sum(o.downloaded_bytes for o in report.outcomes)
    return report, new_etag


__all__ = ["EntryOutcome", "SyncReport", "apply_state", "fetch_state", "sync_channel"]
