"""The robot side of release channels: follow a channel, keep its state for offline use, trust only signed experts.

* :class:`ChannelClient`: the registry's channel routes over :class:`manager.client.RegistryClient`
  (same settings, retries and error mapping), including the long poll a watching robot holds open:
  ``GET /backbones/{hash}/channels/{name}`` with ``If-None-Match`` and ``?wait=S`` answers the moment
  the channel moves (``registry.channel_watch``).
* :class:`ChannelStore`: ``<cache>/channels.sqlite``, the last channel state synced from each registry
  and the signatures fetched for experts, so that a robot offline runs the channel it last saw and
  still checks every signature.
* :func:`sync_channel`: one pass, what ``coral-pull sync --channel NAME`` runs: each task's expert is
  checked against ``CORAL_TRUSTED_KEYS`` (when set) *before* anything is downloaded, then fetched
  into the cache, whose sha256 check of the bytes is against the very hash the signature covers.
  An expert that fails is not fetched and is reported (``UntrustedExpertError``, exit 5); the robot
  runs the base model for that task.
* :func:`watch_channel`: long polls in a loop, applying each move (a rollback is a move like any
  other) within a second or so of the promotion; an unreachable registry is retried with backoff
  while the last state keeps serving.

The state is saved as the registry served it, and checked again each time it is used (online or
offline): a signature check is microseconds, and nothing unverified is ever kept as "trusted".
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx

from manager.client import Conditional, RegistryClient
from manager.errors import (
    CoralError,
    IntegrityError,
    OfflineError,
    RegistryUnavailableError,
    UntrustedExpertError,
)
from manager.signing import Signature, SigningKey, TrustedKeys, approval_payload, check_expert

if TYPE_CHECKING:  # pragma: no cover
    from manager.cache import ExpertCache

#: Seconds a watching robot asks the registry to hold each long poll (below common proxies' 60 s timeouts).
WATCH_WAIT_SECONDS = 25.0

_SCHEMA = """
CREATE TABLE IF NOT EXISTS channel_states (
    registry      TEXT NOT NULL,
    backbone_hash TEXT NOT NULL,
    channel       TEXT NOT NULL,
    etag          TEXT,
    state         TEXT NOT NULL,
    synced_at     REAL NOT NULL,
    PRIMARY KEY (registry, backbone_hash, channel)
);
CREATE TABLE IF NOT EXISTS signatures (
    signature     TEXT PRIMARY KEY,
    sha256        TEXT NOT NULL,
    record        TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS signatures_sha ON signatures (sha256);
"""


# --------------------------------------------------------------------------- client
class ChannelClient(RegistryClient):
    """:class:`RegistryClient` plus the channel routes (``ChannelClient(url, token)``, same options)."""

    @classmethod
    def alongside(cls, client: RegistryClient) -> ChannelClient:
        """A channel client for the same registry, token and limits as ``client`` (its own connections)."""
        if isinstance(client, ChannelClient):
            return client
        return cls(
            client.url,
            client.token,
            timeout=client.timeout,
            retries=client.retries,
            backoff=client.backoff,
            max_backoff=client.max_backoff,
        )

    # ------------------------------------------------------------------ reads
    def channel_state(
        self, backbone_hash: str, channel: str, *, etag: str | None = None, wait: float = 0
    ) -> Conditional:
        """One channel's state over all tasks; with ``etag`` and ``wait`` > 0, a long poll (304: unchanged)."""
        path = f"/backbones/{backbone_hash}/channels/{channel}"
        headers = {"If-None-Match": etag} if etag else None
        if wait <= 0 or not etag:
            resp = self._request("GET", path, headers=headers)
        else:
            # One attempt, with a read timeout longer than the wait: the caller's loop retries, so a watch
            # never stacks the client's retries on top of a minute-long poll.
            try:
                self.requests_sent += 1
                resp = self._http.get(
                    path,
                    params={"wait": f"{wait:g}"},
                    headers=headers,
                    timeout=httpx.Timeout(self.timeout + wait, connect=min(self.timeout, 10.0)),
                )
            except httpx.TransportError as exc:
                raise self._unavailable("GET", path, exc, 1) from None
            if resp.status_code not in (200, 304):
                raise self._error("GET", path, resp)
        if resp.status_code == 304:
            return Conditional(True, None, resp.headers.get("etag") or etag)
        return Conditional(False, dict(self._json(resp)), resp.headers.get("etag"))

    def list_channels(
        self, backbone_hash: str, *, channel: str | None = None, task: str | None = None
    ) -> list[dict[str, Any]]:
        params = {k: v for k, v in {"channel": channel, "task": task}.items() if v is not None}
        return list(self._json(self._request("GET", f"/backbones/{backbone_hash}/channels", params=params))["data"])

    def history(
        self, backbone_hash: str, *, channel: str | None = None, task: str | None = None
    ) -> Iterator[dict[str, Any]]:
        return self._paginate(f"/backbones/{backbone_hash}/channel-history", {"channel": channel, "task": task})

    def get_gate(self, backbone_hash: str, channel: str) -> dict[str, Any] | None:
        try:
            return dict(self._json(self._request("GET", f"/backbones/{backbone_hash}/channels/{channel}/gate")))
        except CoralError as exc:
            if getattr(exc, "status_code", None) == 404:
                return None
            raise

    def set_gate(self, backbone_hash: str, channel: str, policy: Mapping[str, Any]) -> dict[str, Any]:
        return dict(
            self._json(
                self._request("PUT", f"/backbones/{backbone_hash}/channels/{channel}/gate", json_body=dict(policy))
            )
        )

    def check_gate(self, expert_id: int, channel: str) -> dict[str, Any]:
        return dict(self._json(self._request("GET", f"/experts/{int(expert_id)}/gate", params={"channel": channel})))

    def expert_signatures(self, expert_id: int) -> list[dict[str, Any]]:
        return list(self._json(self._request("GET", f"/experts/{int(expert_id)}/signatures"))["data"])

    # ------------------------------------------------------------------ moves (admin)
    def _move(self, action: str, body: dict[str, Any]) -> dict[str, Any]:
        # One attempt, never retried: after a lost answer a retried rollback would roll back a second time.
        path = f"/channels/{action}"
        try:
            self.requests_sent += 1
            resp = self._http.post(path, json=body)
        except httpx.TransportError as exc:
            raise self._unavailable("POST", path, exc, 1) from None
        if resp.status_code not in (200, 201):
            raise self._error("POST", path, resp)
        return dict(self._json(resp))

    def promote(
        self,
        expert_id: int,
        channel: str,
        *,
        reason: str | None = None,
        key: SigningKey | None = None,
        check: bool = True,
    ) -> dict[str, Any]:
        """``promote`` (gate checked) or, with ``check=False``, ``set``; signed with ``key`` when given."""
        body: dict[str, Any] = {"expert_id": int(expert_id), "channel": channel}
        if reason:
            body["reason"] = reason
        if key is not None:
            body["signature"] = _signature_body(sign_expert(key, self.get_expert(expert_id), channel))
        return self._move("promote" if check else "set", body)

    def rollback(
        self, backbone_hash: str, task: str, channel: str, *, reason: str | None = None, key: SigningKey | None = None
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"backbone_hash": backbone_hash, "task_instruction": task, "channel": channel}
        if reason:
            body["reason"] = reason
        if key is not None:
            # Sign the expert it goes back to: the one the history names (the server re-checks the match).
            target = self._rollback_target(backbone_hash, task, channel)
            body["signature"] = _signature_body(sign_expert(key, self.get_expert(target), channel))
        return self._move("rollback", body)

    def _rollback_target(self, backbone_hash: str, task: str, channel: str) -> int:
        stack: list[int | None] = []
        for ev in reversed(list(self.history(backbone_hash, channel=channel, task=task))):
            if ev["action"] == "rollback":
                if stack:
                    stack.pop()
            else:
                if not stack and ev.get("from_expert_id") is not None:
                    stack.append(ev["from_expert_id"])
                stack.append(ev["to_expert_id"])
        if len(stack) < 2 or stack[-2] is None:
            from manager.errors import ConflictError

            raise ConflictError(
                f"channel {channel!r} of {task!r} has no earlier expert to roll back to", field="channel"
            )
        return int(stack[-2])  # type: ignore[arg-type]


def _signature_body(sig: Signature) -> dict[str, str]:
    """A signature as the API's ``SignatureIn`` takes it (the key id is the registry's to compute)."""
    return {"public_key": sig.public_key, "payload": sig.payload, "signature": sig.signature}


def sign_expert(key: SigningKey, expert: Mapping[str, Any], channel: str) -> Signature:
    """The team key's approval of ``expert`` (an API record) for ``channel``, signed now."""
    payload = approval_payload(
        sha256=str(expert["sha256"]),
        backbone_hash=str(expert["backbone_hash"]),
        task=str(expert.get("normalized_instruction") or expert["task_instruction"]),
        channel=channel,
    )
    return key.sign(payload)


# --------------------------------------------------------------------------- local store
class ChannelStore:
    """``<cache root>/channels.sqlite``: channel states and expert signatures, for offline use (WAL, busy timeout)."""

    def __init__(self, root: str | Path) -> None:
        self.path = Path(root).expanduser() / "channels.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, timeout=60.0, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA busy_timeout = 60000")
        with contextlib.suppress(sqlite3.OperationalError):
            self._db.execute("PRAGMA journal_mode = WAL")
        with self._lock:
            self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> ChannelStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def save_state(self, state: Mapping[str, Any], *, etag: str | None, registry: str) -> None:
        with self._lock:
            self._db.execute(
                "INSERT INTO channel_states (registry, backbone_hash, channel, etag, state, synced_at) "
                "VALUES (?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (registry, backbone_hash, channel) DO UPDATE SET etag=excluded.etag, "
                "state=excluded.state, synced_at=excluded.synced_at",
                (registry, state["backbone_hash"], state["channel"], etag, json.dumps(dict(state)), time.time()),
            )

    def load_state(
        self, backbone_hash: str, channel: str, *, registry: str | None = None
    ) -> tuple[dict[str, Any], str | None, float] | None:
        """``(state, etag, synced_at)`` last saved (from ``registry``, else from any), or None."""
        sql = "SELECT state, etag, synced_at FROM channel_states WHERE backbone_hash = ? AND channel = ?"
        params: list[Any] = [backbone_hash, channel]
        if registry is not None:
            sql += " AND registry = ?"
            params.append(registry)
        with self._lock:
            row = self._db.execute(sql + " ORDER BY synced_at DESC LIMIT 1", params).fetchone()
        if row is None:
            return None
        return json.loads(row[0]), row[1], float(row[2])

    def save_signatures(self, sha256: str, signatures: Sequence[Mapping[str, Any]]) -> None:
        with self._lock:
            self._db.executemany(
                "INSERT OR IGNORE INTO signatures (signature, sha256, record) VALUES (?, ?, ?)",
                [(str(s["signature"]), sha256, json.dumps(dict(s))) for s in signatures],
            )

    def signatures(self, sha256: str) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT record FROM signatures WHERE sha256 = ? ORDER BY rowid", (sha256,)
            ).fetchall()
        return [json.loads(r[0]) for r in rows]


