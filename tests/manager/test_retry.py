"""manager.retry.RetryPolicy: the one retry policy of the robot side's registry calls."""

from __future__ import annotations

import pytest

from manager.retry import RetryPolicy, TryAgain, parse_retry_after


class Gone(Exception):
    pass


def _policy(retries: int, slept: list[float]) -> RetryPolicy:
    return RetryPolicy(retries=retries, backoff=0.5, max_backoff=4.0, sleep=slept.append)


def test_gives_up_after_retries_failures_with_the_final_error() -> None:
    slept: list[float] = []
    calls: list[int] = []

    def attempt(n: int) -> None:
        calls.append(n)
        raise TryAgain("down", final=lambda: Gone(f"after {n}"))

    with pytest.raises(Gone, match="after 4"):
        _policy(3, slept).call(attempt)
    assert calls == [1, 2, 3, 4] and len(slept) == 3
    # Exponential, capped, jittered into [0.5, 1.0] of the step.
    for got, step in zip(slept, (0.5, 1.0, 2.0), strict=True):
        assert 0.5 * step <= got <= step


def test_attempts_that_progress_do_not_spend_the_budget() -> None:
    slept: list[float] = []
    calls: list[int] = []

    def attempt(n: int) -> str:
        calls.append(n)
        if n < 10:
            raise TryAgain("cut mid-body", final=lambda: Gone("no"), progressed=True)
        return "done"

    assert _policy(1, slept).call(attempt) == "done"
    assert len(calls) == 10


def test_retry_after_is_honoured_and_capped() -> None:
    slept: list[float] = []
    answers = iter(
        [
            TryAgain("503", final=lambda: Gone("x"), retry_after=3.0),
            TryAgain("503", final=lambda: Gone("x"), retry_after=60.0),
        ]
    )

    def attempt(n: int) -> int:
        if n <= 2:
            raise next(answers)
        return n

    assert _policy(4, slept).call(attempt) == 3
    assert 3.0 <= slept[0] <= 3.6  # never earlier than the server asked
    assert 4.0 <= slept[1] <= 4.8  # capped at max_backoff


def test_other_errors_are_not_retried() -> None:
    slept: list[float] = []

    def attempt(n: int) -> None:
        raise ValueError("a 4xx will not heal")

    with pytest.raises(ValueError):
        _policy(5, slept).call(attempt)
    assert slept == []


def test_max_attempts_bounds_a_call_that_always_progresses() -> None:
    calls: list[int] = []

    def attempt(n: int) -> None:
        calls.append(n)
        raise TryAgain("cut", final=lambda: Gone("bounded"), progressed=True)

    with pytest.raises(Gone, match="bounded"):
        RetryPolicy(retries=3, max_attempts=7, sleep=lambda s: None).call(attempt)
    assert len(calls) == 7


@pytest.mark.parametrize(("header", "seconds"), [("2", 2.0), ("0.5", 0.5), ("", None), (None, None), ("soon", None)])
def test_parse_retry_after(header: str | None, seconds: float | None) -> None:
    assert parse_retry_after(header) == seconds


def test_parse_retry_after_http_date() -> None:
    value = parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT")
    assert value == 0.0  # in the past: retry now
