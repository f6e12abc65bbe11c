"""Wilson intervals and the rule that calls two success rates different."""

from __future__ import annotations

import pytest

from sim_eval.comparison import episode_seeds
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.stats import Rate, compare, pooled, wilson


def test_wilson_matches_published_values() -> None:
    # Newcombe (1998), table I: 81/263 -> 0.2553-0.3662; 15/148 -> 0.0624-0.1605.
    assert wilson(81, 263) == pytest.approx((0.2553, 0.3662), abs=1e-4)
    assert wilson(15, 148) == pytest.approx((0.0624, 0.1605), abs=1e-4)


def test_wilson_at_the_edges_stays_informative() -> None:
    lo, hi = wilson(0, 120)
    assert lo == 0.0 and hi == pytest.approx(0.0310, abs=1e-4)  # not the normal approximation's [0, 0]
    lo, hi = wilson(120, 120)
    assert hi == 1.0 and lo == pytest.approx(0.9690, abs=1e-4)
    with pytest.raises(ValueError):
        wilson(3, 0)
    with pytest.raises(ValueError):
        wilson(5, 4)


def test_pooling_and_comparing() -> None:
    tasks = [Rate(30, 40), Rate(20, 40), Rate(40, 40)]
    mean = pooled(tasks)
    assert (mean.successes, mean.episodes) == (90, 120) and mean.rate == pytest.approx(0.75)
    assert compare(Rate(110, 120), Rate(60, 120)) == "higher"
    assert compare(Rate(60, 120), Rate(110, 120)) == "lower"
    # 5 points apart at n = 120 is within the noise.
    assert compare(Rate(96, 120), Rate(90, 120)) == "indistinguishable"
    assert str(Rate(0, 120)) == "  0.0% [ 0.0,   3.1]"
    assert Rate(3, 4).to_dict() == {"successes": 3, "episodes": 4, "rate": 0.75, "ci95": list(wilson(3, 4))}


def test_each_training_seed_has_its_own_evaluation_episodes() -> None:
    blocks = [set(episode_seeds(s, 100)) for s in range(3)]
    assert all(len(b) == 100 for b in blocks)
    assert not (blocks[0] & blocks[1]) and not (blocks[1] & blocks[2])
    assert min(min(b) for b in blocks) == EVAL_SEED_BASE  # never a demonstration's start state
