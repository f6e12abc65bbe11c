"""Small keyword-only query functions over the catalog; routes, the CLI and the dashboard share them.

They flush but never commit: the caller owns the transaction (an upload commits
only after its blob is durable). Missing things raise
:class:`manager.errors.NotFoundError`, clashes :class:`~manager.errors.ConflictError`.
"""

from __future__ import annotations

import base64
import binascii
import functools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import ColumnElement, distinct, exists, false, func, literal_column, or_, select
from sqlalchemy.orm import Session, aliased

from manager.errors import ConflictError, NotFoundError
from manager.format import ExpertMetadata
from manager.text import normalize_instruction
from registry.auth import expand_scope, generate_token, hash_token
from registry.errors import RequestError
from registry.models import ApiToken, Backbone, Evaluation, Expert, ExpertTag, utcnow
from registry.schemas import BackboneCreate, EvaluationCreate

DEFAULT_LIMIT = 100
MAX_LIMIT = 1000


# =========================================================================== cursors
def encode_cursor(values: Sequence[Any]) -> str:
    raw = json.dumps([v.isoformat() if isinstance(v, datetime) else v for v in values], separators=(",", ":"))
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode_cursor(cursor: str, kinds: Sequence[str]) -> list[Any]:
    """Inverse of :func:`encode_cursor`; ``kinds`` gives each value's type ('int', 'float', 'str', 'datetime')."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        values = json.loads(raw)
        if not isinstance(values, list) or len(values) != len(kinds):
            raise ValueError("wrong length")
        out: list[Any] = []
        for v, kind in zip(values, kinds, strict=True):
            if kind == "datetime":
                out.append(datetime.fromisoformat(v))
            elif kind == "int":
                if not isinstance(v, int) or isinstance(v, bool):
                    raise ValueError("not an int")
                out.append(v)
            elif kind == "float":
                out.append(float(v))
            else:
                if not isinstance(v, str):
                    raise ValueError("not a str")
                out.append(v)
        return out
    except (ValueError, TypeError, binascii.Error, UnicodeDecodeError):
        raise RequestError(
            "the cursor is not one this registry handed out (or the sort changed)",
            field="cursor",
            fix="Pass the 'next' value of the previous page unchanged, with the same filters and sort.",
        ) from None


def _check_limit(limit: int) -> int:
    if not 1 <= limit <= MAX_LIMIT:
        raise RequestError(f"limit must be 1..{MAX_LIMIT}, got {limit}", field="limit")
    return limit


# =========================================================================== backbones
def get_backbone(session: Session, *, hash: str) -> Backbone:
    backbone = session.get(Backbone, hash)
    if backbone is None:
        raise NotFoundError(
            f"no backbone {hash}",
            field="hash",
            fix="Register it with POST /api/v1/backbones or `coral backbone register`.",
            status_code=404,
        )
    return backbone


def create_backbone(session: Session, *, data: BackboneCreate) -> tuple[Backbone, bool]:
    """Register a backbone; the same record again is a no-op (False), a different one a 409."""
    existing = session.get(Backbone, data.hash)
    if existing is not None:
        for key in ("name", "architecture", "param_count", "size_bytes"):
            given = getattr(data, key)
            if given is not None and given != getattr(existing, key):
                raise ConflictError(
                    f"backbone {data.hash} is already registered with {key}={getattr(existing, key)!r}, not {given!r}",
                    field=key,
                    fix="A backbone's record is fixed by its hash; leave the field out or use the registered value.",
                    status_code=409,
                )
        return existing, False
    backbone = Backbone(**data.model_dump())
    session.add(backbone)
    session.flush()
    return backbone, True


def list_backbones(session: Session, *, limit: int = DEFAULT_LIMIT, cursor: str | None = None) -> tuple[list[Backbone], int, str | None]:
    _check_limit(limit)
    stmt = select(Backbone).order_by(Backbone.hash)
    if cursor:
        (after,) = decode_cursor(cursor, ["str"])
        stmt = stmt.where(Backbone.hash > after)
    rows = list(session.scalars(stmt.limit(limit + 1)))
    count = session.scalar(select(func.count()).select_from(Backbone)) or 0
    nxt = encode_cursor([rows[limit - 1].hash]) if len(rows) > limit else None
    return rows[:limit], count, nxt


def set_backbone_budget(session: Session, *, hash: str, budget_bytes: int | None) -> Backbone:
    backbone = get_backbone(session, hash=hash)
    backbone.budget_bytes = budget_bytes
    session.flush()
    return backbone


# =========================================================================== experts
def get_expert(session: Session, *, expert_id: int) -> Expert:
    expert = session.get(Expert, expert_id)
    if expert is None:
        raise NotFoundError(f"no expert with id {expert_id}", field="expert_id", status_code=404)
    return expert


def find_expert_by_content(session: Session, *, backbone_hash: str, normalized_instruction: str, sha256: str) -> Expert | None:
    return session.scalar(
        select(Expert).where(
            Expert.backbone_hash == backbone_hash,
            Expert.normalized_instruction == normalized_instruction,
            Expert.sha256 == sha256,
        )
    )


def next_version(session: Session, *, backbone_hash: str, normalized_instruction: str) -> int:
    """Versions count every upload for the task, yanked or purged ones included where rows remain."""
    current = session.scalar(
        select(func.max(Expert.version)).where(
            Expert.backbone_hash == backbone_hash, Expert.normalized_instruction == normalized_instruction
        )
    )
    return (current or 0) + 1


def create_expert(
    session: Session,
    *,
    metadata: ExpertMetadata,
    name: str,
    sha256: str,
    size_bytes: int,
    uploader: str | None,
) -> Expert:
    """Insert an expert row with the next version number (the caller retries on a unique clash)."""
    assert metadata.task_instruction and metadata.backbone_hash and metadata.rank and metadata.alpha is not None
    normalized = normalize_instruction(metadata.task_instruction)
    expert = Expert(
        name=name,
        task_instruction=metadata.task_instruction,
        normalized_instruction=normalized,
        backbone_hash=metadata.backbone_hash,
        rank=metadata.rank,
        alpha=float(metadata.alpha),
        scaling=metadata.scaling,
        target_modules=list(metadata.target_modules or ()),
        modules_to_save=list(metadata.modules_to_save),
        dtype=metadata.dtype or "float32",
        size_bytes=size_bytes,
        sha256=sha256,
        format_version=metadata.format_version,
        version=next_version(session, backbone_hash=metadata.backbone_hash, normalized_instruction=normalized),
        tags=list(metadata.tags),
        uploader=uploader,
        yanked=False,
    )
    expert.tag_rows = [
        ExpertTag(tag=t, backbone_hash=metadata.backbone_hash, yanked=False) for t in dict.fromkeys(metadata.tags)
    ]
    session.add(expert)
    session.flush()
    return expert


@dataclass(frozen=True)
class ExpertFilters:
    backbone_hash: str | None = None
    instruction: str | None = None
    q: str | None = None
    tags: tuple[str, ...] = ()
    min_success_rate: float | None = None
    include_yanked: bool = False
    latest: bool = False
    sha256: str | None = None


def _sort_spec(key: str) -> tuple[Any, str]:
    """sort key -> (SQL expression, kind of its cursor value)."""
    specs: dict[str, tuple[Any, str]] = {
        "created_at": (Expert.created_at, "datetime"),
        "name": (Expert.name, "str"),
        "instruction": (Expert.normalized_instruction, "str"),
        "size_bytes": (Expert.size_bytes, "int"),
        "version": (Expert.version, "int"),
        # Never-evaluated experts sort as -1: below every real rate. Written as ix_experts_backbone_success
        # is (a literal -1.0), so the planners read that index in order.
        "success_rate": (func.coalesce(Expert.success_rate, literal_column("-1.0")), "float"),
        "id": (Expert.id, "int"),
    }
    if key not in specs:
        raise RequestError(f"cannot sort by {key!r}; use one of {sorted(specs)} (prefix '-' for descending)", field="sort")
    return specs[key]


def _sort_value(expert: Any, key: str) -> Any:
    if key == "instruction":
        return expert.normalized_instruction
    if key == "success_rate":
        return -1.0 if expert.success_rate is None else expert.success_rate
    value = getattr(expert, key)
    if isinstance(value, datetime) and value.tzinfo is None:
        value = value.replace(tzinfo=timezone.utc)
    return value


def expert_conditions(filters: ExpertFilters) -> list[ColumnElement[bool]]:
    """The WHERE clauses of a filtered expert list (shared by the list, its count and the dashboard)."""
    conds: list[ColumnElement[bool]] = []
    if filters.backbone_hash:
        conds.append(Expert.backbone_hash == filters.backbone_hash.lower())
    if filters.instruction is not None:
        conds.append(Expert.normalized_instruction == normalize_instruction(filters.instruction))
    if filters.q:
        needle = normalize_instruction(filters.q)
        conds.append(
            or_(
                Expert.normalized_instruction.contains(needle, autoescape=True),
                func.lower(Expert.name).contains(filters.q.lower(), autoescape=True),
            )
        )
    for tag in filters.tags:
        # SELECT of a key column, not *: the probe stays inside the primary-key index (expert_id, tag).
        conds.append(select(ExpertTag.tag).where(ExpertTag.expert_id == Expert.id, ExpertTag.tag == tag).exists())
    if filters.min_success_rate is not None:
        conds.append(Expert.success_rate >= filters.min_success_rate)
    if not filters.include_yanked:
        conds.append(Expert.yanked == false())
    if filters.sha256:
        conds.append(Expert.sha256 == filters.sha256.lower())
    if filters.latest:
        conds.append(Expert.version == _newest_version(filters.include_yanked))
    return conds


@functools.cache
def _newest_version(include_yanked: bool) -> Any:
    """The correlated "highest version of this task" subquery, built once (aliasing costs ms per build)."""
    other = aliased(Expert, name="newer")
    newest = select(func.max(other.version)).where(
        other.backbone_hash == Expert.backbone_hash,
        other.normalized_instruction == Expert.normalized_instruction,
    )
    if not include_yanked:
        newest = newest.where(other.yanked == false())
    return newest.scalar_subquery()


def list_experts(
    session: Session,
    *,
    filters: ExpertFilters,
    sort: str = "-created_at",
    limit: int = DEFAULT_LIMIT,
    cursor: str | None = None,
    with_count: bool = True,
) -> tuple[list[Expert], int, str | None]:
    """One page of experts (keyset pagination on (sort key, id)), the total count, and the next cursor."""
    return _list_experts(session, filters=filters, sort=sort, limit=limit, cursor=cursor, with_count=with_count,
                         stmt=select(Expert), scalars=True)


#: The columns of ``ExpertPublic`` (all of ``experts``), for the list route's rows without ORM objects.
EXPERT_COLUMNS = tuple(Expert.__table__.c)


def list_expert_rows(
    session: Session,
    *,
    filters: ExpertFilters,
    sort: str = "-created_at",
    limit: int = DEFAULT_LIMIT,
    cursor: str | None = None,
    count: Callable[[], int] | None = None,
) -> tuple[list[Any], int, str | None]:
    """``list_experts`` as SQLAlchemy Core rows (attribute access by column name; several times cheaper
    than ORM objects for a page of 500). ``count``, when given, replaces the COUNT query (a cached count)."""
    return _list_experts(session, filters=filters, sort=sort, limit=limit, cursor=cursor, with_count=True,
                         stmt=select(*EXPERT_COLUMNS), scalars=False, count=count)


def _list_experts(
    session: Session,
    *,
    filters: ExpertFilters,
    sort: str,
    limit: int,
    cursor: str | None,
    with_count: bool,
    stmt: Any,
    scalars: bool,
    count: Callable[[], int] | None = None,
) -> tuple[list[Any], int, str | None]:
    _check_limit(limit)
    descending = sort.startswith("-")
    key = sort.lstrip("-")
    expr, kind = _sort_spec(key)
    conds = expert_conditions(filters)
    stmt = stmt.where(*conds)
    if cursor:
        value, last_id = decode_cursor(cursor, [kind, "int"])
        # "after (value, last_id)", with the bound on the sort key alone stated separately: the planners
        # take it as an index range and start at the cursor, instead of reading every row before it
        # (an OR of the two terms is no range; measured 30,000 rows deep: 6.9 -> 0.4 ms on SQLite).
        if descending:
            stmt = stmt.where(expr <= value, or_(expr < value, Expert.id < last_id))
        else:
            stmt = stmt.where(expr >= value, or_(expr > value, Expert.id > last_id))
    order = (expr.desc(), Expert.id.desc()) if descending else (expr.asc(), Expert.id.asc())
    page = stmt.order_by(*order).limit(limit + 1)
    rows: list[Any]
    if scalars:
        rows = list(session.scalars(page))
    else:
        # On the session's connection: through Session.execute even Core rows pass the ORM's loading (14% of a
        # 100-row page's CPU, py-spy).
        rows = list(session.connection().execute(page).all())
    if not with_count:
        total = -1
    elif cursor is None and len(rows) <= limit:
        total = len(rows)  # the first page holds every match: no COUNT query (the exact-lookup fast path)
    elif count is not None:
        total = count()
    else:
        total = _count_experts(session, filters, conds)
    nxt = None
    if len(rows) > limit:
        last = rows[limit - 1]
        nxt = encode_cursor([_sort_value(last, key), last.id])
    return rows[:limit], total, nxt


def count_experts(session: Session, *, filters: ExpertFilters) -> int:
    """How many experts ``filters`` match (the ``count`` of a list)."""
    return _count_experts(session, filters, expert_conditions(filters))


def _count_experts(session: Session, filters: ExpertFilters, conds: list[ColumnElement[bool]]) -> int:
    """How many experts match: for tag (+ backbone) filters a range of ix_expert_tags_tag_backbone, else a COUNT."""
    only_tags = filters.tags and not (
        filters.instruction is not None or filters.q or filters.min_success_rate is not None or filters.sha256
        or filters.latest
    )
    if not only_tags:
        return session.scalar(select(func.count(Expert.id)).where(*conds)) or 0
    first, *others = filters.tags
    stmt = select(func.count()).select_from(ExpertTag).where(ExpertTag.tag == first)
    if filters.backbone_hash:
        stmt = stmt.where(ExpertTag.backbone_hash == filters.backbone_hash.lower())
    if not filters.include_yanked:
        stmt = stmt.where(ExpertTag.yanked == false())
    for tag in others:
        also = aliased(ExpertTag)
        stmt = stmt.where(select(also.tag).where(also.expert_id == ExpertTag.expert_id, also.tag == tag).exists())
    return session.scalar(stmt) or 0


def yank_expert(session: Session, *, expert_id: int) -> Expert:
    expert = get_expert(session, expert_id=expert_id)
    if not expert.yanked:
        expert.yanked = True
        expert.yanked_at = utcnow()
        session.flush()
    return expert


def delete_expert(session: Session, *, expert_id: int) -> tuple[Expert, bool]:
    """Delete the row (and its evaluations, tags); True if no other row still uses its blob."""
    expert = get_expert(session, expert_id=expert_id)
    session.delete(expert)
    session.flush()
    still_used = session.scalar(select(exists().where(Expert.sha256 == expert.sha256)))
    return expert, not still_used


def referenced_blobs(session: Session, *, candidates: Sequence[str]) -> set[str]:
    """Which of ``candidates`` (sha256s) some expert row points to."""
    found: set[str] = set()
    for i in range(0, len(candidates), 500):
        chunk = list(candidates[i : i + 500])
        found.update(session.scalars(select(Expert.sha256).where(Expert.sha256.in_(chunk)).distinct()))
    return found


# =========================================================================== evaluations
def find_evaluation_by_job(session: Session, *, job_id: str) -> Evaluation | None:
    return session.scalar(select(Evaluation).where(Evaluation.job_id == job_id))


def same_evaluation(existing: Evaluation, *, expert_id: int, data: EvaluationCreate) -> bool:
    return (
        existing.expert_id == expert_id
        and existing.suite == data.suite
        and existing.task == data.task
        and existing.episodes == data.episodes
        and existing.successes == data.successes
    )


def create_evaluation(
    session: Session, *, expert_id: int, data: EvaluationCreate, job_id: str, uploader: str | None
) -> tuple[Evaluation, bool]:
    """Record an evaluation (False: this job_id was already recorded, the first record is returned)."""
    expert = get_expert(session, expert_id=expert_id)
    existing = find_evaluation_by_job(session, job_id=job_id)
    if existing is not None:
        if not same_evaluation(existing, expert_id=expert_id, data=data):
            raise ConflictError(
                f"job_id {job_id!r} was already recorded with other results (expert {existing.expert_id}, "
                f"{existing.successes}/{existing.episodes} on {existing.suite}/{existing.task})",
                field="job_id",
                fix="Use a new job_id for a new evaluation run; reuse one only to retry the same post.",
                status_code=409,
            )
        return existing, False
    rate = data.successes / data.episodes
    evaluation = Evaluation(
        expert_id=expert_id,
        suite=data.suite,
        task=data.task,
        episodes=data.episodes,
        successes=data.successes,
        success_rate=rate,
        seeds=list(data.seeds),
        simulator_version=data.simulator_version,
        suite_version=data.suite_version,
        details=dict(data.details),
        job_id=job_id,
        uploader=uploader,
    )
    session.add(evaluation)
    # The newest evaluation is the expert's current quality (see models.Expert.success_rate).
    expert.success_rate = rate
    session.flush()
    return evaluation, True


def list_evaluations(
    session: Session, *, expert_id: int, limit: int = DEFAULT_LIMIT, cursor: str | None = None
) -> tuple[list[Evaluation], int, str | None]:
    """An expert's evaluations, newest first."""
    _check_limit(limit)
    get_expert(session, expert_id=expert_id)
    stmt = select(Evaluation).where(Evaluation.expert_id == expert_id)
    if cursor:
        (before,) = decode_cursor(cursor, ["int"])
        stmt = stmt.where(Evaluation.id < before)
    rows = list(session.scalars(stmt.order_by(Evaluation.id.desc()).limit(limit + 1)))
    count = session.scalar(select(func.count(Evaluation.id)).where(Evaluation.expert_id == expert_id)) or 0
    nxt = encode_cursor([rows[limit - 1].id]) if len(rows) > limit else None
    return rows[:limit], count, nxt


