"""Tasks registered by (suite, name), dm_control ``suite.load`` style.

A task module calls :func:`register_task` at import; :func:`sim_eval.tasks.make`
builds an environment from the names alone.
"""

from __future__ import annotations

from collections.abc import Callable

from manager.errors import ConfigError
from sim_eval.tasks.base import Task

_TASKS: dict[str, dict[str, Callable[[], Task]]] = {}


def register_task(suite: str, name: str, factory: Callable[[], Task]) -> None:
    """Register ``factory`` (a zero-argument callable returning a fresh Task) under ``suite/name``."""
    tasks = _TASKS.setdefault(suite, {})
    if name in tasks:
        raise ConfigError(f"task {name!r} is already registered in suite {suite!r}", field="task")
    tasks[name] = factory


def get_task_factory(suite: str, name: str) -> Callable[[], Task]:
    try:
        return _TASKS[suite][name]
    except KeyError:
        known = sorted(_TASKS.get(suite, {}))
        raise ConfigError(
            f"suite {suite!r} has no task {name!r}",
            field="task",
            fix=f"Use one of: {', '.join(known) if known else '(no tasks registered for this suite)'}.",
        ) from None


def registered_tasks(suite: str) -> list[str]:
    return list(_TASKS.get(suite, {}))
