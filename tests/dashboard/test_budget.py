"""The what-if control chooses what ``coral-pull sync --budget`` chooses.

The dashboard calls the robot side's ``manager.cache.select_for_budget`` when it
exists; ``registry.dashboard.budget.select_for_budget_reference`` states the same
rule on the registry side. These tests pin the rule on hand-made catalogs and,
once both functions exist, check that they agree on many generated catalogs.
"""

from __future__ import annotations

from datetime import datetime, timedelta, timezone
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from registry.dashboard import budget

T0 = datetime(2026, 1, 1, tzinfo=timezone.utc)


def expert(i: int, task: str, size: int, rate: float | None, *, minutes: int = 0, yanked: bool = False) -> dict[str, Any]:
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
def test_reference_rule(budget_bytes: int, expected: list[int]) -> None:
    assert ids(budget.select_for_budget_reference(CATALOG, budget_bytes)) == expected


def test_a_big_expert_that_does_not_fit_does_not_stop_smaller_ones() -> None:
    catalog = [expert(1, "a", 100, 0.9), expert(2, "b", 10, 0.5), expert(3, "c", 10, 0.4)]
    assert ids(budget.select_for_budget_reference(catalog, 25)) == [2, 3]


def test_the_dashboard_uses_the_robots_function_when_it_exists() -> None:
    robot = budget.robot_selector()
    if robot is None:
        pytest.skip("manager.cache.select_for_budget is not there yet: the dashboard uses the reference rule")
    from manager import cache

    assert robot is cache.select_for_budget
    assert ids(budget.select_for_budget(CATALOG, 120)) == ids(cache.select_for_budget(CATALOG, 120))


_TASKS = ["put the bowl on the plate", "turn on the stove", "open the drawer", "put the mug in the microwave", "push the plate"]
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
def test_reference_and_robot_rule_agree(rows: list[tuple[str, int, float | None, int, bool]], budget_bytes: int) -> None:
    robot = budget.robot_selector()
    if robot is None:
        pytest.skip("manager.cache.select_for_budget is not there yet")
    catalog = [
        expert(i + 1, task, size, rate, minutes=minute, yanked=yanked and i % 4 == 0)
        for i, (task, size, rate, minute, yanked) in enumerate(rows)
    ]
    assert ids(robot(catalog, budget_bytes)) == ids(budget.select_for_budget_reference(catalog, budget_bytes))
    chosen = budget.select_for_budget_reference(catalog, budget_bytes)
    assert sum(int(e["size_bytes"]) for e in chosen) <= budget_bytes
    tasks = [e["task_instruction"].lower().strip(".") for e in chosen]
    assert len(tasks) == len(set(tasks)), "at most one expert per task"
