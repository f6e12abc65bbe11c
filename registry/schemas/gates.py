"""A channel's promotion gate: the policy (``GatePolicyIn``, ``GatePublic``) and its verdict on one
expert (``GateReportPublic`` of ``GateRulePublic``)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from registry.schemas.common import BODY_CONFIG, WholeNumber


class GatePolicyIn(BaseModel):
    """What a promotion to this channel requires (a rule left null is not checked)."""

    model_config = BODY_CONFIG

    suite: Annotated[str, StringConstraints(min_length=1, max_length=200)] | None = Field(
        None, description="The rules read the expert's newest evaluation on this suite (null: on any suite)."
    )
    min_episodes: Annotated[int, Field(ge=1, le=10**9), WholeNumber] | None = None
    min_success_rate: Annotated[float, Field(ge=0, le=1)] | None = None
    min_gain: Annotated[float, Field(ge=-1, le=1)] | None = Field(
        None,
        description="Success rate minus the base's (the evaluation's details), and the interval of the "
        "difference at `confidence` must lie above zero.",
    )
    confidence: Annotated[float, Field(ge=0.5, le=0.999)] = 0.95
    require_signature: bool = Field(False, description="A promotion must carry a valid signed approval.")


class GatePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    backbone_hash: str
    name: str
    suite: str | None
    min_episodes: int | None
    min_success_rate: float | None
    min_gain: float | None
    confidence: float
    require_signature: bool
    updated_at: datetime
    updated_by: str | None


class GateRulePublic(BaseModel):
    rule: str
    passed: bool
    detail: str = Field(description="The rule and the numbers it was checked with.")


class GateReportPublic(BaseModel):
    passed: bool
    backbone_hash: str
    channel: str
    expert_id: int
    evaluation_id: int | None = Field(description="The evaluation the rules read; null if none was needed or found.")
    rules: list[GateRulePublic]
    summary: str