# =========================================================================== stats
@dataclass(frozen=True)
class BackboneUsage:
    hash: str
    name: str
    expert_count: int
    task_count: int
    total_bytes: int
    median_expert_bytes: int | None
    budget_bytes: int
    budget_source: str
    backbone_size_bytes: int | None

    @property
    def used_fraction(self) -> float:
        return self.total_bytes / self.budget_bytes if self.budget_bytes else 0.0

    @property
    def experts_that_fit(self) -> int | None:
        if not self.median_expert_bytes:
            return None
        return max(0, (self.budget_bytes - self.total_bytes) // self.median_expert_bytes)

    @property
    def full_checkpoint_bytes(self) -> int | None:
        return None if self.backbone_size_bytes is None else self.backbone_size_bytes * self.task_count


@dataclass(frozen=True)
class LibraryStats:
    expert_count: int
    yanked_count: int
    evaluation_count: int
    total_bytes: int
    stored_bytes: int
    budget_bytes: int
    backbones: list[BackboneUsage]


def backbone_usage(session: Session, *, default_budget_bytes: int) -> list[BackboneUsage]:
    """Per backbone: live experts, their bytes and tasks, the budget in force (the /stats and dashboard numbers)."""
    live = Expert.yanked == false()
    agg = (
        select(
            Expert.backbone_hash.label("hash"),
            func.count(Expert.id).label("n"),
            func.coalesce(func.sum(Expert.size_bytes), 0).label("bytes"),
            func.count(distinct(Expert.normalized_instruction)).label("tasks"),
        )
        .where(live)
        .group_by(Expert.backbone_hash)
        .subquery()
    )
    rows = session.execute(
        select(Backbone, agg.c.n, agg.c.bytes, agg.c.tasks).outerjoin(agg, agg.c.hash == Backbone.hash).order_by(Backbone.name, Backbone.hash)
    ).all()
    out: list[BackboneUsage] = []
    for backbone, n, total, tasks in rows:
        n = int(n or 0)
        median: int | None = None
        if n:
            # The low median in SQL (an index range scan on ix_experts_backbone_hash_yanked), not every size in Python.
            median_size = session.scalar(
                select(Expert.size_bytes)
                .where(live, Expert.backbone_hash == backbone.hash)
                .order_by(Expert.size_bytes)
                .limit(1)
                .offset((n - 1) // 2)
            )
            median = None if median_size is None else int(median_size)
        budget = backbone.budget_bytes if backbone.budget_bytes is not None else default_budget_bytes
        out.append(
            BackboneUsage(
                hash=backbone.hash,
                name=backbone.name,
                expert_count=n,
                task_count=int(tasks or 0),
                total_bytes=int(total or 0),
                median_expert_bytes=median,
                budget_bytes=int(budget),
                budget_source="backbone" if backbone.budget_bytes is not None else "default",
                backbone_size_bytes=backbone.size_bytes,
            )
        )
    return out


def library_stats(session: Session, *, default_budget_bytes: int) -> LibraryStats:
    """Totals over the whole catalog plus :func:`backbone_usage`."""
    expert_count = session.scalar(select(func.count(Expert.id)).where(Expert.yanked == false())) or 0
    yanked_count = session.scalar(select(func.count(Expert.id)).where(Expert.yanked)) or 0
    total = session.scalar(select(func.coalesce(func.sum(Expert.size_bytes), 0)).where(Expert.yanked == false())) or 0
    blobs = select(Expert.sha256, func.max(Expert.size_bytes).label("size")).group_by(Expert.sha256).subquery()
    stored = session.scalar(select(func.coalesce(func.sum(blobs.c.size), 0))) or 0
    evaluations = session.scalar(select(func.count(Evaluation.id))) or 0
    return LibraryStats(
        expert_count=int(expert_count),
        yanked_count=int(yanked_count),
        evaluation_count=int(evaluations),
        total_bytes=int(total),
        stored_bytes=int(stored),
        budget_bytes=default_budget_bytes,
        backbones=backbone_usage(session, default_budget_bytes=default_budget_bytes),
    )


@dataclass(frozen=True)
class SizePoint:
    day: str
    added_bytes: int
    cumulative_bytes: int
    expert_count: int


def size_history(session: Session, *, backbone_hash: str | None = None) -> list[SizePoint]:
    """Cumulative bytes of live experts by upload day (UTC), oldest first: the dashboard's growth chart."""
    stmt = select(Expert.created_at, Expert.size_bytes).where(Expert.yanked == false()).order_by(Expert.created_at)
    if backbone_hash:
        stmt = stmt.where(Expert.backbone_hash == backbone_hash)
    points: list[SizePoint] = []
    total = 0
    for count, (created, size) in enumerate(session.execute(stmt), start=1):
        day = created.astimezone(timezone.utc).date().isoformat()
        total += int(size)
        if points and points[-1].day == day:
            prev = points[-1]
            points[-1] = SizePoint(day, prev.added_bytes + int(size), total, count)
        else:
            points.append(SizePoint(day, int(size), total, count))
    return points


# =========================================================================== tokens
def create_token(session: Session, *, name: str, scope: str) -> tuple[ApiToken, str]:
    """A new token row and its secret (returned once, never stored)."""
    if session.scalar(select(ApiToken).where(ApiToken.name == name)) is not None:
        raise ConflictError(
            f"a token named {name!r} already exists",
            field="name",
            fix="Pick another name, or revoke the old token first (`coral token revoke NAME`).",
            status_code=409,
        )
    secret = generate_token()
    row = ApiToken(name=name, scopes=" ".join(expand_scope(scope)), token_hash=hash_token(secret), revoked=False)
    session.add(row)
    session.flush()
    return row, secret


def list_tokens(session: Session) -> list[ApiToken]:
    return list(session.scalars(select(ApiToken).order_by(ApiToken.name)))


def revoke_token(session: Session, *, name: str) -> ApiToken:
    row = session.scalar(select(ApiToken).where(ApiToken.name == name))
    if row is None:
        raise NotFoundError(f"no token named {name!r}", field="name", fix="`coral token list` shows the names.", status_code=404)
    if not row.revoked:
        row.revoked = True
        row.revoked_at = utcnow()
        session.flush()
    return row
