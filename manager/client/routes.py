"""The registry's JSON routes, one method each: health, stats, backbones, experts, evaluations.

Conditional requests: :meth:`RegistryRoutes.list_experts_conditional` asks with
``If-None-Match``; a 304 moves no body.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from manager.client.transport import PAGE_LIMIT, RegistryTransport, query_params


@dataclass(frozen=True)
class Conditional:
    """A conditional GET's outcome: ``not_modified`` (304, no body) or fresh ``data`` with its ``etag``."""

    not_modified: bool
    data: Any
    etag: str | None


class RegistryRoutes(RegistryTransport):
    """Reads and small writes whose bodies are JSON."""

    # ------------------------------------------------------------------ health / stats
    def health(self) -> dict[str, Any]:
        resp = self._request("GET", self.url + "/healthz")
        return dict(self._json(resp))

    def stats(self) -> dict[str, Any]:
        return dict(self._json(self._request("GET", "/stats")))

    # ------------------------------------------------------------------ backbones
    def list_backbones(self) -> list[dict[str, Any]]:
        return list(self._paginate("/backbones", {}))

    def get_backbone(self, backbone_hash: str) -> dict[str, Any]:
        return dict(self._json(self._request("GET", f"/backbones/{backbone_hash}")))

    def register_backbone(
        self,
        *,
        hash: str,
        name: str,
        architecture: str | None = None,
        param_count: int | None = None,
        size_bytes: int | None = None,
    ) -> tuple[dict[str, Any], bool]:
        """Register a backbone (scope write). Returns its record and True when new (201), False when already
        there (200)."""
        body = {
            "hash": hash,
            "name": name,
            "architecture": architecture,
            "param_count": param_count,
            "size_bytes": size_bytes,
        }
        resp = self._request("POST", "/backbones", json_body={k: v for k, v in body.items() if v is not None})
        return dict(self._json(resp)), resp.status_code == 201

    # ------------------------------------------------------------------ experts
    def list_experts(self, **filters: Any) -> Iterator[dict[str, Any]]:
        """Every expert matching the filters, following cursor pages.

        Filters as the API names them: ``backbone_hash``, ``instruction`` (exact, normalized),
        ``q``, ``tag`` (str or list), ``min_success_rate``, ``include_yanked``, ``latest``,
        ``sha256``, ``sort``.
        """
        return self._paginate("/experts", filters)

    def list_experts_page(self, **filters: Any) -> dict[str, Any]:
        """One page of ``GET /experts`` as the API answers it (``data``, ``count``, ``next``); filters as in
        :meth:`list_experts`."""
        return dict(self._json(self._request("GET", "/experts", params=query_params(filters))))

    def list_experts_conditional(self, etag: str | None = None, **filters: Any) -> Conditional:
        """All pages, but first ask with ``If-None-Match``: a 304 returns ``not_modified`` and no data.

        Works against any registry; one that sends no ``ETag`` on lists just always answers 200.
        """
        query: dict[str, Any] = {k: v for k, v in filters.items() if v is not None}
        query.setdefault("limit", PAGE_LIMIT)
        headers = {"If-None-Match": etag} if etag else None
        resp = self._request("GET", "/experts", params=query_params(query), headers=headers)
        if resp.status_code == 304:
            return Conditional(True, None, etag)
        page = self._json(resp)
        data = list(page.get("data", []))
        if page.get("next"):
            query["cursor"] = page["next"]
            data.extend(self._paginate("/experts", query))
        return Conditional(False, data, resp.headers.get("etag"))

    def get_expert(self, expert_id: int) -> dict[str, Any]:
        return dict(self._json(self._request("GET", f"/experts/{int(expert_id)}")))

    def find(
        self, *, instruction: str, backbone_hash: str | None = None, include_yanked: bool = False
    ) -> list[dict[str, Any]]:
        """Experts for exactly this task (compared normalized by the server), newest version first."""
        return list(
            self.list_experts(
                instruction=instruction,
                backbone_hash=backbone_hash,
                include_yanked=include_yanked or None,
                sort="-version",
            )
        )

    def find_by_sha256(self, sha256: str) -> list[dict[str, Any]]:
        return list(self.list_experts(sha256=sha256, include_yanked=True))

    def yank_expert(self, expert_id: int, *, purge: bool = False) -> dict[str, Any]:
        return dict(
            self._json(
                self._request("DELETE", f"/experts/{int(expert_id)}", params={"purge": "true"} if purge else None)
            )
        )

    # ------------------------------------------------------------------ evaluations
    def post_evaluation(self, expert_id: int, payload: Mapping[str, Any]) -> dict[str, Any]:
        """Record an evaluation. A ``job_id`` is added when absent, so retries never duplicate it."""
        body = dict(payload)
        body.setdefault("job_id", f"coral-{uuid.uuid4().hex}")
        return dict(self._json(self._request("POST", f"/experts/{int(expert_id)}/evaluations", json_body=body)))

    def list_evaluations(self, expert_id: int) -> list[dict[str, Any]]:
        return list(self._paginate(f"/experts/{int(expert_id)}/evaluations", {}))


__all__ = ["Conditional", "RegistryRoutes"]
