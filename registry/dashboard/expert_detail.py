"""The expert page's reads: the expert, its evaluations oldest first (``crud.list_evaluations``) with
the base success each records, other versions of its task, and the evaluation history chart."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from registry import crud
from registry.dashboard.base_success import base_success_of
from registry.dashboard.charts import EvalPoint, evaluation_chart
from registry.models import Backbone, Expert


@dataclass(frozen=True)
class EvaluationRow:
    created_at: datetime
    suite: str
    task: str
    episodes: int
    successes: int
    success_rate: float
    base_success_rate: float | None
    simulator_version: str | None
    suite_version: str | None
    job_id: str


@dataclass(frozen=True)
class ExpertDetail:
    expert: Expert
    backbone_name: str
    evaluations: tuple[EvaluationRow, ...]
    siblings: tuple[Expert, ...]

    @property
    def latest(self) -> EvaluationRow | None:
        return self.evaluations[-1] if self.evaluations else None

    @property
    def base_success_rate(self) -> float | None:
        for ev in reversed(self.evaluations):
            if ev.base_success_rate is not None:
                return ev.base_success_rate
        return None


#: The expert page charts at most this many of the newest evaluations.
MAX_EVALUATIONS = 500


def expert_detail(session: Session, *, expert_id: int) -> ExpertDetail:
    """An expert, its evaluations oldest first (``crud.list_evaluations``), other versions of its task."""
    expert = crud.get_expert(session, expert_id=expert_id)
    evals, _, _ = crud.list_evaluations(session, expert_id=expert_id, limit=MAX_EVALUATIONS)
    rows = tuple(
        EvaluationRow(
            created_at=e.created_at,
            suite=e.suite,
            task=e.task,
            episodes=e.episodes,
            successes=e.successes,
            success_rate=e.success_rate,
            base_success_rate=base_success_of(e.details),
            simulator_version=e.simulator_version,
            suite_version=e.suite_version,
            job_id=e.job_id,
        )
        for e in reversed(evals)
    )
    siblings = tuple(
        session.scalars(
            select(Expert)
            .where(
                Expert.backbone_hash == expert.backbone_hash,
                Expert.normalized_instruction == expert.normalized_instruction,
                Expert.id != expert.id,
            )
            .order_by(Expert.version.desc())
            .limit(50)
        )
    )
    name = (
        session.scalar(select(Backbone.name).where(Backbone.hash == expert.backbone_hash)) or expert.backbone_hash[:12]
    )
    return ExpertDetail(expert=expert, backbone_name=name, evaluations=rows, siblings=siblings)


def evaluation_history_chart(detail: ExpertDetail) -> Any:
    return evaluation_chart(
        [EvalPoint(e.created_at, e.success_rate, e.episodes, e.successes, e.suite) for e in detail.evaluations],
        base_success_rate=detail.base_success_rate,
        chart_id=f"eval-chart-{detail.expert.id}",
    )
