"""RegistryResolver: instruction (or expert id, or sha256) -> a verified local expert file.

The glue between ``ExpertManager.activate("instruction")`` (:class:`manager.types.Resolver`)
and the robot's registry client, cache and router, in the paper's order:

1. **Catalog** of the backbone: from the registry (kept ``catalog_ttl`` seconds in
   memory and saved as a snapshot in the cache), or the cached snapshot when offline
   (``CORAL_OFFLINE=1``, no client) or when the registry cannot be reached; after a
   failure the registry is not asked again for ``retry_after`` seconds, so a robot on a
   dead link does not pay connection timeouts at every switch.
2. **Route** the instruction (:class:`manager.router.InstructionRouter`, rebuilt only when
   the catalog's set of instructions changes; catalog embeddings come from the cache).
3. **Pick** the expert of the matched task: skip yanked ones, best latest evaluation
   success rate, then the newest (:func:`manager.cache.expert_rank_key`, the rule
   ``coral-pull sync`` uses). Offline, the best one *in the cache* is used.
4. **Fetch** it if missing (resumable, sha256-verified download into the cache), check
   the cached blob (size, and sha256 when in doubt), and mark it active for this process
   so the cache never evicts the merged expert.

A query that is an expert id (digits) or a sha256 (64 hex) skips routing.
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping
from typing import Any

from manager import constants
from manager.cache import ExpertCache, FetchResult, expert_rank_key
from manager.client import RegistryClient
from manager.errors import (
    BackboneMismatchError,
    ConfigError,
    NotFoundError,
    OfflineError,
    RegistryUnavailableError,
)
from manager.router import InstructionRouter, RouteResult
from manager.text import normalize_instruction
from manager.types import Resolution

_SHA_RE = re.compile(r"^[0-9a-fA-F]{64}$")
_ID_RE = re.compile(r"^\s*#?(\d{1,10})\s*$")


class RegistryResolver:
    """``RegistryResolver(client, cache, router=None, *, backbone_hash)``; ``resolve(text) -> Resolution``.

    ``client=None`` (or ``offline=True``, or ``CORAL_OFFLINE=1``) never touches the
    network. ``router`` may be a ready router over the catalog's instructions; by default
    one is built (``router_options`` are passed to it). ``pin`` pins what it fetches.
    """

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

    @property
    def registry_key(self) -> str:
        return self.client.url if self.client is not None else ""

    # ------------------------------------------------------------------ catalog
    def _online(self) -> bool:
        return self.client is not None and time.monotonic() >= self._down_until

    def _mark_down(self) -> None:
        self._down_until = time.monotonic() + self.retry_after

    def catalog(self, *, refresh: bool = False) -> list[dict[str, Any]]:
        """The backbone's experts (yanked ones excluded), as API records."""
        if self.backbone_hash is None:
            raise ConfigError("routing an instruction needs the backbone it runs on", field="backbone_hash",
                              fix="Pass --backbone H (coral-pull) or backbone_hash=... (RegistryResolver).")
        fresh = self._catalog is not None and time.monotonic() - self._catalog_at < self.catalog_ttl
        if fresh and not refresh:
            assert self._catalog is not None
            return self._catalog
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
                    self.cache.save_catalog(self.backbone_hash, self._catalog, registry=self.registry_key, etag=cond.etag)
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
                f"{why} and the cache at {self.cache.root} has no catalog snapshot for backbone {self.backbone_hash[:12]}…",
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
        key = tuple(sorted({normalize_instruction(str(e["task_instruction"])) for e in catalog}))
        if self._router is None or key != self._router_key:
            spelled: dict[str, str] = {}
            for e in sorted(catalog, key=lambda e: int(e["id"])):
                spelled.setdefault(normalize_instruction(str(e["task_instruction"])), str(e["task_instruction"]))
            self._router = InstructionRouter.from_instructions([spelled[k] for k in key], **self.router_options)
            self._router_key = key
        return self._router

    # ------------------------------------------------------------------ resolve
    def resolve(self, instruction: str) -> Resolution:
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        text = instruction.strip()
        if _SHA_RE.match(text):
            return self._direct_sha(text.lower(), timings, t_start)
        m = _ID_RE.match(text)
        if m:
            return self._direct_id(int(m.group(1)), timings, t_start)

        t0 = time.perf_counter()
        catalog = self.catalog()
        timings["catalog"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        router = self.router()
        route = router.route(text)
        timings["route"] = time.perf_counter() - t0
        self.last_route = route
        if route.instruction is None:
            timings["total"] = time.perf_counter() - t_start
            return Resolution(None, "none", None, route.score, route.runner_up, route.runner_up_score,
                              reason=f"{route.reason}" + (f" (closest: {route.candidate!r})" if route.candidate and route.candidate not in route.reason else ""),
                              timings=timings)
        task = normalize_instruction(route.instruction)
        candidates = sorted((e for e in catalog if normalize_instruction(str(e["task_instruction"])) == task and not e.get("yanked")),
                            key=expert_rank_key, reverse=True)
        if not candidates:  # a custom router routed to an instruction the catalog lacks
            timings["total"] = time.perf_counter() - t_start
            return Resolution(None, "none", route.instruction, route.score, route.runner_up, route.runner_up_score,
                              reason=f"no live expert for {route.instruction!r} on backbone {self.backbone_hash}", timings=timings)
        chosen = candidates[0]
        note = ""
        if not self._online():
            cached = [e for e in candidates if self.cache.has(str(e["sha256"]))]
            if cached and cached[0] is not chosen:
                note = f"; offline: using cached v{cached[0].get('version')} instead of the best v{chosen.get('version')}"
                chosen = cached[0]
        fetched = self._fetch(chosen, timings)
        timings["total"] = time.perf_counter() - t_start
        src = "cache" if fetched.cache_hit else f"downloaded {fetched.downloaded_bytes} bytes"
        return Resolution(
            fetched.path, route.method, route.instruction, route.score, route.runner_up, route.runner_up_score,
            expert_id=int(chosen["id"]), sha256=fetched.sha256,
            reason=f"{route.reason}; expert {chosen['id']} v{chosen.get('version')} "
                   f"(success rate {_rate(chosen)}; {src}; catalog: {self._catalog_source}){note}",
            timings=timings,
        )

    def _fetch(self, expert: Mapping[str, Any], timings: dict[str, float]) -> FetchResult:
        t0 = time.perf_counter()
        client = self.client if self._online() else None
        try:
            fetched = self.cache.fetch(expert, client, pin=self.pin, progress=self.progress, rate_limit=self.rate_limit,
                                       registry=self.registry_key)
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
            known = self.cache.experts(expert_id=expert_id, registry=self.registry_key or None) or self.cache.experts(expert_id=expert_id)
            if not known:
                raise OfflineError(f"expert {expert_id} is not in the cache at {self.cache.root} and the registry is not reachable")
            record = known[0]
        self._check_backbone(record)
        fetched = self._fetch(record, timings)
        timings["total"] = time.perf_counter() - t_start
        return Resolution(fetched.path, "id", str(record.get("task_instruction")), None, expert_id=int(record["id"]),
                          sha256=fetched.sha256, reason=f"expert id {expert_id}" + ("" if not record.get("yanked") else " (yanked)"),
                          timings=timings)

    def _direct_sha(self, sha: str, timings: dict[str, float], t_start: float) -> Resolution:
        t0 = time.perf_counter()
        path = self.cache.path_for(sha)
        known = self.cache.experts(sha256=sha)
        if path is not None:
            timings["verify"] = time.perf_counter() - t0
            timings["fetch"] = 0.0
            if known:
                self._check_backbone(known[0])
            if self.mark_active:
                self.cache.mark_active(sha)
            timings["total"] = time.perf_counter() - t_start
            return Resolution(path, "sha256", known[0].get("task_instruction") if known else None, None,
                              expert_id=int(known[0]["id"]) if known else None, sha256=sha, reason="sha256, from the cache",
                              timings=timings)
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
            raise OfflineError(f"sha256 {sha[:12]}… is not in the cache at {self.cache.root} and the registry is not reachable")
        self._check_backbone(record)
        fetched = self._fetch(record, timings)
        timings["total"] = time.perf_counter() - t_start
        return Resolution(fetched.path, "sha256", str(record.get("task_instruction")), None, expert_id=int(record["id"]),
                          sha256=sha, reason="sha256", timings=timings)


def _rate(e: Mapping[str, Any]) -> str:
    r = e.get("success_rate")
    return "not evaluated" if r is None else f"{float(r):.2f}"
