"""Fetching a chosen expert (trust check, download, active mark), and the lookups by id or sha256 that skip routing."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

from manager.cache import FetchResult
from manager.errors import BackboneMismatchError, NotFoundError, OfflineError, RegistryUnavailableError
from manager.resolver.catalog import CatalogReading
from manager.types import Resolution


class DirectLookups(CatalogReading):
    """:meth:`_fetch` an expert record, and resolve an expert id or a sha256 without routing."""

    def _fetch(self, expert: Mapping[str, Any], timings: dict[str, float], *, task: str | None = None) -> FetchResult:
        t0 = time.perf_counter()
        self._authenticate(expert, task)
        timings["authenticate"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        client = self.client if self._online() else None
        try:
            fetched = self.cache.fetch(
                expert,
                client,
                pin=self.pin,
                progress=self.progress,
                rate_limit=self.rate_limit,
                registry=self.registry_key,
            )
        except RegistryUnavailableError:
            self._mark_down()
            raise
        # fetch() checks the blob (size always; sha256 when written or in doubt): its share.
        timings["verify"] = fetched.verify_seconds
        timings["fetch"] = time.perf_counter() - t0 - fetched.verify_seconds
        if self.mark_active:
            self.cache.mark_active(fetched.sha256)
        self.last_fetch = fetched
        return fetched

    def _check_backbone(self, expert: Mapping[str, Any]) -> None:
        have = str(expert.get("backbone_hash") or "").lower()
        if self.backbone_hash and have and have != self.backbone_hash:
            raise BackboneMismatchError(
                f"expert {expert.get('id')} was trained on backbone {have[:12]}…, not {self.backbone_hash[:12]}…",
                field="backbone_hash",
            )

    def _direct_id(self, expert_id: int, timings: dict[str, float], t_start: float) -> Resolution:
        record: dict[str, Any] | None = None
        if self._online():
            assert self.client is not None
            try:
                record = self.client.get_expert(expert_id)
            except RegistryUnavailableError:
                self._mark_down()
        if record is None:
            known = self.cache.experts(expert_id=expert_id, registry=self.registry_key or None) or self.cache.experts(
                expert_id=expert_id
            )
            if not known:
                raise OfflineError(
                    f"expert {expert_id} is not in the cache at {self.cache.root} and the registry is not reachable"
                )
            record = known[0]
        self._check_backbone(record)
        fetched = self._fetch(record, timings)
        timings["total"] = time.perf_counter() - t_start
        return Resolution(
            fetched.path,
            "id",
            str(record.get("task_instruction")),
            None,
            expert_id=int(record["id"]),
            sha256=fetched.sha256,
            reason=f"expert id {expert_id}" + ("" if not record.get("yanked") else " (yanked)"),
            timings=timings,
        )

    def _direct_sha(self, sha: str, timings: dict[str, float], t_start: float) -> Resolution:
        t0 = time.perf_counter()
        path = self.cache.path_for(sha)
        known = self.cache.experts(sha256=sha)
        if path is not None:
            if self.trusted is not None:
                if not known:
                    from manager.errors import UntrustedExpertError

                    raise UntrustedExpertError(
                        f"sha256 {sha[:12]}… is cached but nothing says which task it is for, "
                        "so no approval can be checked",
                        field="sha256",
                    )
                self._authenticate(known[0])
            timings["verify"] = time.perf_counter() - t0
            timings["fetch"] = 0.0
            if known:
                self._check_backbone(known[0])
            if self.mark_active:
                self.cache.mark_active(sha)
            timings["total"] = time.perf_counter() - t_start
            return Resolution(
                path,
                "sha256",
                known[0].get("task_instruction") if known else None,
                None,
                expert_id=int(known[0]["id"]) if known else None,
                sha256=sha,
                reason="sha256, from the cache",
                timings=timings,
            )
        record: dict[str, Any] | None = None
        if self._online():
            assert self.client is not None
            try:
                found = self.client.find_by_sha256(sha)
            except RegistryUnavailableError:
                self._mark_down()
                found = []
            record = found[0] if found else None
            if record is None and self._online():
                raise NotFoundError(f"the registry has no expert with sha256 {sha}", field="sha256")
        if record is None:
            raise OfflineError(
                f"sha256 {sha[:12]}… is not in the cache at {self.cache.root} and the registry is not reachable"
            )
        self._check_backbone(record)
        fetched = self._fetch(record, timings)
        timings["total"] = time.perf_counter() - t_start
        return Resolution(
            fetched.path,
            "sha256",
            str(record.get("task_instruction")),
            None,
            expert_id=int(record["id"]),
            sha256=sha,
            reason="sha256",
            timings=timings,
        )


__all__ = ["DirectLookups"]
