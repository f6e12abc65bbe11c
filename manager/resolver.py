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
   success rate, then the newest (:func:`manager.selection.expert_rank_key`, the rule
   ``coral-pull sync`` uses). Offline, the best one *in the cache* is used.
4. **Fetch** it if missing (resumable, sha256-verified download into the cache), check
   the cached blob (size, and sha256 when in doubt), and mark it active for this process
   so the cache never evicts the merged expert.

A query that is an expert id (digits) or a sha256 (64 hex) skips routing.

**Following a channel** (``channel="stable"``): the catalog is the channel's state (one expert per
task, ``manager.channels``), refreshed like the catalog (a conditional GET, or at once while
:meth:`RegistryResolver.follow` long-polls it in the background) and saved for offline use; step 3
is then "the expert the channel points at", never a ranking.

**Trusted keys** (``CORAL_TRUSTED_KEYS``, or ``trusted_keys=``): before step 4 touches the network or
the cache, the expert must carry a valid signature by one of them over its sha256, the backbone,
its task (and, following a channel, that channel): :func:`manager.signing.check_expert`. The
signatures come with the channel state, or from ``GET /experts/{id}/signatures`` (saved for offline
use). Otherwise :class:`~manager.errors.UntrustedExpertError`, raised before any byte is fetched or
any tensor is touched; ``ExpertManager.activate`` then leaves the base model running.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from manager import constants
from manager.cache import ExpertCache, FetchResult
from manager.client import RegistryClient
from manager.errors import (
    BackboneMismatchError,
    ConfigError,
    NotFoundError,
    OfflineError,
    RegistryUnavailableError,
)
from manager.router import InstructionRouter, RouteResult
from manager.selection import expert_rank_key
from manager.signing import TrustedKeys, check_expert
from manager.text import normalize_instruction
from manager.types import Resolution

_SHA_RE = re.compile(r"^[0-9a-fA-F]{64}$")
_ID_RE = re.compile(r"^\s*#?(\d{1,10})\s*$")


