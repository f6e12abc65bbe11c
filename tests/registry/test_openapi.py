"""The OpenAPI document a running server publishes: one id per operation, every answer documented."""

from __future__ import annotations

from collections import Counter

import httpx

from tests.support.server import LiveRegistry


def _spec(live_registry: LiveRegistry) -> dict:  # type: ignore[type-arg]
    res = httpx.get(f"{live_registry.url}/openapi.json", timeout=30)
    assert res.status_code == 200
    return dict(res.json())


def test_operation_ids_are_unique(live_registry: LiveRegistry) -> None:
    # Generated clients name methods after operationId; GET and HEAD of the file once shared one.
    spec = _spec(live_registry)
    ids = Counter(op["operationId"] for path in spec["paths"].values() for op in path.values())
    assert [i for i, n in ids.items() if n > 1] == []


def test_file_route_documents_every_status_it_answers(live_registry: LiveRegistry) -> None:
    ops = _spec(live_registry)["paths"]["/api/v1/experts/{expert_id}/file"]
    assert set(ops) == {"get", "head"}
    assert (ops["get"]["operationId"], ops["head"]["operationId"]) == ("download_expert_file", "head_expert_file")
    for method, op in ops.items():
        # 410: a row whose blob is gone (BlobMissingError); 304/206/416: conditional and range requests.
        expected = {"200", "206", "304", "401", "404", "410", "416", "422"} | ({"307"} if method == "get" else set())
        assert set(op["responses"]) == expected, method
