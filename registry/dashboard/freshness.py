"""The change token: what moves whenever the catalog does. The live refresh polls it, and the
dashboard's caches are keyed by it (and by the database, one process may serve several), so a
cached answer is never stale."""

from __future__ import annotations

import hashlib

from sqlalchemy import Engine, case, func, select, true
from sqlalchemy import inspect as sa_inspect
from sqlalchemy.orm import Session

from registry.catalog_cache import read_generation
from registry.models import Backbone, Evaluation, Expert

#: Entries each cache keyed by the change token keeps (a few databases, a few recent tokens).
CACHE_KEEP = 8


def db_key(session: Session) -> str:
    """Caches are per database: one process may serve (or test) several."""
    bind = session.get_bind()
    engine = bind if isinstance(bind, Engine) else bind.engine
    return engine.url.render_as_string(hide_password=True)


def change_token(session: Session) -> str:
    """Moves whenever an expert or evaluation arrives, is yanked or purged, or a budget changes.

    The catalog generation (migration 0006), which the database moves on every write to the
    catalog's tables: one indexed row, where the aggregates below read every expert (at 100,000
    experts a full scan on every poll of every open dashboard). On a schema older than 0006 the
    aggregates: one statement of aggregates (experts: count, maximum id, yanked count, total bytes, so a
    purge followed by an upload that reuses the id still moves it; evaluations: count and
    maximum id) plus the few backbones' budgets: cheap enough to poll every few seconds and
    to compute for every page. The dashboard's caches are keyed by it.
    """
    if _has_generation(session):
        generation = read_generation(session)
        if generation is not None:
            return f"g{generation}"
    experts = select(
        func.count(Expert.id).label("n"),
        func.max(Expert.id).label("last"),
        func.sum(case((Expert.yanked, 1), else_=0)).label("yanked"),
        func.sum(Expert.size_bytes).label("bytes"),
    ).subquery()
    evaluations = select(func.count(Evaluation.id).label("n"), func.max(Evaluation.id).label("last")).subquery()
    # Two one-row aggregates side by side: an intended cross join.
    row = session.execute(select(experts, evaluations).join_from(experts, evaluations, true())).one()
    budgets = session.execute(select(Backbone.hash, Backbone.budget_bytes).order_by(Backbone.hash)).all()
    raw = "/".join(str(v) for v in row) + "|" + ",".join(f"{h}={b}" for h, b in budgets)
    return hashlib.sha256(raw.encode()).hexdigest()[:16]


_GENERATION_TABLES: dict[str, bool] = {}


def _has_generation(session: Session) -> bool:
    """Whether this database has ``catalog_state`` (once found, not asked again by this process)."""
    key = session.connection().engine.url.render_as_string(hide_password=True)
    if not _GENERATION_TABLES.get(key):
        _GENERATION_TABLES[key] = sa_inspect(session.connection()).has_table("catalog_state")
    return _GENERATION_TABLES[key]
