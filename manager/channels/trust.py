"""Whether a trusted key approved a channel entry's expert, checked before any byte of it is fetched."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from manager.signing import TrustedKeys, check_expert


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


__all__ = ["verify_entry"]