# --------------------------------------------------------------------------- syncing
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


def watch_channel(
    client: ChannelClient,
    cache: ExpertCache,
    store: ChannelStore,
    backbone_hash: str,
    channel: str,
    *,
    trusted: TrustedKeys | None,
    on_report: Callable[[SyncReport], None],
    stop: threading.Event | None = None,
    wait: float = WATCH_WAIT_SECONDS,
    pin: bool = False,
    on_error: Callable[[CoralError], None] | None = None,
    max_backoff: float = 10.0,
) -> None:
    """Long-poll the channel until ``stop`` is set, calling ``on_report`` after the first sync and after each move."""
    stop = stop or threading.Event()
    etag: str | None = None
    backoff = 0.5
    first = True
    while not stop.is_set():
        try:
            report, etag = sync_channel(
                client,
                cache,
                store,
                backbone_hash,
                channel,
                trusted=trusted,
                pin=pin,
                wait=0 if first else wait,
                etag=etag,
                apply_unchanged=first,
            )
        except (RegistryUnavailableError, OfflineError) as exc:
            if on_error is not None:
                on_error(exc)
            stop.wait(backoff)
            backoff = min(max_backoff, backoff * 2)
            continue
        if report.source != "registry":  # the registry could not be reached: back off, keep the last state
            if first:
                on_report(report)
            stop.wait(backoff)
            backoff = min(max_backoff, backoff * 2)
            first = False
            continue
        backoff = 0.5
        if first or report.changed:
            on_report(report)
        first = False


