"""The dashboard's reads. The overview's numbers come from ``crud.backbone_usage``, the
function behind ``GET /api/v1/stats``; filters come from ``crud.expert_conditions``,
the same WHERE clauses as ``GET /api/v1/experts``. What is added here is only
what no API route needs: one page of the table with its sort, the upload series
of the chart, the what-if candidates and a change token.

Nothing here loads a whole table into Python for a page: the table is one
indexed, ordered, offset page of at most 200 rows plus a count; the base
success of the rows on the page is a second query over those ids only, unless
the sort itself needs it for every row.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

from cachetools import LRUCache
from sqlalchemy import (
    ColumnElement,
    Engine,
    Float,
    Integer,
    case,
    cast,
    false,
    func,
    literal,
    null,
    select,
    true,
    type_coerce,
)
from sqlalchemy import inspect as sa_inspect
from sqlalchemy.orm import Session, aliased

from manager.selection import select_for_budget
from registry import crud
from registry.catalog_cache import read_generation
from registry.dashboard.charts import MAX_POINTS, EvalPoint, Step, bucket_edges, evaluation_chart, library_size_chart
from registry.dashboard.views import (
    BackboneView,
    ExpertRow,
    Overview,
    TablePage,
    TableState,
    WhatIf,
    WhatIfRow,
    budget_text,
    parse_budget,
)
from registry.models import Backbone, Evaluation, Expert

#: Where an evaluation says how the base model (no expert) did on the same task, first match wins.
#: sim_eval posts ``details.base_success_rate``; the others are accepted spellings from other farms.
BASE_SUCCESS_KEYS = ("base_success_rate", "base_success", "baseline_success_rate")


def base_success_of(details: dict[str, Any] | None) -> float | None:
    """The base model's success rate recorded in one evaluation's details, if any."""
    if not isinstance(details, dict):
        return None
    # The same rule as the SQL of _base_expr (the table sorts by it): the first key holding a JSON number.
    for key in BASE_SUCCESS_KEYS:
        value = details.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    return None


# =========================================================================== overview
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


def upload_steps(session: Session, *, backbone_hash: str, expert_count: int, max_points: int = MAX_POINTS) -> list[Step]:
    """The size chart's steps for one backbone's live experts, oldest first.

    Up to ``max_points`` uploads: one row per upload. Above that the database groups them into
    equal time buckets (the same edges as :func:`charts.steps_from_uploads`), so a library of
    10,000 experts sends the page at most ``max_points`` rows.
    """
    live = (Expert.backbone_hash == backbone_hash, Expert.yanked == false())
    if expert_count <= max_points:
        rows = session.execute(select(Expert.created_at, Expert.size_bytes).where(*live).order_by(Expert.created_at, Expert.id))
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


_CACHE_KEEP = 8
_OVERVIEW: LRUCache[tuple[str, int, str], OverviewData] = LRUCache(maxsize=_CACHE_KEEP)
_OVERVIEW_LOCK = threading.Lock()


def _db_key(session: Session) -> str:
    """Caches are per database: one process may serve (or test) several."""
    bind = session.get_bind()
    engine = bind if isinstance(bind, Engine) else bind.engine
    return engine.url.render_as_string(hide_password=True)


def overview_data(session: Session, *, default_budget_bytes: int, token: str | None = None) -> OverviewData:
    """``crud.library_stats`` (the ``/stats`` numbers) and the charts' steps, memoized per change token.

    Dashboards are reloaded far more often than experts arrive; the token moves with every
    upload, yank, purge, evaluation and budget change, so a cached answer is never stale.
    """
    token = token or change_token(session)
    key = (_db_key(session), default_budget_bytes, token)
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


# =========================================================================== what-if
#: Each task's best expert, per (backbone, change token): dragging the slider asks again and again
#: of an unchanged catalog, so the 10,000-row read and the grouping happen once per change.
_BEST: LRUCache[tuple[str, str, str], list[dict[str, Any]]] = LRUCache(maxsize=_CACHE_KEEP)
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
        {"id": i, "task_instruction": task, "size_bytes": size, "success_rate": rate, "created_at": float(created), "yanked": False}
        for i, task, size, rate, created in session.execute(stmt)
    ]


def best_per_task(session: Session, *, backbone_hash: str, token: str | None = None) -> list[dict[str, Any]]:
    """What a robot with unlimited room keeps: each task's best expert, best first (cached per change).

    The rule only ever keeps a task's best expert and walks them in this order, so
    ``select_for_budget(best, B) == select_for_budget(all, B)`` for every budget B;
    ``tests/dashboard`` checks the what-if answers against the rule on the full API list.
    """
    key = (_db_key(session), backbone_hash, token or change_token(session))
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
    info = {
        i: (text, version)
        for i, text, version in session.execute(
            select(Expert.id, Expert.task_instruction, Expert.version).where(Expert.id.in_(shown))
        )
    } if shown else {}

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


# =========================================================================== experts table
def _latest_evaluation_ids() -> Any:
    return (
        select(Evaluation.expert_id.label("expert_id"), func.max(Evaluation.id).label("eval_id"))
        .group_by(Evaluation.expert_id)
        .subquery("latest_eval")
    )


def _base_expr(session: Session, ev: Any) -> ColumnElement[Any]:
    """SQL for :func:`base_success_of`: the first of ``BASE_SUCCESS_KEYS`` that holds a JSON number.

    Checking the JSON type first keeps a malformed value (a string, a bool) from failing
    the cast on PostgreSQL; it then sorts as unknown, as it shows.
    """
    exprs: list[ColumnElement[Any]] = []
    for key in BASE_SUCCESS_KEYS:
        if session.get_bind().dialect.name == "sqlite":
            path = f'$."{key}"'
            value: ColumnElement[Any] = type_coerce(func.json_extract(ev.details, path), Float)
            is_number: ColumnElement[bool] = func.json_type(ev.details, path).in_(("real", "integer"))
        else:
            value = cast(ev.details.op("->>")(literal(key)), Float)
            is_number = func.json_typeof(ev.details.op("->")(literal(key))) == "number"
        exprs.append(case((is_number, value), else_=null()))
    return func.coalesce(*exprs) if len(exprs) > 1 else exprs[0]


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
        base_col = _base_expr(session, ev)
        stmt = stmt.add_columns(base_col.label("base")).outerjoin(latest, latest.c.expert_id == Expert.id).outerjoin(
            ev, ev.id == latest.c.eval_id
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
    order = _order(sort_expr[state.sort], desc) if state.sort in ("success", "base", "gain") else [
        sort_expr[state.sort].desc() if desc else sort_expr[state.sort].asc()
    ]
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


def base_success_for(session: Session, *, expert_ids: Sequence[int]) -> dict[int, float | None]:
    """Base success from the latest evaluation of each of a page's experts."""
    if not expert_ids:
        return {}
    latest = (
        select(func.max(Evaluation.id))
        .where(Evaluation.expert_id.in_(list(expert_ids)))
        .group_by(Evaluation.expert_id)
    )
    rows = session.execute(select(Evaluation.expert_id, Evaluation.details).where(Evaluation.id.in_(latest)))
    return {expert_id: base_success_of(details) for expert_id, details in rows}


