"""The overview page's reads: library size and budget per backbone.

The numbers come from ``crud.library_stats``, the function behind ``GET /api/v1/stats``; added
here is only what no API route needs: the upload series of the size chart and the budget what-if
(which experts a robot with a given budget keeps), both memoized per change token. Nothing loads a
whole table into Python: above ``MAX_POINTS`` uploads the database buckets the series, and the
what-if reads one row per live expert in the shape the budget rule reads.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

from cachetools import LRUCache
from sqlalchemy import ColumnElement, Integer, case, cast, false, func, select
from sqlalchemy.orm import Session

from manager.selection import select_for_budget
from registry import crud
from registry.dashboard.charts import MAX_POINTS, Step, bucket_edges, library_size_chart
from registry.dashboard.freshness import CACHE_KEEP, change_token, db_key
from registry.dashboard.views import BackboneView, Overview, WhatIf, WhatIfRow, budget_text, parse_budget
from registry.models import Backbone, Expert


def epoch_seconds(session: Session, column: Any) -> ColumnElement[Any]:
    """Seconds since 1970 of a UTC datetime column, computed by the database (no per-row parsing in Python).

    SQLite stores ``UTCDateTime`` as naive UTC text, which ``julianday`` reads; PostgreSQL has ``extract``.
    """
    if session.get_bind().dialect.name == "sqlite":
        return (func.julianday(column) - 2440587.5) * 86400.0
    return func.extract("epoch", column)


def _int_floor(session: Session, value: ColumnElement[Any]) -> ColumnElement[int]:
    # CAST truncates on SQLite (exact floor for the non-negative values here); PostgreSQL's CAST rounds.
    if session.get_bind().dialect.name == "sqlite":
        return cast(value, Integer)
    return cast(func.floor(value), Integer)


# =========================================================================== library size
def upload_steps(
    session: Session, *, backbone_hash: str, expert_count: int, max_points: int = MAX_POINTS
) -> list[Step]:
    """The size chart's steps for one backbone's live experts, oldest first.

    Up to ``max_points`` uploads: one row per upload. Above that the database groups them into
    equal time buckets (the same edges as :func:`charts.steps_from_uploads`), so a library of
    10,000 experts sends the page at most ``max_points`` rows.
    """
    live = (Expert.backbone_hash == backbone_hash, Expert.yanked == false())
    if expert_count <= max_points:
        rows = session.execute(
            select(Expert.created_at, Expert.size_bytes).where(*live).order_by(Expert.created_at, Expert.id)
        )
        return [Step(created, int(size), 1) for created, size in rows]
    first, last = session.execute(select(func.min(Expert.created_at), func.max(Expert.created_at)).where(*live)).one()
    if first is None or last is None:
        return []
    ep = epoch_seconds(session, Expert.created_at)
    start, width = bucket_edges(first.timestamp(), last.timestamp(), max_points)
    raw = _int_floor(session, (ep - start) / width)
    bucket = case((raw > max_points - 1, max_points - 1), else_=raw).label("bucket")
    stmt = (
        select(bucket, func.max(ep), func.sum(Expert.size_bytes), func.count(Expert.id))
        .where(*live)
        .group_by(bucket)
        .order_by(bucket)
    )
    return [
        Step(datetime.fromtimestamp(float(end), tz=timezone.utc), int(total), int(n))
        for _, end, total, n in session.execute(stmt)
    ]


@dataclass(frozen=True)
class OverviewData:
    """What the overview reads from the database; unchanged while the change token stands."""

    stats: crud.LibraryStats
    backbone_meta: dict[str, tuple[str | None, int | None]]
    steps: dict[str, list[Step]]


_OVERVIEW: LRUCache[tuple[str, int, str], OverviewData] = LRUCache(maxsize=CACHE_KEEP)
_OVERVIEW_LOCK = threading.Lock()


def overview_data(session: Session, *, default_budget_bytes: int, token: str | None = None) -> OverviewData:
    """``crud.library_stats`` (the ``/stats`` numbers) and the charts' steps, memoized per change token.

    Dashboards are reloaded far more often than experts arrive; the token moves with every
    upload, yank, purge, evaluation and budget change, so a cached answer is never stale.
    """
    token = token or change_token(session)
    key = (db_key(session), default_budget_bytes, token)
    with _OVERVIEW_LOCK:
        cached = _OVERVIEW.get(key)
    if cached is not None:
        return cached
    stats = crud.library_stats(session, default_budget_bytes=default_budget_bytes)
    meta = {b.hash: (b.architecture, b.param_count) for b in session.scalars(select(Backbone))}
    steps = {u.hash: upload_steps(session, backbone_hash=u.hash, expert_count=u.expert_count) for u in stats.backbones}
    data = OverviewData(stats=stats, backbone_meta=meta, steps=steps)
    with _OVERVIEW_LOCK:
        _OVERVIEW[key] = data
    return data


def overview(
    session: Session,
    *,
    default_budget_bytes: int,
    whatif: tuple[str, str] | None = None,
    token: str | None = None,
) -> Overview:
    """Every backbone's card; ``whatif`` = (backbone hash, budget text) answers a no-JS what-if form."""
    data = overview_data(session, default_budget_bytes=default_budget_bytes, token=token)
    cards: list[BackboneView] = []
    for u in data.stats.backbones:
        architecture, param_count = data.backbone_meta.get(u.hash, (None, None))
        w: WhatIf | None = None
        w_err: str | None = None
        w_text = ""
        w_bytes: int | None = None
        if whatif and whatif[0] == u.hash:
            w_text = whatif[1]
            try:
                w_bytes = parse_budget(w_text)
                w = what_if(session, backbone_hash=u.hash, budget_bytes=w_bytes, token=token)
            except ValueError as exc:
                w_err = str(exc)
        chart = library_size_chart(
            data.steps[u.hash],
            budget_bytes=u.budget_bytes,
            whatif_bytes=w_bytes,
            chart_id=f"size-chart-{u.hash[:12]}",
        )
        cards.append(
            BackboneView(
                usage=u,
                architecture=architecture,
                param_count=param_count,
                chart=chart,
                whatif=w,
                whatif_error=w_err,
                whatif_text=w_text,
            )
        )
    return Overview(stats=data.stats, backbones=tuple(cards))


