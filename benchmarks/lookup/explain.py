"""Query plans: the SQL ``crud.list_experts`` runs for each kind, its plan and in-process time."""

from __future__ import annotations

import statistics
import time
from typing import Any


def explain(db_url: str, reqs: dict[str, list[tuple[str, str, Any]]], repeats: int = 20) -> dict[str, Any]:
    """Capture the SQL ``crud.list_experts`` runs for one request of each kind; its plan and in-process time."""
    from urllib.parse import parse_qsl, urlsplit

    from sqlalchemy import event

    from registry import crud
    from registry.db import Database
    from registry.settings import Settings

    db = Database(Settings(database_url=db_url))
    dialect = db.dialect
    out: dict[str, Any] = {}
    try:
        for kind in ("exact", "filtered", "cursor"):
            for label, path, _ in _one_per_label(reqs[kind]):
                query = dict(parse_qsl(urlsplit(path).query))
                filters = crud.ExpertFilters(
                    backbone_hash=query.get("backbone_hash"),
                    instruction=query.get("instruction"),
                    tags=(query["tag"],) if "tag" in query else (),
                )
                kw: dict[str, Any] = {
                    "filters": filters,
                    "sort": query.get("sort", "-created_at"),
                    "limit": int(query.get("limit", 100)),
                    "cursor": query.get("cursor"),
                }
                captured: list[tuple[str, Any]] = []

                def grab(
                    conn: Any, cursor: Any, statement: str, parameters: Any, context: Any, executemany: bool
                ) -> None:
                    if statement.lstrip().upper().startswith("SELECT"):
                        captured.append((statement, parameters))  # noqa: B023

                event.listen(db.engine, "before_cursor_execute", grab)
                with db.read() as session:
                    crud.list_experts(session, **kw)
                event.remove(db.engine, "before_cursor_execute", grab)
                times = []
                for _ in range(repeats):
                    with db.read() as session:
                        t0 = time.perf_counter()
                        crud.list_experts(session, **kw)
                        times.append(time.perf_counter() - t0)
                plans = []
                with db.engine.connect() as conn:
                    for statement, params in captured:
                        prefix = "EXPLAIN QUERY PLAN " if dialect == "sqlite" else "EXPLAIN (ANALYZE, BUFFERS) "
                        rows = conn.exec_driver_sql(prefix + statement, params).all()
                        plan = [r[-1] for r in rows] if dialect == "sqlite" else [r[0] for r in rows]
                        plans.append({"sql": " ".join(statement.split())[:600], "plan": plan})
                out[label] = {
                    "crud_list_experts_median_ms": round(1000 * statistics.median(times), 2),
                    "queries": plans,
                }
    finally:
        db.dispose()
    return out


def _one_per_label(reqs: list[tuple[str, str, Any]]) -> list[tuple[str, str, Any]]:
    """One request per label, the one whose expected count is largest (the expensive end)."""
    best: dict[str, tuple[str, str, Any]] = {}
    for r in reqs:
        if r[0] not in best or (r[2] or {}).get("count", 0) > (best[r[0]][2] or {}).get("count", 0):
            best[r[0]] = r
    return [best[k] for k in sorted(best)]
