"""What an evaluation measured: per-task results, per-expert outcomes, the job report and
the payload posted to the registry (its job id derived from what was evaluated).
"""

from __future__ import annotations

import hashlib
import json
import platform
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sim_eval.episodes import simulator_version
from sim_eval.rollout import EpisodeResult
from sim_eval.suites import Suite, TaskInfo

JOB_ID_PREFIX = "coral-eval-v1"
MAX_DETAIL_EPISODES = 2000  # per-episode outcomes kept in details (the registry bounds details at 64 KB)


def job_id(expert_sha256: str, suite: str, suite_version: str, seeds: Sequence[int]) -> str:
    """Deterministic: the same expert bytes on the same suite version and seeds is the same job."""
    key = json.dumps([expert_sha256, suite, suite_version, [int(s) for s in seeds]], separators=(",", ":"))
    return f"{JOB_ID_PREFIX}-{hashlib.sha256(key.encode()).hexdigest()[:40]}"


@dataclass
class TaskResult:
    task: str
    episodes: int
    successes: int
    seeds: list[int]
    outcomes: list[bool]
    steps: list[int]

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes

    @classmethod
    def from_episodes(cls, task: str, episodes: Sequence[EpisodeResult]) -> TaskResult:
        return cls(
            task=task,
            episodes=len(episodes),
            successes=sum(e.success for e in episodes),
            seeds=[e.seed for e in episodes],
            outcomes=[e.success for e in episodes],
            steps=[e.steps for e in episodes],
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "success_rate": self.success_rate}


@dataclass
class ExpertOutcome:
    expert_id: int
    instruction: str
    task: str | None
    result: TaskResult | None = None
    payload: dict[str, Any] | None = None
    status: str = "pending"  # posted | duplicate | queued | skipped | failed
    message: str = ""
    routing: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "expert_id": self.expert_id,
            "instruction": self.instruction,
            "task": self.task,
            "result": self.result.to_dict() if self.result else None,
            "status": self.status,
            "message": self.message,
            "routing": self.routing,
            "job_id": (self.payload or {}).get("job_id"),
        }


@dataclass
class JobReport:
    config: dict[str, Any]
    base: dict[str, TaskResult] = field(default_factory=dict)
    experts: list[ExpertOutcome] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(e.status in ("posted", "duplicate", "queued", "skipped") for e in self.experts)

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": self.config,
            "base": {t: r.to_dict() for t, r in self.base.items()},
            "experts": [e.to_dict() for e in self.experts],
            "seconds": self.seconds,
        }


def build_payload(
    *,
    suite: Suite,
    task: TaskInfo,
    result: TaskResult,
    expert: dict[str, Any],
    base: TaskResult | None,
    routing: dict[str, Any],
    execute: int,
    backbone: str,
) -> dict[str, Any]:
    """The body of ``POST /experts/{id}/evaluations`` (the registry's EvaluationCreate)."""
    import mujoco

    details: dict[str, Any] = {
        "mujoco_version": mujoco.__version__,
        "suite_version": suite.version,
        "instruction": task.instruction,
        "expert_sha256": expert["sha256"],
        "backbone_hash": backbone,
        "max_steps": task.max_steps,
        "execute_horizon": execute,
        "routing": routing,
        "python": platform.python_version(),
    }
    if len(result.outcomes) <= MAX_DETAIL_EPISODES:
        details["outcomes"] = [int(o) for o in result.outcomes]
        details["episode_steps"] = result.steps
    if base is not None:
        details.update(
            base_episodes=base.episodes,
            base_successes=base.successes,
            base_success_rate=base.success_rate,
            gain=result.success_rate - base.success_rate,
        )
    return {
        "suite": suite.name,
        "task": task.name,
        "episodes": result.episodes,
        "successes": result.successes,
        "success_rate": result.success_rate,
        "seeds": result.seeds,
        "simulator_version": simulator_version(),
        "suite_version": suite.version,
        "details": details,
        "job_id": job_id(expert["sha256"], suite.name, suite.version, result.seeds),
    }


def mean_rate(results: dict[str, TaskResult]) -> float:
    return float(np.mean([r.success_rate for r in results.values()])) if results else float("nan")