def backbone_choices(session: Session) -> list[Backbone]:
    return list(session.scalars(select(Backbone).order_by(Backbone.name, Backbone.hash)))


# =========================================================================== expert page
@dataclass(frozen=True)
class EvaluationRow:
    created_at: datetime
    suite: str
    task: str
    episodes: int
    successes: int
    success_rate: float
    base_success_rate: float | None
    simulator_version: str | None
    suite_version: str | None
    job_id: str


@dataclass(frozen=True)
class ExpertDetail:
    expert: Expert
    backbone_name: str
    evaluations: tuple[EvaluationRow, ...]
    siblings: tuple[Expert, ...]

    @property
    def latest(self) -> EvaluationRow | None:
        return self.evaluations[-1] if self.evaluations else None

    @property
    def base_success_rate(self) -> float | None:
        for ev in reversed(self.evaluations):
            if ev.base_success_rate is not None:
                return ev.base_success_rate
        return None


#: The expert page charts at most this many of the newest evaluations.
MAX_EVALUATIONS = 500


def expert_detail(session: Session, *, expert_id: int) -> ExpertDetail:
    """An expert, its evaluations oldest first (``crud.list_evaluations``), other versions of its task."""
    expert = crud.get_expert(session, expert_id=expert_id)
    evals, _, _ = crud.list_evaluations(session, expert_id=expert_id, limit=MAX_EVALUATIONS)
    rows = tuple(
        EvaluationRow(
            created_at=e.created_at,
            suite=e.suite,
            task=e.task,
            episodes=e.episodes,
            successes=e.successes,
            success_rate=e.success_rate,
            base_success_rate=base_success_of(e.details),
            simulator_version=e.simulator_version,
            suite_version=e.suite_version,
            job_id=e.job_id,
        )
        for e in reversed(evals)
    )
    siblings = tuple(
        session.scalars(
            select(Expert)
            .where(
                Expert.backbone_hash == expert.backbone_hash,
                Expert.normalized_instruction == expert.normalized_instruction,
                Expert.id != expert.id,
            )
            .order_by(Expert.version.desc())
            .limit(50)
        )
    )
    name = session.scalar(select(Backbone.name).where(Backbone.hash == expert.backbone_hash)) or expert.backbone_hash[:12]
    return ExpertDetail(expert=expert, backbone_name=name, evaluations=rows, siblings=siblings)


def evaluation_history_chart(detail: ExpertDetail) -> Any:
    return evaluation_chart(
        [EvalPoint(e.created_at, e.success_rate, e.episodes, e.successes, e.suite) for e in detail.evaluations],
        base_success_rate=detail.base_success_rate,
        chart_id=f"eval-chart-{detail.expert.id}",
    )


# =========================================================================== live refresh
def change_token(session: Session) -> str:
    """Moves whenever an expert or evaluation arrives, is yanked or purged, or a budget changes.

    The catalog generation (migration 0006), which the database moves on every write to the
    catalog's tables: one indexed row, where the aggregates below read every expert (at 100,000
    experts a full scan on every poll of every open dashboard). On a schema older than 0006 the
    aggregates: one statement of aggregates (experts: count, maximum id, yanked count, total bytes, so a
    purge followed by an upload that reuses the id still moves it; evaluations: count and
    maximum id) plus the few backbones' budgets: cheap enough to poll every few seconds and
    to compute for every page. The caches in this module are keyed by it.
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
