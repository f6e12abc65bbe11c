"""The one selection rule (``manager.selection``): what ``coral-pull sync --budget`` keeps, and so
what the dashboard's what-if control shows. Pinned on hand-made catalogs, then its invariants on
many generated ones.
"""

from __future__ import annotations

from datetime import datetime, timedelta, timezone
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from manager.selection import select_for_budget

T0 = datetime(2026, 1, 1, tzinfo=timezone.utc)


def expert(
    i: int, task: str, size: int, rate: float | None, *, minutes: int = 0, yanked: bool = False
) -> dict[str, Any]:
    return {
        "id": i,
        "task_instruction": task,
        "size_bytes": size,
        "success_rate": rate,
        "created_at": (T0 + timedelta(minutes=minutes)).isoformat(),
        "yanked": yanked,
    }


def ids(chosen: list[Any]) -> list[int]:
    return [int(e["id"]) for e in chosen]


CATALOG = [
    expert(1, "put the bowl on the plate", 30, 0.50, minutes=1),
    expert(2, "Put the bowl on the plate.", 20, 0.80, minutes=2),  # same task, better: wins
    expert(3, "turn on the stove", 50, 0.90, minutes=3),
    expert(4, "open the middle drawer", 10, None, minutes=4),  # never evaluated: last
    expert(5, "put the wine bottle on the rack", 40, 0.70, minutes=5),
    expert(6, "put the wine bottle on the rack", 40, 0.70, minutes=6),  # a tie: the newest wins
    expert(7, "pick up the ketchup", 5, 0.99, minutes=7, yanked=True),  # yanked: never
]


@pytest.mark.parametrize(
    ("budget_bytes", "expected"),
    [
        (0, []),
        (10, [4]),  # nothing evaluated fits, so the unevaluated one is all there is room for
        (20, [2]),
        (50, [3]),
        (69, [3, 4]),  # 2 (20) would make 70; the unevaluated 4 (10) still fits
        (70, [3, 2]),
        (109, [3, 2, 4]),  # 6 (40) does not fit in the 39 left; 4 (10) does
        (120, [3, 2, 6, 4]),
        (10_000, [3, 2, 6, 4]),
    ],
)
def test_rule(budget_bytes: int, expected: list[int]) -> None:
    assert ids(select_for_budget(CATALOG, budget_bytes)) == expected


def test_a_big_expert_that_does_not_fit_does_not_stop_smaller_ones() -> None:
    catalog = [expert(1, "a", 100, 0.9), expert(2, "b", 10, 0.5), expert(3, "c", 10, 0.4)]
    assert ids(select_for_budget(catalog, 25)) == [2, 3]


_TASKS = [
    "put the bowl on the plate",
    "turn on the stove",
    "open the drawer",
    "put the mug in the microwave",
    "push the plate",
]
_experts = st.lists(
    st.tuples(
        st.sampled_from(_TASKS),
        st.integers(1, 60),
        st.one_of(st.none(), st.sampled_from([0.0, 0.25, 0.5, 0.5, 0.75, 1.0])),
        st.integers(0, 5),
        st.booleans(),
    ),
    max_size=25,
)


@settings(max_examples=300, deadline=None)
@given(rows=_experts, budget_bytes=st.integers(0, 400))
def test_rule_invariants(rows: list[tuple[str, int, float | None, int, bool]], budget_bytes: int) -> None:
    catalog = [
        expert(i + 1, task, size, rate, minutes=minute, yanked=yanked and i % 4 == 0)
        for i, (task, size, rate, minute, yanked) in enumerate(rows)
    ]
    chosen = select_for_budget(catalog, budget_bytes)
    assert sum(int(e["size_bytes"]) for e in chosen) <= budget_bytes
    tasks = [e["task_instruction"].lower().strip(".") for e in chosen]
    assert len(tasks) == len(set(tasks)), "at most one expert per task"


def test_a_bad_created_at_ranks_as_oldest_instead_of_failing() -> None:
    """One rule, so the robot and the dashboard cannot differ on a catalog row with a broken date."""
    catalog = [expert(1, "a", 10, 0.5), {**expert(2, "a", 10, 0.5), "created_at": "not a date"}]
    assert ids(select_for_budget(catalog, 100)) == [1]
