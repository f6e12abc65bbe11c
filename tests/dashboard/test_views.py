"""The experts table's URL state and the what-if budget parsing (pure functions)."""

from __future__ import annotations

import pytest

from manager.errors import ConfigError
from registry.dashboard.views import PAGE_SIZES, TableState, budget_text, parse_budget


def test_query_string_round_trip() -> None:
    state = TableState.from_query(
        {
            "q": " black bowl ",
            "backbone": "ab" * 32,
            "min_success": "75",
            "include_yanked": "1",
            "sort": "gain",
            "order": "asc",
            "page": "3",
            "per_page": "100",
        }
    )
    assert (state.q, state.min_success, state.include_yanked, state.sort, state.order, state.page, state.per_page) == (
        "black bowl",
        0.75,
        True,
        "gain",
        "asc",
        3,
        100,
    )
    assert TableState.from_query(state.query()) == state
    assert state.offset == 200 and state.filtered
    # Changing the sort goes back to page 1 in the links the template builds.
    assert "&page=" not in state.url(sort="size", order="desc", page=1)
    assert TableState().url() == "/experts"


@pytest.mark.parametrize(
    ("params", "errors"),
    [
        ({"sort": "drop table"}, 1),
        ({"min_success": "lots"}, 1),
        ({"min_success": "250"}, 1),
        ({"page": "-4", "per_page": "7"}, 0),
        ({"order": "sideways"}, 0),
    ],
)
def test_bad_parameters_fall_back_instead_of_failing(params: dict[str, str], errors: int) -> None:
    state = TableState.from_query(params)
    assert len(state.errors) == errors
    assert state.sort in {"created", "instruction"} or state.sort == params.get("sort")
    assert state.page >= 1 and state.per_page in PAGE_SIZES and state.order in ("asc", "desc")


def test_min_success_accepts_fractions_and_percentages() -> None:
    assert TableState.from_query({"min_success": "0.6"}).min_success == pytest.approx(0.6)
    assert TableState.from_query({"min_success": "60%"}).min_success == pytest.approx(0.6)


def test_budget_parsing_matches_the_robot_side() -> None:
    assert parse_budget("2GB") == 2_000_000_000
    assert parse_budget(" 512MiB ") == 512 * 2**20
    assert parse_budget("150KB") == 150_000
    for n in (150_000, 1_200_000, 26_214_400, 4_000_000_000):
        assert abs(parse_budget(budget_text(n)) - n) / n < 0.005
    assert budget_text(400_000) == "400KB"
    with pytest.raises(ConfigError, match="not a size"):
        parse_budget("plenty")
    with pytest.raises(ConfigError, match="more than 0"):
        parse_budget("0")
