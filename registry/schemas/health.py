"""``GET /healthz``'s answer: ``HealthPublic``."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class HealthPublic(BaseModel):
    status: Literal["ok"]
    version: str
    database: str
    storage: str
