"""One router per resource; :func:`build_api_router` bundles them under ``/api/v1``."""

from __future__ import annotations

from fastapi import APIRouter

from registry.api.routes import backbones, channels, evaluations, experts, health, stats, tokens


def build_api_router() -> APIRouter:
    router = APIRouter()
    for module in (health, backbones, experts, evaluations, stats, tokens, channels):
        router.include_router(module.router)
    return router
