"""Success rates with 95% Wilson score intervals, and the rule by which two rates differ.

A success rate from n seeded episodes is a binomial proportion; the Wilson
interval stays inside [0, 1] and keeps its coverage near 0% and 100%, where
the normal approximation fails (a policy at 0/120 still gets an upper bound of
3.1%, not 0). Two rates are called different only when their intervals do not
overlap, which is stricter than a two-proportion test at the same level: a
result this module calls a difference is one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

Z95 = 1.959963984540054


def wilson(successes: int, episodes: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of ``successes`` out of ``episodes``."""
    if episodes <= 0:
        raise ValueError("a success rate needs at least one episode")
    if not 0 <= successes <= episodes:
        raise ValueError(f"{successes} successes out of {episodes} episodes")
    p = successes / episodes
    denom = 1.0 + z * z / episodes
    centre = (p + z * z / (2 * episodes)) / denom
    half = z * math.sqrt(p * (1 - p) / episodes + z * z / (4 * episodes * episodes)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class Rate:
    """``successes`` of ``episodes`` with its 95% Wilson interval."""

    successes: int
    episodes: int

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    @property
    def interval(self) -> tuple[float, float]:
        return wilson(self.successes, self.episodes)

    def __add__(self, other: Rate) -> Rate:
        return Rate(self.successes + other.successes, self.episodes + other.episodes)

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.interval
        return {"successes": self.successes, "episodes": self.episodes, "rate": self.rate, "ci95": [lo, hi]}

    def __str__(self) -> str:
        lo, hi = self.interval
        return f"{100 * self.rate:5.1f}% [{100 * lo:4.1f}, {100 * hi:5.1f}]"


def pooled(rates: list[Rate]) -> Rate:
    """All episodes of ``rates`` as one proportion: the mean over equally sized task results."""
    if not rates:
        raise ValueError("nothing to pool")
    total = rates[0]
    for r in rates[1:]:
        total = total + r
    return total


def compare(a: Rate, b: Rate) -> str:
    """``"higher"`` / ``"lower"`` when ``a``'s interval lies wholly above / below ``b``'s, else
    ``"indistinguishable"``."""
    a_lo, a_hi = a.interval
    b_lo, b_hi = b.interval
    if a_lo > b_hi:
        return "higher"
    if a_hi < b_lo:
        return "lower"
    return "indistinguishable"
