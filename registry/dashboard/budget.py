"""The what-if control's answer: which experts a robot with a given budget would keep.

It must choose exactly what ``coral-pull sync --budget`` chooses, so the rule
lives in one pure function over API-shaped expert dicts (``id``,
``task_instruction``, ``size_bytes``, ``success_rate``, ``created_at``). When the
robot side's ``manager.cache.select_for_budget`` is importable the dashboard
calls it; :func:`select_for_budget_reference` is the registry-side statement
of the same rule, used until then, and ``tests/dashboard/test_budget.py``
checks that the two agree on the same catalog whenever both exist.

The rule: the best expert per task (normalized instruction) by latest
evaluation success rate, unevaluated experts last, ties to the newest; then the
tasks' best experts in that same order, each taken if it still fits in what is
left of the budget (a large expert that does not fit does not stop smaller ones
behind it).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from datetime import datetime, timezone
from typing import Any

from manager.text import normalize_instruction

Selector = Callable[[Sequence[Mapping[str, Any]], int], list[Mapping[str, Any]]]


def _created(e: Mapping[str, Any]) -> float:
    value = e.get("created_at")
    if isinstance(value, datetime):
        return (value if value.tzinfo else value.replace(tzinfo=timezone.utc)).timestamp()
    if isinstance(value, str) and value:
        parsed = datetime.fromisoformat(value.replace("Z", "+00:00"))
        return (parsed if parsed.tzinfo else parsed.replace(tzinfo=timezone.utc)).timestamp()
    return 0.0


def _rank_key(e: Mapping[str, Any]) -> tuple[int, float, float, int]:
    rate = e.get("success_rate")
    return (rate is not None, float(rate or 0.0), _created(e), int(e.get("id") or 0))


def select_for_budget_reference(experts: Sequence[Mapping[str, Any]], budget_bytes: int) -> list[Mapping[str, Any]]:
    """The experts a robot keeps under ``budget_bytes``, in the order it would pull them."""
    best: dict[str, Mapping[str, Any]] = {}
    for e in experts:
        if e.get("yanked"):
            continue
        task = normalize_instruction(str(e["task_instruction"]))
        if task not in best or _rank_key(e) > _rank_key(best[task]):
            best[task] = e
    chosen: list[Mapping[str, Any]] = []
    left = budget_bytes
    for e in sorted(best.values(), key=_rank_key, reverse=True):
        size = int(e["size_bytes"])
        if size <= left:
            chosen.append(e)
            left -= size
    return chosen


def robot_selector() -> Selector | None:
    """``manager.cache.select_for_budget`` when the robot side provides it, else None."""
    try:
        from manager import cache
    except ImportError:
        return None
    fn = getattr(cache, "select_for_budget", None)
    return fn if callable(fn) else None


def select_for_budget(experts: Sequence[Mapping[str, Any]], budget_bytes: int) -> list[Mapping[str, Any]]:
    """The same choice as ``coral-pull sync --budget``: the robot's function if present, else the reference."""
    fn = robot_selector()
    if fn is None:
        return select_for_budget_reference(experts, budget_bytes)
    return list(fn(experts, budget_bytes))
