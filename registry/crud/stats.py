"""Library size against storage budget, per backbone and overall (the dashboard and ``GET /stats``)."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import distinct, false, func, select
from sqlalchemy.orm import Session

from registry.models import Backbone, Evaluation, Expert


@dataclass(frozen=True)
class BackboneUsage:
    hash: str
    name: str
    expert_count: int
    task_count: int
    total_bytes: int
    median_expert_bytes: int | None
    budget_bytes: int
    budget_source: str
    backbone_size_bytes: int | None

    @property
    def used_fraction(self) -> float:
        return self.total_bytes / self.budget_bytes if self.budget_bytes else 0.0

    @property
    def experts_that_fit(self) -> int | None:
        if not self.median_expert_bytes:
            return None
        return max(0, (self.budget_bytes - self.total_bytes) // self.median_expert_bytes)

    @property
    def full_checkpoint_bytes(self) -> int | None:
        return None if self.backbone_size_bytes is None else self.backbone_size_bytes * self.task_count


@dataclass(frozen=True)
class LibraryStats:
    expert_count: int
    yanked_count: int
    evaluation_count: int
    total_bytes: int
    stored_bytes: int
    budget_bytes: int
    backbones: list[BackboneUsage]


def backbone_usage(session: Session, *, default_budget_bytes: int) -> list[BackboneUsage]:
    """Per backbone: live experts, their bytes and tasks, the budget in force (the /stats and dashboard numbers)."""
    live = Expert.yanked == false()
    agg = (
        select(
            Expert.backbone_hash.label("hash"),
            func.count(Expert.id).label("n"),
            func.coalesce(func.sum(Expert.size_bytes), 0).label("bytes"),
            func.count(distinct(Expert.normalized_instruction)).label("tasks"),
        )
        .where(live)
        .group_by(Expert.backbone_hash)
        .subquery()
    )
    rows = session.execute(
        select(Backbone, agg.c.n, agg.c.bytes, agg.c.tasks)
        .outerjoin(agg, agg.c.hash == Backbone.hash)
        .order_by(Backbone.name, Backbone.hash)
    ).all()
    out: list[BackboneUsage] = []
    for backbone, n, total, tasks in rows:
        n = int(n or 0)
        median: int | None = None
        if n:
            # The low median in SQL (an index range scan on ix_experts_backbone_hash_yanked), not every size in Python.
            median_size = session.scalar(
                select(Expert.size_bytes)
                .where(live, Expert.backbone_hash == backbone.hash)
                .order_by(Expert.size_bytes)
                .limit(1)
                .offset((n - 1) // 2)
            )
            median = None if median_size is None else int(median_size)
        budget = backbone.budget_bytes if backbone.budget_bytes is not None else default_budget_bytes
        out.append(
            BackboneUsage(
                hash=backbone.hash,
                name=backbone.name,
                expert_count=n,
                task_count=int(tasks or 0),
                total_bytes=int(total or 0),
                median_expert_bytes=median,
                budget_bytes=int(budget),
                budget_source="backbone" if backbone.budget_bytes is not None else "default",
                backbone_size_bytes=backbone.size_bytes,
            )
        )
    return out


def library_stats(session: Session, *, default_budget_bytes: int) -> LibraryStats:
    """Totals over the whole catalog plus :func:`backbone_usage`."""
    expert_count = session.scalar(select(func.count(Expert.id)).where(Expert.yanked == false())) or 0
    yanked_count = session.scalar(select(func.count(Expert.id)).where(Expert.yanked)) or 0
    total = session.scalar(select(func.coalesce(func.sum(Expert.size_bytes), 0)).where(Expert.yanked == false())) or 0
    blobs = select(Expert.sha256, func.max(Expert.size_bytes).label("size")).group_by(Expert.sha256).subquery()
    stored = session.scalar(select(func.coalesce(func.sum(blobs.c.size), 0))) or 0
    evaluations = session.scalar(select(func.count(Evaluation.id))) or 0
    return LibraryStats(
        expert_count=int(expert_count),
        yanked_count=int(yanked_count),
        evaluation_count=int(evaluations),
        total_bytes=int(total),
        stored_bytes=int(stored),
        budget_bytes=default_budget_bytes,
        backbones=backbone_usage(session, default_budget_bytes=default_budget_bytes),
    )