__all__ = [
    "WATCH_WAIT_SECONDS",
    "ChannelClient",
    "ChannelStore",
    "EntryOutcome",
    "SyncReport",
    "apply_state",
    "fetch_state",
    "sign_expert",
    "sync_channel",
    "verify_entry",
    "watch_channel",
]


# --------------------------------------------------------------------------- coral-pull sync --channel
#: coral-pull's exit statuses (manager.cli): done, offline with nothing to use, refused/integrity.
EXIT_OK, EXIT_OFFLINE, EXIT_CACHE = 0, 3, 5


def print_report(report: SyncReport, *, out: Callable[[str], None] = print) -> None:
    """``coral-pull sync --channel``'s lines: one per task, then the trust summary."""
    where = "the registry" if report.source == "registry" else report.source
    out(
        f"channel {report.channel!r} on backbone {report.backbone_hash[:12]}… ({where}): {len(report.outcomes)} task(s)"
    )
    for o in report.outcomes:
        x = o.expert or {}
        ident = f"expert {x.get('id')} v{x.get('version', '?')} {str(x.get('sha256', ''))[:12]}…" if x else "no expert"
        line = f"  {o.status:8s} {ident}  {o.task!r}"
        if o.status in ("refused", "missing", "empty"):
            line += f": {o.detail.splitlines()[0] if o.detail else ''}"
        out(line)


