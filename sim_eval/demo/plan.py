"""What one demo run works on (its sizes, folders and tasks), the tables its steps fill, and its step clock."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sim_eval.demo.config import DemoConfig

if TYPE_CHECKING:
    from sim_eval.stats import Rate


class Timer:
    """Prints how long each step took since the one before, and keeps those times for the summary."""

    def __init__(self, out: Callable[[str], None]) -> None:
        self.out = out
        self.start = time.perf_counter()
        self.marks: dict[str, float] = {}
        self._last = self.start

    def step(self, name: str) -> None:
        now = time.perf_counter()
        self.marks[name] = now - self._last
        self.out(f"[{now - self.start:6.1f}s] {name} done ({now - self._last:.1f}s)")
        self._last = now

    @property
    def total(self) -> float:
        return time.perf_counter() - self.start


@dataclass(frozen=True)
class Plan:
    """What one demo run works on: its sizes, folders and the tasks of each family."""

    cfg: DemoConfig
    root: Path
    work: Path
    suites: dict[str, Any]
    tasks: dict[str, list[str]]


def make_plan(data_dir: Path | None, cfg: DemoConfig) -> Plan:
    from sim_eval.suites import get_suite

    root = Path(data_dir) if data_dir else Path(tempfile.mkdtemp(prefix="coral-demo-"))
    root.mkdir(parents=True, exist_ok=True)
    work = root / "sim"
    work.mkdir(parents=True, exist_ok=True)
    suites = {f: get_suite(f) for f in cfg.families}
    tasks = {f: [t.name for t in s.tasks()][: cfg.tasks_per_family or None] for f, s in suites.items()}
    return Plan(cfg, root, work, suites, tasks)


#: family -> approach -> training seed -> what :func:`sim_eval.comparison.train_approach` returned.
Trained = dict[str, dict[str, dict[int, dict[str, Any]]]]
#: family -> approach -> training seed -> task -> its success rate.
Outcomes = dict[str, dict[str, dict[int, dict[str, "Rate"]]]]
