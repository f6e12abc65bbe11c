"""Backbones: the frozen models experts are trained on, and their storage budgets."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from manager.errors import ConflictError, NotFoundError
from registry.crud.pages import DEFAULT_LIMIT, check_limit, decode_cursor, encode_cursor
from registry.models import Backbone
from registry.schemas import BackboneCreate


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


def list_backbones(
    session: Session, *, limit: int = DEFAULT_LIMIT, cursor: str | None = None
) -> tuple[list[Backbone], int, str | None]:
    check_limit(limit)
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