# =========================================================================== budget what-if
#: Each task's best expert, per (backbone, change token): dragging the slider asks again and again
#: of an unchanged catalog, so the 10,000-row read and the grouping happen once per change.
_BEST: LRUCache[tuple[str, str, str], list[dict[str, Any]]] = LRUCache(maxsize=CACHE_KEEP)
_BEST_LOCK = threading.Lock()


def whatif_candidates(session: Session, *, backbone_hash: str) -> list[dict[str, Any]]:
    """The live experts of a backbone in the shape ``select_for_budget`` reads (API field names).

    ``task_instruction`` carries the normalized form (normalizing it again is a no-op, so
    the rule groups tasks exactly as on the robot) and ``created_at`` epoch seconds
    computed by the database: 10,000 rows then cost no per-row string or date parsing.
    """
    stmt = select(
        Expert.id,
        Expert.normalized_instruction,
        Expert.size_bytes,
        Expert.success_rate,
        epoch_seconds(session, Expert.created_at),
    ).where(Expert.backbone_hash == backbone_hash, Expert.yanked == false())
    return [
        {
            "id": i,
            "task_instruction": task,
            "size_bytes": size,
            "success_rate": rate,
            "created_at": float(created),
            "yanked": False,
        }
        for i, task, size, rate, created in session.execute(stmt)
    ]


def best_per_task(session: Session, *, backbone_hash: str, token: str | None = None) -> list[dict[str, Any]]:
    """What a robot with unlimited room keeps: each task's best expert, best first (cached per change).

    The rule only ever keeps a task's best expert and walks them in this order, so
    ``select_for_budget(best, B) == select_for_budget(all, B)`` for every budget B;
    ``tests/dashboard`` checks the what-if answers against the rule on the full API list.
    """
    key = (db_key(session), backbone_hash, token or change_token(session))
    with _BEST_LOCK:
        hit = _BEST.get(key)
    if hit is not None:
        return hit
    candidates = whatif_candidates(session, backbone_hash=backbone_hash)
    best = [dict(c) for c in select_for_budget(candidates, sum(int(c["size_bytes"]) for c in candidates) + 1)]
    with _BEST_LOCK:
        _BEST[key] = best
    return best


#: The what-if lists show at most this many experts each (the counts cover all of them).
WHATIF_SHOWN = 50


def what_if(session: Session, *, backbone_hash: str, budget_bytes: int, token: str | None = None) -> WhatIf:
    """Which experts a robot with ``budget_bytes`` would keep, and the best ones that would not fit."""
    crud.get_backbone(session, hash=backbone_hash)
    everything = best_per_task(session, backbone_hash=backbone_hash, token=token)
    chosen = select_for_budget(everything, budget_bytes)
    chosen_ids = {int(c["id"]) for c in chosen}
    left_out = [c for c in everything if int(c["id"]) not in chosen_ids]
    shown = [int(c["id"]) for c in (*chosen[:WHATIF_SHOWN], *left_out[:WHATIF_SHOWN])]
    info = (
        {
            i: (text, version)
            for i, text, version in session.execute(
                select(Expert.id, Expert.task_instruction, Expert.version).where(Expert.id.in_(shown))
            )
        }
        if shown
        else {}
    )

    def row(c: Any) -> WhatIfRow:
        text, version = info.get(int(c["id"]), (str(c["task_instruction"]), 0))
        return WhatIfRow(
            id=int(c["id"]),
            instruction=text,
            size_bytes=int(c["size_bytes"]),
            success_rate=c.get("success_rate"),
            version=int(version),
        )

    return WhatIf(
        backbone_hash=backbone_hash,
        budget_bytes=budget_bytes,
        budget_text=budget_text(budget_bytes),
        tasks_total=len(everything),
        bytes_total=sum(int(c["size_bytes"]) for c in everything),
        selected=tuple(row(c) for c in chosen[:WHATIF_SHOWN]),
        left_out=tuple(row(c) for c in left_out[:WHATIF_SHOWN]),
        tasks_fit=len(chosen),
        bytes_used=sum(int(c["size_bytes"]) for c in chosen),
        selected_ids=tuple(int(c["id"]) for c in chosen),
        left_out_ids=tuple(int(c["id"]) for c in left_out),
    )
