"""The base model's success rate (no expert, same task) that an evaluation's details record: read in
Python for a page's rows, and as SQL where the experts table sorts by it or by the gain over it."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import ColumnElement, Float, case, cast, func, literal, null, select, type_coerce
from sqlalchemy.orm import Session

from registry.models import Evaluation

#: Where an evaluation says how the base model (no expert) did on the same task, first match wins.
#: sim_eval posts ``details.base_success_rate``; the others are accepted spellings from other farms.
BASE_SUCCESS_KEYS = ("base_success_rate", "base_success", "baseline_success_rate")


def base_success_of(details: dict[str, Any] | None) -> float | None:
    """The base model's success rate recorded in one evaluation's details, if any."""
    if not isinstance(details, dict):
        return None
    # The same rule as the SQL of base_success_sql (the table sorts by it): the first key holding a JSON number.
    for key in BASE_SUCCESS_KEYS:
        value = details.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    return None


def base_success_sql(session: Session, ev: Any) -> ColumnElement[Any]:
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


def base_success_for(session: Session, *, expert_ids: Sequence[int]) -> dict[int, float | None]:
    """Base success from the latest evaluation of each of a page's experts."""
    if not expert_ids:
        return {}
    latest = (
        select(func.max(Evaluation.id)).where(Evaluation.expert_id.in_(list(expert_ids))).group_by(Evaluation.expert_id)
    )
    rows = session.execute(select(Evaluation.expert_id, Evaluation.details).where(Evaluation.id.in_(latest)))
    return {expert_id: base_success_of(details) for expert_id, details in rows}
