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

One module per part, each class building on the one before: ``base.py`` (options, state, the link's
health), ``channel.py`` (following a channel, the trust check), ``catalog.py`` (registry or snapshot;
the router), ``direct.py`` (fetching; ids and sha256s without routing), ``core.py`` (``resolve``).
"""

from __future__ import annotations

from manager.resolver.core import RegistryResolver

__all__ = ["RegistryResolver"]
