"""The library's numbers (``GET /stats``): ``StatsPublic`` and one ``BackboneStats`` per backbone."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class BackboneStats(BaseModel):
    hash: str
    name: str
    expert_count: int
    task_count: int = Field(description="Distinct normalized instructions with a live expert.")
    total_bytes: int
    median_expert_bytes: int | None
    budget_bytes: int
    budget_source: Literal["backbone", "default"]
    used_fraction: float
    experts_that_fit: int | None = Field(description="How many more experts of the median size fit the budget.")
    backbone_size_bytes: int | None
    full_checkpoint_bytes: int | None = Field(
        description="backbone size x tasks: the same library as full checkpoints."
    )


class StatsPublic(BaseModel):
    expert_count: int
    yanked_count: int
    evaluation_count: int
    total_bytes: int = Field(description="Sum of the sizes of live (not yanked) experts.")
    stored_bytes: int = Field(description="Bytes in the blob store: distinct files, yanked ones included.")
    budget_bytes: int = Field(description="The registry's default storage budget per backbone.")
    bytes_per_backbone: dict[str, int]
    backbones: list[BackboneStats]
