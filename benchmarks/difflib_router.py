"""The reference router, kept as the routing evaluation's baseline: exact, then difflib ratio >= 0.8, else base.

Not part of the product (``manager.router``); ``benchmarks/routing_eval.py`` and
``benchmarks/router_latency.py`` compare the instruction router against it.
"""

from __future__ import annotations

import difflib
import time
from collections.abc import Iterable
from functools import lru_cache
from typing import Any

from manager.router import RouteResult
from manager.text import normalize_instruction


class DifflibRouter:
    """The reference router, kept as the evaluation baseline: exact, then difflib ratio >= 0.8, else base."""

    def __init__(self, instructions: Iterable[str], *, cutoff: float = 0.8) -> None:
        self.cutoff = cutoff
        self.instructions: list[str] = []
        self._normalized: list[str] = []
        self._exact: dict[str, int] = {}
        for inst in instructions:
            norm = normalize_instruction(inst)
            if norm and norm not in self._exact:
                self._exact[norm] = len(self.instructions)
                self.instructions.append(inst)
                self._normalized.append(norm)

    @classmethod
    def from_instructions(cls, instructions: Iterable[str], **options: Any) -> DifflibRouter:
        return cls(instructions, **options)

    def route(self, text: str) -> RouteResult:
        t0 = time.perf_counter()
        norm = normalize_instruction(text)
        idx = self._exact.get(norm)
        if idx is not None:
            return RouteResult(
                self.instructions[idx],
                1.0,
                "exact",
                reason="exact match",
                query=norm,
                elapsed_s=time.perf_counter() - t0,
            )
        scored = sorted(((_ratio(norm, n), i) for i, n in enumerate(self._normalized)), reverse=True)[:2]
        if not scored:
            return RouteResult(
                None, None, "none", reason="empty catalog", query=norm, elapsed_s=time.perf_counter() - t0
            )
        (s1, i1) = scored[0]
        runner, rs = (self.instructions[scored[1][1]], scored[1][0]) if len(scored) > 1 else (None, None)
        best = self.instructions[i1]
        if s1 >= self.cutoff:
            return RouteResult(
                best,
                s1,
                "difflib",
                runner,
                rs,
                f"difflib ratio {s1:.3f} >= {self.cutoff}",
                norm,
                time.perf_counter() - t0,
                candidate=best,
            )
        return RouteResult(
            None,
            s1,
            "none",
            runner,
            rs,
            f"difflib ratio {s1:.3f} < {self.cutoff}",
            norm,
            time.perf_counter() - t0,
            candidate=best,
        )


@lru_cache(maxsize=65536)
def _ratio(a: str, b: str) -> float:
    return difflib.SequenceMatcher(None, a, b).ratio()
