"""Experts: create, find, filter, list, count, yank and delete; the blobs rows still reference."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import ColumnElement, exists, false, func, literal_column, or_, select
from sqlalchemy.orm import Session, aliased

from manager.errors import NotFoundError
from manager.format import ExpertMetadata
from manager.text import normalize_instruction
from registry.crud.pages import DEFAULT_LIMIT, check_limit, decode_cursor, encode_cursor
from registry.errors import RequestError
from registry.models import Expert, ExpertTag, utcnow


def get_expert(session: Session, *, expert_id: int) -> Expert:
    expert = session.get(Expert, expert_id)
    if expert is None:
        raise NotFoundError(f"no expert with id {expert_id}", field="expert_id", status_code=404)
    return expert


def find_expert_by_content(
    session: Session, *, backbone_hash: str, normalized_instruction: str, sha256: str
) -> Expert | None:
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
        raise RequestError(
            f"cannot sort by {key!r}; use one of {sorted(specs)} (prefix '-' for descending)", field="sort"
        )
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
    return _list_experts(
        session,
        filters=filters,
        sort=sort,
        limit=limit,
        cursor=cursor,
        with_count=with_count,
        stmt=select(Expert),
        scalars=True,
    )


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
    return _list_experts(
        session,
        filters=filters,
        sort=sort,
        limit=limit,
        cursor=cursor,
        with_count=True,
        stmt=select(*EXPERT_COLUMNS),
        scalars=False,
        count=count,
    )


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
    check_limit(limit)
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
        filters.instruction is not None
        or filters.q
        or filters.min_success_rate is not None
        or filters.sha256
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
