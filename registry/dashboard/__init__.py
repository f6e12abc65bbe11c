"""The registry's web dashboard: server-rendered pages at ``/``, ``/experts``, ``/experts/{id}`` and ``/channels``.

``registry.app.create_app`` includes :data:`router`. Pages work with JavaScript
off (plain HTML, SVG charts, GET forms); ``static/dashboard.js`` adds live
refresh, tooltips and an instant what-if control. Nothing is fetched from
outside the registry. See ``docs/dashboard.md``.
"""

from __future__ import annotations

from registry.dashboard.channels import router as channels_router
from registry.dashboard.routes import router

# /channels (release channels) lives in its own module; one router is what create_app includes.
router.include_router(channels_router)

__all__ = ["router"]
