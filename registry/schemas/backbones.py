"""Backbones: ``BackboneCreate``, ``BackboneBudgetUpdate``, ``BackbonePublic``, ``BackboneList``."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from registry.schemas.common import BODY_CONFIG, Count, ListPage, Sha256

#: A backbone's display name: no whitespace at either end, so what is stored is what was sent.
BACKBONE_NAME_PATTERN = r"^\S(?:[\s\S]*\S)?$"


class BackboneCreate(BaseModel):
    model_config = BODY_CONFIG

    hash: Sha256 = Field(description="manager.backbone_hash of the frozen backbone (64 hex).")
    name: Annotated[str, StringConstraints(min_length=1, max_length=200, pattern=BACKBONE_NAME_PATTERN)]
    architecture: Annotated[str, StringConstraints(max_length=200)] | None = None
    param_count: Count | None = None
    size_bytes: Count | None = Field(None, description="Size of a full checkpoint of the backbone.")
    budget_bytes: Count | None = Field(None, description="Storage budget of its expert library; null: the default.")


class BackboneBudgetUpdate(BaseModel):
    model_config = BODY_CONFIG

    budget_bytes: Count | None = Field(..., description="Bytes; null resets to the registry's default budget.")


class BackbonePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    hash: str
    name: str
    architecture: str | None
    param_count: int | None
    size_bytes: int | None
    budget_bytes: int | None
    created_at: datetime


BackboneList = ListPage[BackbonePublic]
