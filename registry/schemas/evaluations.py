"""Evaluations: ``EvaluationCreate`` (with the rules a JSON schema cannot state), ``EvaluationPublic``,
``EvaluationList``."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator, model_validator

from registry.schemas.common import BODY_CONFIG, ListPage, WholeNumber

MAX_DETAILS_CHARS = 64 * 1024


class EvaluationCreate(BaseModel):
    """One evaluation run of an expert.

    Rules a JSON schema cannot state, checked by the server (422): `successes` is at most
    `episodes`; `success_rate`, if given, equals `successes / episodes`; `details` stays
    within the size its description gives, once serialized.
    """

    model_config = BODY_CONFIG

    suite: Annotated[str, StringConstraints(min_length=1, max_length=200)]
    task: Annotated[str, StringConstraints(min_length=1, max_length=2000)]
    episodes: Annotated[int, Field(ge=1, le=10**9), WholeNumber]
    successes: Annotated[int, Field(ge=0, le=10**9), WholeNumber] = Field(description="At most `episodes`.")
    success_rate: float | None = Field(
        None, ge=0, le=1, description="Optional, computed by the server; if given it must equal successes / episodes."
    )
    seeds: list[Annotated[int, WholeNumber]] = Field(default_factory=list, max_length=100_000)
    simulator_version: Annotated[str, StringConstraints(max_length=100)] | None = None
    suite_version: Annotated[str, StringConstraints(max_length=100)] | None = None
    details: dict[str, Any] = Field(
        default_factory=dict, description=f"Free-form; at most {MAX_DETAILS_CHARS} characters once serialized to JSON."
    )
    job_id: Annotated[str, StringConstraints(min_length=1, max_length=200, pattern=r"^[\x21-\x7e]+$")] | None = Field(
        None, description="Unique per evaluation run: a retried post with the same job_id returns the first (200)."
    )

    @model_validator(mode="after")
    def _consistent(self) -> EvaluationCreate:
        if self.successes > self.episodes:
            raise ValueError(f"successes ({self.successes}) cannot exceed episodes ({self.episodes})")
        if self.success_rate is not None and not math.isclose(
            self.success_rate, self.successes / self.episodes, abs_tol=1e-9
        ):
            raise ValueError(
                f"success_rate {self.success_rate} disagrees with "
                f"successes/episodes = {self.successes / self.episodes}; leave it out"
            )
        return self

    @field_validator("details")
    @classmethod
    def _small(cls, value: dict[str, Any]) -> dict[str, Any]:
        import json

        if len(json.dumps(value, default=str)) > MAX_DETAILS_CHARS:
            raise ValueError(f"details must serialize to at most {MAX_DETAILS_CHARS} characters")
        return value


class EvaluationPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    expert_id: int
    suite: str
    task: str
    episodes: int
    successes: int
    success_rate: float
    seeds: list[int]
    simulator_version: str | None
    suite_version: str | None
    details: dict[str, Any]
    job_id: str
    uploader: str | None
    created_at: datetime


EvaluationList = ListPage[EvaluationPublic]
