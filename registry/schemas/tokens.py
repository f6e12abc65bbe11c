"""API tokens: ``TokenCreate``, ``TokenPublic``, ``TokenCreated`` (the secret, once), ``TokenList``."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, field_validator

from registry.schemas.common import BODY_CONFIG, NAME_RE, ListPage

Scope = Literal["read", "write", "admin"]


class TokenCreate(BaseModel):
    model_config = BODY_CONFIG

    name: Annotated[str, StringConstraints(pattern=NAME_RE.pattern)]
    scope: Scope = "read"


class TokenPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    name: str
    scopes: list[str]
    created_at: datetime
    revoked: bool
    revoked_at: datetime | None

    @field_validator("scopes", mode="before")
    @classmethod
    def _split(cls, value: Any) -> Any:
        return value.split() if isinstance(value, str) else value


class TokenCreated(TokenPublic):
    token: str = Field(description="The secret, shown once; only its sha256 is stored.")


TokenList = ListPage[TokenPublic]
