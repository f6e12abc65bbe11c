"""``GET /healthz``: the process answers and its database does too."""

from __future__ import annotations

from fastapi import APIRouter
from sqlalchemy import text

import registry
from registry.api.deps import SessionDep, SessionReleasingRoute, StoreDep
from registry.schemas import HealthPublic

router = APIRouter(tags=["health"], route_class=SessionReleasingRoute)


@router.get("/healthz", response_model=HealthPublic)
def healthz(session: SessionDep, store: StoreDep) -> HealthPublic:
    session.execute(text("SELECT 1"))
    return HealthPublic(
        status="ok",
        version=registry.__version__,
        database=session.get_bind().dialect.name,
        storage=store.describe(),
    )