def run_sync(
    client: ChannelClient | None,
    cache: ExpertCache,
    backbone_hash: str,
    channel: str,
    *,
    watch: bool,
    pin: bool = False,
    progress: bool | None = False,
    rate_limit: int | None = None,
    err: Callable[[str], None] | None = None,
) -> int:
    """``coral-pull sync --backbone H --channel NAME [--watch]``; returns the exit status.

    Without ``--watch``: 0 when every task's expert is checked and cached, 5 when one was refused
    (no valid signature by a trusted key, or bytes that do not match), 3 when one is missing offline.
    With ``--watch`` it runs until interrupted, printing a report at start and after every move.
    """
    import sys

    def say(line: str) -> None:
        print(line, flush=True)

    def warn(line: str) -> None:
        (err or (lambda m: print(f"coral-pull: {m}", file=sys.stderr, flush=True)))(line)

    trusted = TrustedKeys.from_settings()
    store = ChannelStore(cache.root)
    try:
        if watch:
            if client is None:
                raise OfflineError(
                    "--watch needs the registry",
                    field="--watch",
                    fix="Drop --offline / CORAL_OFFLINE=1, or sync once without --watch.",
                )

            def reported(report: SyncReport) -> None:
                print_report(report, out=say)
                for o in report.refused:
                    warn(
                        f"[{o.error.code if o.error else 'untrusted_expert'}] {o.detail.splitlines()[0]}: "
                        f"the base model runs for {o.task!r}"
                    )

            def failed(exc: CoralError) -> None:
                warn(f"[{exc.code}] {exc.message} (retrying; the last synced state stays in use)")

            watch_channel(
                client,
                cache,
                store,
                backbone_hash,
                channel,
                trusted=trusted,
                on_report=reported,
                pin=pin,
                on_error=failed,
            )
            return EXIT_OK
        report, _ = sync_channel(
            client,
            cache,
            store,
            backbone_hash,
            channel,
            trusted=trusted,
            pin=pin,
            progress=progress,
            rate_limit=rate_limit,
        )
        print_report(report, out=say)
        if trusted is not None:
            say(
                f"signatures: {len(trusted)} trusted key(s) ({', '.join(trusted.key_ids)}); "
                f"{len(report.refused)} expert(s) refused"
            )
        for o in report.refused:
            code = o.error.code if o.error else "untrusted_expert"
            warn(f"[{code}] {o.detail}")
        if report.refused:
            return EXIT_CACHE
        if report.missing:
            warn(f"{len(report.missing)} expert(s) of the channel are not cached and the registry is not reachable")
            return EXIT_OFFLINE
        return EXIT_OK
    finally:
        store.close()
