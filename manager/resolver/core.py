"""``RegistryResolver.resolve``: an instruction routed over the catalog, its task's expert picked and fetched."""

from __future__ import annotations

import re
import time
from collections.abc import Mapping
from typing import Any

from manager.resolver.direct import DirectLookups
from manager.selection import expert_rank_key
from manager.text import normalize_instruction
from manager.types import Resolution

_SHA_RE = re.compile(r"^[0-9a-fA-F]{64}$")
_ID_RE = re.compile(r"^\s*#?(\d{1,10})\s*$")


class RegistryResolver(DirectLookups):
    """``RegistryResolver(client, cache, router=None, *, backbone_hash)``; ``resolve(text) -> Resolution``.

    ``client=None`` (or ``offline=True``, or ``CORAL_OFFLINE=1``) never touches the
    network. ``router`` may be a ready router over the catalog's instructions; by default
    one is built (``router_options`` are passed to it). ``pin`` pins what it fetches.
    ``channel`` follows that channel instead of ranking experts; ``trusted_keys`` (default: the
    keys ``CORAL_TRUSTED_KEYS`` names, or none required when it is unset) must have signed every
    expert it hands out (see the module docstring).
    """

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


def _rate(e: Mapping[str, Any]) -> str:
    r = e.get("success_rate")
    return "not evaluated" if r is None else f"{float(r):.2f}"


__all__ = ["RegistryResolver"]
