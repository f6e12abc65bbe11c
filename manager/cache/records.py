"""What the cache answers with: a cached blob, the budget's usage, a fetch and a verify run."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class CachedBlob:
    """One blob of the cache with what the index knows about it."""

    sha256: str
    size: int
    path: Path
    last_used: float
    use_count: int
    pinned: bool
    active: bool
    verified_at: float | None
    experts: tuple[dict[str, Any], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "sha256": self.sha256,
            "size": self.size,
            "path": str(self.path),
            "last_used": self.last_used,
            "use_count": self.use_count,
            "pinned": self.pinned,
            "active": self.active,
            "verified_at": self.verified_at,
            "experts": list(self.experts),
        }


@dataclass(frozen=True)
class Usage:
    used_bytes: int
    budget_bytes: int
    blob_count: int
    pinned_bytes: int
    active_bytes: int
    reserved_bytes: int

    @property
    def free_bytes(self) -> int:
        return max(0, self.budget_bytes - self.used_bytes - self.reserved_bytes)


@dataclass
class FetchResult:
    """What ``ExpertCache.fetch`` did: the blob's path and whether bytes moved."""

    path: Path
    sha256: str
    cache_hit: bool
    downloaded_bytes: int = 0
    resumed_from: int = 0
    evicted: list[str] = field(default_factory=list)
    seconds: float = 0.0
    verify_seconds: float = 0.0  # the integrity check's share of ``seconds``


@dataclass(frozen=True)
class VerifyReport:
    ok: list[str]
    corrupt: list[str]
    missing: list[str]
    adopted: list[str]
    repaired: list[str]


__all__ = ["CachedBlob", "FetchResult", "Usage", "VerifyReport"]
