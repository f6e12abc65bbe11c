"""Which experts a robot keeps: the one selection rule, for ``coral-pull sync`` and the dashboard.

Pure functions over expert dicts as ``GET /api/v1/experts`` returns them (``id``,
``task_instruction``, ``size_bytes``, ``success_rate``, ``created_at``, ``yanked``), so the
registry's what-if control and the robot decide with the same code.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from typing import Any

from manager.text import normalize_instruction

__all__ = ["best_per_task", "expert_rank_key", "select_for_budget"]


def _created_ts(e: Mapping[str, Any]) -> float:
    value = e.get("created_at")
    if isinstance(value, datetime):
        return (value if value.tzinfo else value.replace(tzinfo=timezone.utc)).timestamp()
    if isinstance(value, str) and value:
        try:
            parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError:
            return 0.0
        return (parsed if parsed.tzinfo else parsed.replace(tzinfo=timezone.utc)).timestamp()
    if isinstance(value, (int, float)):
        return float(value)
    return 0.0


def expert_rank_key(e: Mapping[str, Any]) -> tuple[bool, float, float, int]:
    """Best first when sorted descending: evaluated before unevaluated, then by the latest
    success rate, then the newest (created_at), then the highest id."""
    rate = e.get("success_rate")
    return (rate is not None, float(rate or 0.0), _created_ts(e), int(e.get("id") or 0))


def best_per_task(experts: Sequence[Mapping[str, Any]]) -> dict[str, Mapping[str, Any]]:
    """The best live (not yanked) expert of each task (normalized instruction)."""
    best: dict[str, Mapping[str, Any]] = {}
    for e in experts:
        if e.get("yanked"):
            continue
        task = normalize_instruction(str(e["task_instruction"]))
        if task not in best or expert_rank_key(e) > expert_rank_key(best[task]):
            best[task] = e
    return best


def select_for_budget(experts: Sequence[Mapping[str, Any]], budget_bytes: int) -> list[Mapping[str, Any]]:
    """Which experts a robot with ``budget_bytes`` keeps, in the order it pulls them.

    The rule of ``coral-pull sync --budget`` (and of the dashboard's what-if control,
    which calls this function): take the best expert per task (:func:`expert_rank_key`:
    latest evaluation success rate, unevaluated last, ties to the newest), then walk the
    tasks' best experts from best to worst and take each one that still fits in what is
    left of the budget; a large expert that does not fit does not stop smaller ones
    behind it. Input: dicts as ``GET /api/v1/experts`` returns them (``id``,
    ``task_instruction``, ``size_bytes``, ``success_rate``, ``created_at``, ``yanked``).
    """
    chosen: list[Mapping[str, Any]] = []
    left = int(budget_bytes)
    for e in sorted(best_per_task(experts).values(), key=expert_rank_key, reverse=True):
        size = int(e["size_bytes"])
        if size <= left:
            chosen.append(e)
            left -= size
    return chosen