class RegistryResolver:
    """``RegistryResolver(client, cache, router=None, *, backbone_hash)``; ``resolve(text) -> Resolution``.

    ``client=None`` (or ``offline=True``, or ``CORAL_OFFLINE=1``) never touches the
    network. ``router`` may be a ready router over the catalog's instructions; by default
    one is built (``router_options`` are passed to it). ``pin`` pins what it fetches.
    ``channel`` follows that channel instead of ranking experts; ``trusted_keys`` (default: the
    keys ``CORAL_TRUSTED_KEYS`` names, or none required when it is unset) must have signed every
    expert it hands out (see the module docstring).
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

    # ------------------------------------------------------------------ channels and signatures
    def _channels(self) -> tuple[Any, Any]:
        """(ChannelClient or None, ChannelStore), made on first use."""
        from manager.channels import ChannelClient, ChannelStore

        if self._store is None:
            self._store = ChannelStore(self.cache.root)
        if self._channel_client is None and self.client is not None:
            self._channel_client = ChannelClient.alongside(self.client)
        return (self._channel_client if self._online() else None), self._store

    def _channel_catalog(self) -> list[dict[str, Any]]:
        from manager.channels import fetch_state

        assert self.channel is not None and self.backbone_hash is not None
        client, store = self._channels()
        state, _etag, source, _changed = fetch_state(client, store, self.backbone_hash, self.channel)
        if client is not None and source != "registry":
            self._mark_down()
        self._entries = {str(e["normalized_instruction"]): e for e in state.get("entries") or () if e.get("expert")}
        self._catalog = [dict(e["expert"]) for e in self._entries.values()]
        self._catalog_at = time.monotonic()
        self._catalog_source = f"channel {self.channel!r}: " + ("the registry" if source == "registry" else source)
        return self._catalog

    def follow(self, on_change: Callable[[Any], None] | None = None, *, wait: float | None = None) -> threading.Thread:
        """Long-poll the channel in a background thread: each move is fetched (checked, then downloaded) at once
        and the next :meth:`resolve` uses it; ``on_change(report)`` is called after each (then re-``activate``).
        ``wait``: seconds each poll is held (default ``manager.channels.WATCH_WAIT_SECONDS``); the thread stops
        within that long of :meth:`stop_following`."""
        from manager.channels import WATCH_WAIT_SECONDS, ChannelClient, ChannelStore, watch_channel

        if self.channel is None or self.backbone_hash is None or self.client is None:
            raise ConfigError(
                "following needs a channel, a backbone and a registry client",
                field="channel",
                fix="RegistryResolver(client, cache, backbone_hash=H, channel='stable').follow()",
            )
        if self._follower is not None and self._follower.is_alive():
            return self._follower
        client = ChannelClient.alongside(self.client)
        store = ChannelStore(self.cache.root)

        def changed(report: Any) -> None:
            self._catalog_at = 0.0  # the next resolve reads the state the watch just saved
            if on_change is not None:
                on_change(report)

        def run() -> None:
            try:
                watch_channel(
                    client,
                    self.cache,
                    store,
                    self.backbone_hash or "",
                    self.channel or "",
                    trusted=self.trusted,
                    on_report=changed,
                    stop=self._stop_following,
                    pin=self.pin,
                    wait=WATCH_WAIT_SECONDS if wait is None else wait,
                )
            finally:
                client.close()
                store.close()

        self._stop_following.clear()
        self._follower = threading.Thread(target=run, name=f"coral-follow-{self.channel}", daemon=True)
        self._follower.start()
        return self._follower

    def stop_following(self, timeout: float | None = 60.0) -> None:
        """Stop the background watch; waits up to ``timeout`` for the poll in flight to end (a daemon thread)."""
        self._stop_following.set()
        if self._follower is not None:
            self._follower.join(timeout=timeout)
            self._follower = None

    def _authenticate(self, expert: Mapping[str, Any], task: str | None = None) -> None:
        """With trusted keys: the expert's approval for ``task`` (default: its own), checked before a byte of it
        is fetched (module docstring)."""
        if self.trusted is None:
            return
        task = task or normalize_instruction(str(expert.get("task_instruction", "")))
        entry = self._entries.get(task) if self.channel is not None else None
        if entry is not None and int(entry["expert"]["id"]) == int(expert["id"]):
            check_expert(
                expert,
                list(entry.get("signatures") or ()),
                self.trusted,
                backbone_hash=self.backbone_hash,
                channel=self.channel,
                task=task,
            )
            return
        client, store = self._channels()
        sha = str(expert["sha256"]).lower()
        signatures = store.signatures(sha)
        if client is not None:
            try:
                signatures = client.expert_signatures(int(expert["id"]))
            except RegistryUnavailableError:
                self._mark_down()
            else:
                store.save_signatures(sha, signatures)
        check_expert(
            expert, signatures, self.trusted, backbone_hash=self.backbone_hash, channel=self.channel, task=task
        )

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
            return Resolution(
                None,
                "none",
                None,
                route.score,
                route.runner_up,
                route.runner_up_score,
                reason=f"{route.reason}"
                + (
                    f" (closest: {route.candidate!r})"
                    if route.candidate and route.candidate not in route.reason
                    else ""
                ),
                timings=timings,
            )
        task = normalize_instruction(route.instruction)
        if self.channel is not None:
            # The expert the channel points at for the task is the only candidate: never a ranking.
            entry = self._entries.get(task)
            candidates = [dict(entry["expert"])] if entry is not None else []
        else:
            candidates = sorted(
                (
                    e
                    for e in catalog
                    if normalize_instruction(str(e["task_instruction"])) == task and not e.get("yanked")
                ),
                key=expert_rank_key,
                reverse=True,
            )
        if not candidates:  # a custom router routed to an instruction the catalog lacks
            timings["total"] = time.perf_counter() - t_start
            return Resolution(
                None,
                "none",
                route.instruction,
                route.score,
                route.runner_up,
                route.runner_up_score,
                reason=f"no live expert for {route.instruction!r} on backbone {self.backbone_hash}",
                timings=timings,
            )
        chosen = candidates[0]
        note = ""
        if self.channel is None and not self._online():
            cached = [e for e in candidates if self.cache.has(str(e["sha256"]))]
            if cached and cached[0] is not chosen:
                note = (
                    f"; offline: using cached v{cached[0].get('version')} instead of the best v{chosen.get('version')}"
                )
                chosen = cached[0]
        fetched = self._fetch(chosen, timings, task=task)
        timings["total"] = time.perf_counter() - t_start
        src = "cache" if fetched.cache_hit else f"downloaded {fetched.downloaded_bytes} bytes"
        return Resolution(
            fetched.path,
            route.method,
            route.instruction,
            route.score,
            route.runner_up,
            route.runner_up_score,
            expert_id=int(chosen["id"]),
            sha256=fetched.sha256,
            reason=f"{route.reason}; expert {chosen['id']} v{chosen.get('version')} "
            f"(success rate {_rate(chosen)}; {src}; catalog: {self._catalog_source}){note}",
            timings=timings,
        )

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


def _rate(e: Mapping[str, Any]) -> str:
    r = e.get("success_rate")
    return "not evaluated" if r is None else f"{float(r):.2f}"
