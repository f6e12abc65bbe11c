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

One module per seam: ``client.py`` (:class:`ChannelClient`, :func:`sign_expert`), ``store.py``
(:class:`ChannelStore`), ``trust.py`` (the signature check, and :func:`fetch_signatures`, which the
resolver and ``coral-pull sync`` share), ``sync.py`` (one pass), ``watch.py`` (the long-poll loop)
and ``command.py`` (what ``coral-pull sync --channel`` prints and exits with).
"""

from __future__ import annotations

from manager.channels.client import ChannelClient, sign_expert
from manager.channels.command import EXIT_CACHE, EXIT_OFFLINE, EXIT_OK, print_report, run_sync
from manager.channels.store import ChannelStore
from manager.channels.sync import EntryOutcome, SyncReport, apply_state, fetch_state, sync_channel
from manager.channels.trust import fetch_signatures, verify_entry
from manager.channels.watch import WATCH_WAIT_SECONDS, watch_channel

__all__ = [
    "EXIT_CACHE",
    "EXIT_OFFLINE",
    "EXIT_OK",
    "WATCH_WAIT_SECONDS",
    "ChannelClient",
    "ChannelStore",
    "EntryOutcome",
    "SyncReport",
    "apply_state",
    "fetch_signatures",
    "fetch_state",
    "print_report",
    "run_sync",
    "sign_expert",
    "sync_channel",
    "verify_entry",
    "watch_channel",
]
