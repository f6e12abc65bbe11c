"""``coral-pull sync --channel NAME [--watch]``: one sync or a watch, the lines it prints and its exit status."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from manager.channels.client import ChannelClient
from manager.channels.store import ChannelStore
from manager.channels.sync import SyncReport, sync_channel
from manager.channels.watch import watch_channel
from manager.errors import CoralError, OfflineError
from manager.signing import TrustedKeys

if TYPE_CHECKING:  # pragma: no cover
    from manager.cache import ExpertCache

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


__all__ = ["EXIT_CACHE", "EXIT_OFFLINE", "EXIT_OK", "print_report", "run_sync"]
