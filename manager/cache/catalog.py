"""What the cache knows of experts: their records and each backbone's catalog snapshot.

Kept so the robot routes and resolves with no network (``CORAL_OFFLINE=1``, or the registry
unreachable): records keyed by (registry, id), snapshots by (registry, backbone).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from typing import Any

from manager.cache.index import CacheIndex
from manager.text import normalize_instruction


class ExpertRecords(CacheIndex):
    """The ``experts`` and ``catalogs`` tables of the index."""

    def record_expert(self, expert: Mapping[str, Any], *, registry: str = "") -> None:
        """Remember an expert's record (as the API returns it), keyed by (registry, id)."""
        rec = dict(expert)
        norm = rec.get("normalized_instruction") or normalize_instruction(str(rec.get("task_instruction", "")))
        with self._tx() as db:
            db.execute(
                "INSERT INTO experts (registry, id, sha256, backbone_hash, normalized_instruction, record, updated_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (registry, id) DO UPDATE SET sha256=excluded.sha256, "
                "backbone_hash=excluded.backbone_hash, normalized_instruction=excluded.normalized_instruction, "
                "record=excluded.record, updated_at=excluded.updated_at",
                (
                    registry,
                    int(rec["id"]),
                    str(rec["sha256"]),
                    rec.get("backbone_hash"),
                    norm,
                    json.dumps(rec, default=str),
                    time.time(),
                ),
            )

    def experts(
        self,
        *,
        sha256: str | None = None,
        expert_id: int | None = None,
        backbone_hash: str | None = None,
        registry: str | None = None,
    ) -> list[dict[str, Any]]:
        """Known expert records, filtered; those whose blob is cached carry ``"cached": True``."""
        sql = "SELECT e.record, e.registry, b.sha256 AS have FROM experts e LEFT JOIN blobs b ON b.sha256 = e.sha256"
        params: list[Any] = []
        where = []
        if sha256 is not None:
            where.append("e.sha256 = ?")
            params.append(sha256)
        if expert_id is not None:
            where.append("e.id = ?")
            params.append(int(expert_id))
        if backbone_hash is not None:
            where.append("e.backbone_hash = ?")
            params.append(backbone_hash)
        if registry is not None:
            where.append("e.registry = ?")
            params.append(registry)
        if where:
            sql += " WHERE " + " AND ".join(where)
        out = []
        for row in self._rows(sql + " ORDER BY e.id", params):
            rec = json.loads(row["record"])
            rec["cached"] = row["have"] is not None
            rec["registry"] = row["registry"]
            out.append(rec)
        return out

    def save_catalog(
        self, backbone_hash: str, experts: Sequence[Mapping[str, Any]], *, registry: str = "", etag: str | None = None
    ) -> None:
        """The catalog snapshot of a backbone, so routing works with no network."""
        with self._tx() as db:
            db.execute(
                "INSERT INTO catalogs (registry, backbone_hash, fetched_at, etag, experts) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT (registry, backbone_hash) DO UPDATE SET fetched_at=excluded.fetched_at, "
                "etag=excluded.etag, experts=excluded.experts",
                (registry, backbone_hash, time.time(), etag, json.dumps(list(experts), default=str)),
            )

    def load_catalog(
        self, backbone_hash: str, *, registry: str | None = None
    ) -> tuple[list[dict[str, Any]], float, str | None] | None:
        """``(experts, fetched_at, etag)`` of the newest snapshot (any registry unless named), or None."""
        sql = "SELECT experts, fetched_at, etag FROM catalogs WHERE backbone_hash = ?"
        params: list[Any] = [backbone_hash]
        if registry is not None:
            sql += " AND registry = ?"
            params.append(registry)
        rows = self._rows(sql + " ORDER BY fetched_at DESC LIMIT 1", params)
        if not rows:
            return None
        return json.loads(rows[0]["experts"]), float(rows[0]["fetched_at"]), rows[0]["etag"]


__all__ = ["ExpertRecords"]
