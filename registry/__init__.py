"""The CORAL registry service: catalog (SQLAlchemy + Alembic), content-addressed blobs, REST API.

``create_app(settings)`` in :mod:`registry.app` builds the FastAPI app; ``coral``
(:mod:`registry.cli`) serves it and administers it.
"""

from __future__ import annotations

__version__ = "0.1.0"
