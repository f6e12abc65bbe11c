"""The requests of each kind (``healthz``, ``exact``, ``filtered``, ``cursor``), drawn from the catalog
itself with what their answers must hold, and the check of an answer against it."""

from __future__ import annotations

import json
import random
from datetime import datetime, timezone
from typing import Any
from urllib.parse import urlencode

KINDS = ("healthz", "exact", "filtered", "cursor")
CURSOR_LIMIT = 100
FILTER_SORTS = ("-created_at", "-success_rate", "name")
FILTER_LIMITS = (20, 50)


def messy(task: str, rng: random.Random) -> str:
    """The task as a person or an LLM planner might write it: other case, punctuation, spaces."""
    words = task.split()
    words[0] = words[0].capitalize()
    return "  " + " ".join(w.upper() if rng.random() < 0.2 else w for w in words) + ". "


def build_requests(db_url: str, n: int, seed: int) -> dict[str, list[tuple[str, str, Any]]]:
    """Per kind: (label, path, expectation) triples, drawn from the catalog itself."""
    from sqlalchemy import create_engine, text

    from registry import crud

    rng = random.Random(seed + 2)
    engine = create_engine(db_url)
    out: dict[str, list[tuple[str, str, Any]]] = {k: [] for k in KINDS}
    out["healthz"] = [("healthz", "/healthz", None)]
    try:
        with engine.connect() as conn:
            live = conn.execute(
                text(
                    "SELECT min(task_instruction), normalized_instruction, backbone_hash, count(*) FROM experts "
                    "WHERE NOT yanked GROUP BY normalized_instruction, backbone_hash"
                )
            ).all()
            for task, norm, h, count in rng.sample(live, min(n, len(live))):
                q = {"instruction": messy(task, rng), "backbone_hash": h, "sort": "-version", "limit": 500}
                out["exact"].append(("exact", "/api/v1/experts?" + urlencode(q), {"count": count, "instruction": norm}))
            tag_counts = conn.execute(
                text(
                    "SELECT e.backbone_hash, t.tag, count(*) FROM expert_tags t JOIN experts e ON e.id = t.expert_id "
                    "WHERE NOT e.yanked GROUP BY e.backbone_hash, t.tag"
                )
            ).all()
            weights = [c for _, _, c in tag_counts]
            for _ in range(n):
                h, tag, count = rng.choices(tag_counts, weights)[0]
                sort, limit = rng.choice(FILTER_SORTS), rng.choice(FILTER_LIMITS)
                q = {"backbone_hash": h, "tag": tag, "sort": sort, "limit": limit}
                out["filtered"].append(
                    (
                        f"filtered sort={sort}",
                        "/api/v1/experts?" + urlencode(q),
                        {"count": count, "tag": tag, "backbone": h, "rows": min(limit, count)},
                    )
                )
            order: dict[str, list[Any]] = {}
            for h, created, expert_id in conn.execute(
                text(
                    "SELECT backbone_hash, created_at, id FROM experts WHERE NOT yanked "
                    "ORDER BY created_at DESC, id DESC"
                )
            ):
                order.setdefault(h, []).append((created, expert_id))
            hashes = sorted(h for h in order if len(order[h]) > 1)
            for _ in range(n):
                h = rng.choices(hashes, [len(order[x]) for x in hashes])[0]
                count = len(order[h])
                # After the first page, before the last one where the backbone has them: a full page deep inside.
                pos = (
                    rng.randrange(CURSOR_LIMIT, count - CURSOR_LIMIT)
                    if count > 2 * CURSOR_LIMIT
                    else rng.randrange(1, count)
                )
                created, expert_id = order[h][pos - 1]
                when = created if isinstance(created, datetime) else datetime.fromisoformat(str(created))
                cursor = crud.encode_cursor(
                    [when.replace(tzinfo=timezone.utc) if when.tzinfo is None else when, expert_id]
                )
                q = {"backbone_hash": h, "limit": CURSOR_LIMIT, "cursor": cursor}
                out["cursor"].append(
                    (
                        "cursor",
                        "/api/v1/experts?" + urlencode(q),
                        {"count": count, "rows": min(CURSOR_LIMIT, count - pos), "backbone": h},
                    )
                )
    finally:
        engine.dispose()
    return out


def check_body(expect: Any, body: bytes) -> str | None:
    """None if the answer matches the catalog, else what is wrong."""
    if expect is None:
        return None
    doc = json.loads(body)
    data = doc["data"]
    if doc["count"] != expect["count"]:
        return f"count {doc['count']} != {expect['count']}"
    if "instruction" in expect:  # exact lookup: every live version of the task, newest first
        if len(data) != expect["count"] or any(e["normalized_instruction"] != expect["instruction"] for e in data):
            return "rows of another task"
        versions = [e["version"] for e in data]
        if versions != sorted(versions, reverse=True):
            return "not newest version first"
        return None
    if len(data) != expect["rows"]:
        return f"{len(data)} rows, expected {expect['rows']}"
    if any(e["backbone_hash"] != expect["backbone"] or e["yanked"] for e in data):
        return "a row of another backbone, or yanked"
    if "tag" in expect and any(expect["tag"] not in e["tags"] for e in data):
        return "a row without the tag"
    return None
