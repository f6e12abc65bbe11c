"""RouteResult: what the router made of one instruction."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class RouteResult:
    """What the router made of one instruction.

    ``instruction`` is the matched catalog instruction (as given to the router) or
    ``None`` (abstain: run the base model); ``method`` is ``"exact"``, ``"embedding"``,
    ``"difflib"`` (the baseline only) or ``"none"``; ``score`` is the cosine (1.0 for
    exact) of the match, or of the best candidate when abstaining.
    """

    instruction: str | None
    score: float | None
    method: str
    runner_up: str | None = None
    runner_up_score: float | None = None
    reason: str = ""
    query: str = ""
    elapsed_s: float = 0.0
    candidate: str | None = None  # the closest catalog instruction (also set when abstaining)

    @property
    def matched(self) -> bool:
        return self.instruction is not None

    def to_dict(self) -> dict[str, Any]:
        return {
            "instruction": self.instruction,
            "score": self.score,
            "method": self.method,
            "runner_up": self.runner_up,
            "runner_up_score": self.runner_up_score,
            "reason": self.reason,
            "query": self.query,
            "candidate": self.candidate,
            "elapsed_ms": round(self.elapsed_s * 1000, 3),
        }


def with_elapsed(result: RouteResult, seconds: float) -> RouteResult:
    return dataclasses.replace(result, elapsed_s=seconds)
