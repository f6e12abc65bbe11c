"""The experts table's reads: one page, filtered and sorted in the database, and the backbone filter's choices.

Filters come from ``crud.expert_conditions``, the same WHERE clauses as ``GET /api/v1/experts``.
A page is one indexed, ordered, offset page of at most 200 rows plus a count; the base success of
the rows on the page is a second query over those ids only, unless the sort itself needs it for
every row.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import ColumnElement, case, func, select
from sqlalchemy.orm import Session, aliased

from registry import crud
from registry.dashboard.base_success import base_success_for, base_success_sql
from registry.dashboard.views import ExpertRow, TablePage, TableState
from registry.models import Backbone, Evaluation, Expert


def _latest_evaluation_ids() -> Any:
    return (
        select(Evaluation.expert_id.label("expert_id"), func.max(Evaluation.id).label("eval_id"))
        .group_by(Evaluation.expert_id)
        .subquery("latest_eval")
    )


_ROW_COLUMNS = (
    Expert.id,
    Expert.name,
    Expert.task_instruction,
    Expert.backbone_hash,
    Backbone.name.label("backbone_name"),
    Expert.rank,
    Expert.size_bytes,
    Expert.version,
    Expert.success_rate,
    Expert.yanked,
    Expert.created_at,
)


def _order(expr: ColumnElement[Any], descending: bool) -> list[ColumnElement[Any]]:
    """Missing values (never evaluated, no base known) last in both directions, then a stable tie-break."""
    nulls_last = case((expr.is_(None), 1), else_=0)
    return [nulls_last, expr.desc() if descending else expr.asc()]


def experts_page(session: Session, *, state: TableState) -> TablePage:
    """One page of the experts table, sorted and filtered in the database."""
    filters = crud.ExpertFilters(
        backbone_hash=state.backbone or None,
        q=state.q or None,
        min_success_rate=state.min_success,
        include_yanked=state.include_yanked,
    )
    conds = crud.expert_conditions(filters)
    total = session.scalar(select(func.count(Expert.id)).where(*conds)) or 0
    desc = state.order == "desc"
    needs_base = state.sort in ("base", "gain")

    stmt: Any = select(*_ROW_COLUMNS).join(Backbone, Backbone.hash == Expert.backbone_hash).where(*conds)
    base_col: ColumnElement[Any] | None = None
    if needs_base:
        latest = _latest_evaluation_ids()
        ev = aliased(Evaluation)
        base_col = base_success_sql(session, ev)
        stmt = (
            stmt.add_columns(base_col.label("base"))
            .outerjoin(latest, latest.c.expert_id == Expert.id)
            .outerjoin(ev, ev.id == latest.c.eval_id)
        )
    sort_expr: dict[str, Any] = {
        "instruction": Expert.normalized_instruction,
        "backbone": Backbone.name,
        "rank": Expert.rank,
        "size": Expert.size_bytes,
        "version": Expert.version,
        "success": Expert.success_rate,
        "created": Expert.created_at,
    }
    if base_col is not None:
        sort_expr["base"] = base_col
        sort_expr["gain"] = Expert.success_rate - base_col
    order = (
        _order(sort_expr[state.sort], desc)
        if state.sort in ("success", "base", "gain")
        else [sort_expr[state.sort].desc() if desc else sort_expr[state.sort].asc()]
    )
    order.append(Expert.id.desc() if desc else Expert.id.asc())
    page_rows = session.execute(stmt.order_by(*order).limit(state.per_page).offset(state.offset)).all()

    if needs_base:
        bases = {r.id: (None if r.base is None else float(r.base)) for r in page_rows}
    else:
        bases = base_success_for(session, expert_ids=[r.id for r in page_rows])
    rows = tuple(
        ExpertRow(
            id=r.id,
            name=r.name,
            task_instruction=r.task_instruction,
            backbone_hash=r.backbone_hash,
            backbone_name=r.backbone_name,
            rank=r.rank,
            size_bytes=int(r.size_bytes),
            version=r.version,
            success_rate=r.success_rate,
            base_success_rate=bases.get(r.id),
            yanked=bool(r.yanked),
            created_at=r.created_at,
        )
        for r in page_rows
    )
    return TablePage(rows=rows, total=int(total), state=state)


def backbone_choices(session: Session) -> list[Backbone]:
    return list(session.scalars(select(Backbone).order_by(Backbone.name, Backbone.hash)))
