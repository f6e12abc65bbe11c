"""Simulated tasks: physics, tasks registered by name, and the factory that builds them.

>>> from sim_eval.tasks import make
>>> env = make("coral-tabletop", "push-red-left", seed=0)
>>> obs = env.reset()
"""

from __future__ import annotations

from typing import Any

from sim_eval.suites import Env, get_suite


def make(suite: str, task_name: str, *, seed: int, **options: Any) -> Env:
    """Build ``task_name`` of ``suite`` with its randomness seeded by ``seed``."""
    return get_suite(suite).make_env(task_name, seed, **options)


__all__ = ["make"]
