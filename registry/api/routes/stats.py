"""``GET /stats``: library size against the storage budget (the dashboard shows the same numbers)."""

from __future__ import annotations

from fastapi import APIRouter

from registry import crud
from registry.api.deps import ReadDep, SessionDep, SessionReleasingRoute, SettingsDep
from registry.api.responses import responses
from registry.schemas import BackboneStats, StatsPublic

router = APIRouter(tags=["stats"], route_class=SessionReleasingRoute)


def stats_public(stats: crud.LibraryStats) -> StatsPublic:
    """The API shape of :func:`registry.crud.library_stats` (the dashboard renders the same object)."""
    return StatsPublic(
        expert_count=stats.expert_count,
        yanked_count=stats.yanked_count,
        evaluation_count=stats.evaluation_count,
        total_bytes=stats.total_bytes,
        stored_bytes=stats.stored_bytes,
        budget_bytes=stats.budget_bytes,
        bytes_per_backbone={b.hash: b.total_bytes for b in stats.backbones},
        backbones=[
            BackboneStats(
                hash=b.hash,
                name=b.name,
                expert_count=b.expert_count,
                task_count=b.task_count,
                total_bytes=b.total_bytes,
                median_expert_bytes=b.median_expert_bytes,
                budget_bytes=b.budget_bytes,
                budget_source="backbone" if b.budget_source == "backbone" else "default",
                used_fraction=b.used_fraction,
                experts_that_fit=b.experts_that_fit,
                backbone_size_bytes=b.backbone_size_bytes,
                full_checkpoint_bytes=b.full_checkpoint_bytes,
            )
            for b in stats.backbones
        ],
    )


@router.get("/stats", response_model=StatsPublic, responses=responses(401))
def get_stats(session: SessionDep, settings: SettingsDep, _: ReadDep) -> StatsPublic:
    return stats_public(crud.library_stats(session, default_budget_bytes=settings.storage_budget_bytes))
