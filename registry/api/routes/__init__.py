"""One router per resource; :data:`api_router` bundles them under ``/api/v1``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from registry.schemas import ErrorPublic


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for the error statuses a route may answer."""
    return {code: {"model": ErrorPublic} for code in codes}


def build_api_router() -> APIRouter:
    from registry.api.routes import backbones, evaluations, experts, health, stats, tokens

    router = APIRouter()
    for module in (health, backbones, experts, evaluations, stats, tokens):
        router.include_router(module.router)
    return router
