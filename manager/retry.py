"""One retry policy for the robot side's calls to the registry (:class:`RetryPolicy`).

A call is a function making one *attempt*; an attempt that may succeed if made
again raises :class:`TryAgain`, carrying the error to raise if no attempt is
left. :meth:`RetryPolicy.call` runs attempts until one returns, raises anything
else, or the budget is spent:

* exponential backoff (``backoff * 2**n``, at most ``max_backoff``) with jitter,
  so robots that lost the registry together do not come back in step;
* a server's ``Retry-After`` is honoured (capped at ``max_backoff``): it knows
  when its fault (a restarting database, a busy pool) will have passed;
* ``retries`` counts failures *in a row without progress*: a download whose
  connection is cut after moving bytes resumes without spending the budget, so a
  flaky link slows a pull down but does not fail it, while a registry that is
  down still fails fast. ``max_attempts`` bounds a call in every case.

Which outcomes are worth another attempt is the caller's knowledge (it raises
:class:`TryAgain`); how often and how long to wait is this module's, in one place.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

T = TypeVar("T")


class TryAgain(Exception):
    """An attempt failed in a way another attempt may not.

    ``final()`` builds the error raised when no attempt is left; ``retry_after`` is the
    server's ``Retry-After`` in seconds; ``progressed`` says the attempt moved the call
    forward (bytes kept), so it does not count against ``retries``.
    """

    def __init__(
        self,
        reason: str,
        *,
        final: Callable[[], BaseException],
        retry_after: float | None = None,
        progressed: bool = False,
    ) -> None:
        super().__init__(reason)
        self.final = final
        self.retry_after = retry_after
        self.progressed = progressed


@dataclass(frozen=True)
class RetryPolicy:
    retries: int = 4
    backoff: float = 0.25
    max_backoff: float = 8.0
    max_attempts: int = 200
    sleep: Callable[[float], None] = field(default=time.sleep, repr=False, compare=False)

    def delay(self, failures: int, retry_after: float | None = None) -> float:
        """Seconds to wait before the next attempt, after ``failures`` failures in a row (>= 1)."""
        if retry_after is not None:
            # Not earlier than the server asked; a little later, spread out.
            return min(self.max_backoff, max(0.0, retry_after)) * random.uniform(1.0, 1.2)
        return min(self.max_backoff, self.backoff * 2 ** max(0, failures - 1)) * random.uniform(0.5, 1.0)

    def call(self, attempt: Callable[[int], T]) -> T:
        """Run ``attempt(n)`` (n = 1, 2, ...) until it returns; see the module docstring."""
        failures = 0
        for n in range(1, self.max_attempts + 1):
            try:
                return attempt(n)
            except TryAgain as again:
                failures = 1 if again.progressed else failures + 1
                if failures > self.retries or n == self.max_attempts:
                    raise again.final() from None
                self.sleep(self.delay(failures, again.retry_after))
        raise AssertionError("unreachable: the last attempt raises or returns")  # pragma: no cover


def parse_retry_after(value: str | None) -> float | None:
    """``Retry-After`` in seconds (delay-seconds form; an HTTP date is read too), None if absent or bad."""
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    from email.utils import parsedate_to_datetime

    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


__all__ = ["RetryPolicy", "TryAgain", "parse_retry_after"]
