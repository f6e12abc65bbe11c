"""The registry's web dashboard: server-rendered pages at ``/``, ``/experts`` and ``/experts/{id}``.

``registry.app.create_app`` includes :data:`router`. Pages work with JavaScript
off (plain HTML, SVG charts, GET forms); ``static/dashboard.js`` adds live
refresh, tooltips and an instant what-if control. Nothing is fetched from
outside the registry. See ``docs/dashboard.md``.
"""

from __future__ import annotations

from registry.dashboard.routes import router

__all__ = ["router"]
