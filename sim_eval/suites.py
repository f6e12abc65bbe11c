"""Suites by name: the only contract between a simulator and the evaluation runner.

The runner (:mod:`sim_eval.jobs`) knows nothing about MuJoCo scenes: it asks a
:class:`Suite` for its tasks and for an :class:`Env` per (task, seed), and
drives ``reset``/``step``/``success``. A new simulator (LIBERO, a real robot
cell) is a new suite, registered by name, without touching the runner:

* built in: an entry in :data:`BUILTIN_SUITES` (``name -> "module:factory"``),
  imported only when asked for, so an optional extra costs nothing until used;
* installed packages: an entry point in the ``coral.sim_suites`` group;
* at run time: :func:`register_suite` or ``--suite package.module:factory``.

A factory is a zero-argument callable returning a :class:`Suite`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from typing import Any, Protocol, runtime_checkable

import numpy as np

from manager.errors import ConfigError
from manager.text import normalize_instruction

ENTRY_POINT_GROUP = "coral.sim_suites"

#: name -> "module:factory"; imported lazily.
BUILTIN_SUITES: dict[str, str] = {
    "coral-tabletop": "sim_eval.tasks.tabletop:make_suite",
    "coral-doors": "sim_eval.tasks.doors:make_suite",
}

_REGISTERED: dict[str, Callable[[], Suite]] = {}
_INSTANCES: dict[str, Suite] = {}


@dataclass(frozen=True)
class TaskInfo:
    """What the runner needs to know about a task before building it."""

    name: str
    instruction: str
    max_steps: int


@runtime_checkable
class Env(Protocol):
    """One seeded episode source; see :class:`sim_eval.tasks.base.Environment`."""

    instruction: str
    max_steps: int

    def reset(self) -> dict[str, np.ndarray]: ...

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, dict[str, Any]]: ...

    @property
    def success(self) -> bool: ...

    def close(self) -> None: ...


@runtime_checkable
class Suite(Protocol):
    """A named, versioned set of tasks. ``version`` changes whenever results stop being comparable."""

    name: str
    version: str

    def tasks(self) -> Sequence[TaskInfo]: ...

    def make_env(self, task: str, seed: int, **options: Any) -> Env: ...


def register_suite(name: str, factory: Callable[[], Suite], *, replace: bool = False) -> None:
    """Make ``factory`` available as ``get_suite(name)``."""
    if not replace and (name in _REGISTERED or name in BUILTIN_SUITES):
        raise ConfigError(
            f"a suite named {name!r} is already registered",
            field="suite",
            fix="Pick another name or pass replace=True.",
        )
    _REGISTERED[name] = factory
    _INSTANCES.pop(name, None)


def _entry_points() -> Mapping[str, Any]:
    try:
        return {ep.name: ep for ep in importlib_metadata.entry_points(group=ENTRY_POINT_GROUP)}
    except Exception:  # a broken third-party distribution must not break the built-ins
        return {}


def available_suites() -> list[str]:
    return sorted({*BUILTIN_SUITES, *_REGISTERED, *_entry_points()})


def _load_target(target: str) -> Callable[[], Suite]:
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
        factory = getattr(module, attr or "make_suite")
    except (ImportError, AttributeError) as exc:
        raise ConfigError(
            f"suite factory {target!r} cannot be loaded ({exc.__class__.__name__}: {exc})",
            field="suite",
            fix="Install the suite's extra, or name a factory as 'package.module:function'.",
        ) from exc
    return factory  # type: ignore[no-any-return]


def get_suite(name: str) -> Suite:
    """The suite registered as ``name`` (or a ``module:factory`` path), built once per process."""
    if name in _INSTANCES:
        return _INSTANCES[name]
    if name in _REGISTERED:
        factory = _REGISTERED[name]
    elif name in BUILTIN_SUITES:
        factory = _load_target(BUILTIN_SUITES[name])
    elif name in (eps := _entry_points()):
        factory = eps[name].load()
    elif ":" in name:
        factory = _load_target(name)
    else:
        raise ConfigError(
            f"unknown suite {name!r}",
            field="suite",
            fix=f"Use one of {available_suites()}, or 'package.module:factory'.",
        )
    suite = factory()
    _INSTANCES[name] = suite
    return suite


def find_task(suite: Suite, instruction_or_name: str) -> TaskInfo:
    """The suite's task with this name or (normalized) instruction."""
    wanted = normalize_instruction(instruction_or_name)
    for info in suite.tasks():
        if info.name == instruction_or_name or normalize_instruction(info.instruction) == wanted:
            return info
    raise ConfigError(
        f"suite {suite.name!r} has no task named or instructed {instruction_or_name!r}",
        field="task",
        fix="List the suite's tasks with `coral-eval tasks --suite " + suite.name + "`.",
    )
