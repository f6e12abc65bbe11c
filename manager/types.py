"""Small shared types between the merge engine and the robot's resolver (no heavy imports)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol


@dataclass(frozen=True)
class Resolution:
    """What a resolver made of an instruction: a local expert file, or a reasoned abstention.

    ``method`` is ``"exact"``, ``"embedding"``, ``"id"``, ``"sha256"`` or ``"none"``;
    ``path`` is ``None`` exactly when ``method == "none"`` (the robot runs the base model).
    """

    path: Path | None
    method: str
    instruction: str | None = None
    score: float | None = None
    runner_up: str | None = None
    runner_up_score: float | None = None
    expert_id: int | None = None
    sha256: str | None = None
    reason: str = ""
    timings: dict[str, float] = field(default_factory=dict)  # step -> seconds


class Resolver(Protocol):
    """Turns an instruction into a verified local expert file (routing, cache, download)."""

    def resolve(self, instruction: str) -> Resolution: ...
