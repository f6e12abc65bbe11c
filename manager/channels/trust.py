"""Whether a trusted key approved an expert, checked before any byte of it is fetched: a channel entry's own
signatures, or an expert's fetched from the registry (kept for offline use)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from manager.errors import RegistryUnavailableError
from manager.signing import TrustedKeys, check_expert

if TYPE_CHECKING:  # pragma: no cover
    from manager.channels.client import ChannelClient
    from manager.channels.store import ChannelStore


def verify_entry(entry: Mapping[str, Any], trusted: TrustedKeys | None, *, backbone_hash: str, channel: str) -> None:
    """Raise :class:`UntrustedExpertError` unless ``trusted`` is unset or a trusted key approved this entry's expert."""
    expert = entry.get("expert")
    if trusted is None or expert is None:
        return
    check_expert(
        expert,
        list(entry.get("signatures") or ()),
        trusted,
        backbone_hash=backbone_hash,
        channel=channel,
        task=str(entry["normalized_instruction"]),
    )


def fetch_signatures(
    expert: Mapping[str, Any], client: ChannelClient | None, store: ChannelStore
) -> tuple[list[dict[str, Any]], bool]:
    """``(signatures, answered)``: the expert's signatures from the registry, kept in ``store`` for offline use;
    without ``client``, or when the registry cannot be reached (``answered`` False), those kept before."""
    sha = str(expert["sha256"]).lower()
    signatures = store.signatures(sha)
    if client is None:
        return signatures, False
    try:
        signatures = client.expert_signatures(int(expert["id"]))
    except RegistryUnavailableError:
        return signatures, False
    store.save_signatures(sha, signatures)
    return signatures, True


__all__ = ["fetch_signatures", "verify_entry"]
