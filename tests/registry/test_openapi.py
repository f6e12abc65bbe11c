"""The OpenAPI document a running server publishes: one id per operation, every answer documented,
the security it enforces, the rules it checks, and 405s that name every method of the path.

``tests/reliability/test_schemathesis.py`` drives the whole document with generated requests; the
tests here pin the particular promises, each against the server that makes it.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import pytest

from registry.api.multipart import PARTS
from registry.schemas import JSON_SAFE_INT_MAX, MAX_DETAILS_CHARS, SHA256_INPUT_PATTERN
from tests.support.factories import fake_backbone_hash
from tests.support.server import LiveRegistry

API = "/api/v1"
#: The operations anyone may call where reads are open (CORAL_REQUIRE_READ_TOKEN unset).
OPEN_READS = {
    ("get", f"{API}/backbones"),
    ("get", f"{API}/backbones/{{hash}}"),
    ("get", f"{API}/experts"),
    ("get", f"{API}/experts/{{expert_id}}"),
    ("get", f"{API}/experts/{{expert_id}}/file"),
    ("head", f"{API}/experts/{{expert_id}}/file"),
    ("get", f"{API}/experts/{{expert_id}}/evaluations"),
    ("get", f"{API}/stats"),
    # Release channels (registry/api/routes/channels.py).
    ("get", f"{API}/backbones/{{hash}}/channels"),
    ("get", f"{API}/backbones/{{hash}}/channels/{{name}}"),
    ("get", f"{API}/backbones/{{hash}}/channels/{{name}}/gate"),
    ("get", f"{API}/backbones/{{hash}}/channel-history"),
    ("get", f"{API}/experts/{{expert_id}}/gate"),
    ("get", f"{API}/experts/{{expert_id}}/signatures"),
}


def _spec(live_registry: LiveRegistry) -> dict[str, Any]:
    res = httpx.get(f"{live_registry.url}/openapi.json", timeout=30)
    assert res.status_code == 200
    return dict(res.json())


def _operations(spec: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(method, path): op for path, ops in spec["paths"].items() for method, op in ops.items()}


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
        # 410: a row whose blob is gone (BlobMissingError); 304/206/416: conditional and range requests;
        # 431/503: the head bound and an exhausted pool, on every operation.
        expected = {"200", "206", "304", "401", "404", "410", "416", "422", "431", "503"} | (
            {"307"} if method == "get" else set()
        )
        assert set(op["responses"]) == expected, method


def test_error_statuses_carry_the_error_body(live_registry: LiveRegistry) -> None:
    for (method, path), op in _operations(_spec(live_registry)).items():
        assert {"431", "503"} <= set(op["responses"]), (method, path)
        if "application/json" in op.get("requestBody", {}).get("content", {}):
            # An unparseable body is 400, one over CORAL_MAX_JSON_BYTES 413, a refused one 422.
            assert {"400", "413", "422"} <= set(op["responses"]), (method, path)
        if method in ("post", "put", "delete"):
            assert "507" in op["responses"], (method, path)  # every write can meet a full disk
        for code, answer in op["responses"].items():
            if code.startswith(("4", "5")) and code != "416":
                schema = answer["content"]["application/json"]["schema"]
                assert schema == {"$ref": "#/components/schemas/ErrorPublic"}, (method, path, code)


def _subclasses(cls: type) -> set[type]:
    return {c for sub in cls.__subclasses__() for c in {sub, *_subclasses(sub)}}


def test_503_and_507_name_every_cause_the_server_answers_them_for(live_registry: LiveRegistry) -> None:
    # Each RetryLaterError is answered 503 with its code (registry.api.errors), as is an exhausted pool
    # (`overloaded`); a full disk or store is 507. The upload meets all of them.
    from registry.errors import RetryLaterError, StorageFullError

    upload = _spec(live_registry)["paths"][f"{API}/experts"]["post"]["responses"]
    assert {"503", "507"} <= set(upload)
    causes = {c.code for c in _subclasses(RetryLaterError)} | {"overloaded"}
    assert {"database_unavailable", "storage_unavailable", "upload_interrupted"} <= causes
    missing = [code for code in sorted(causes) if f"`{code}`" not in upload["503"]["description"]]
    assert missing == []
    assert f"`{StorageFullError.code}`" in upload["507"]["description"]


def test_reads_declare_the_token_optional_where_it_is(live_registry: LiveRegistry) -> None:
    # OpenAPI: an empty requirement {} among the alternatives means "no credentials" is fine too.
    ops = _operations(_spec(live_registry))
    optional = {key for key, op in ops.items() if {} in op.get("security", [])}
    assert optional == OPEN_READS
    for key in OPEN_READS:
        assert ops[key]["security"] == [{"HTTPBearer": []}, {}]
    for method, path in OPEN_READS - {("head", f"{API}/experts/{{expert_id}}/file")}:
        if "{" not in path:
            assert httpx.request(method, f"{live_registry.url}{path}", timeout=30).status_code == 200, path


@pytest.mark.slow
def test_reads_declare_the_token_required_with_require_read_token(tmp_path: Path) -> None:
    with LiveRegistry(tmp_path / "data", env={"CORAL_REQUIRE_READ_TOKEN": "1"}) as live:
        ops = _operations(_spec(live))
        assert all({} not in op.get("security", []) for op in ops.values())
        for key in OPEN_READS:
            assert ops[key]["security"] == [{"HTTPBearer": []}]
        assert httpx.get(f"{live.api}/stats", timeout=30).status_code == 401


def test_405_allow_lists_every_method_of_the_path(live_registry: LiveRegistry) -> None:
    spec = _spec(live_registry)
    values = {"hash": fake_backbone_hash("allow"), "expert_id": "1", "name": "nobody"}
    for path, ops in spec["paths"].items():
        url = live_registry.url + path.format(**values)
        documented = sorted(m.upper() for m in ops)
        for method in ("OPTIONS", "PATCH"):
            res = httpx.request(method, url, timeout=30)
            assert res.status_code == 405, (method, path)
            assert sorted(m.strip() for m in res.headers["allow"].split(",")) == documented, (method, path)
            assert res.json()["error"] == "method_not_allowed"


def test_schema_states_the_rules_the_server_checks(live_registry: LiveRegistry, admin_token: str) -> None:
    schemas = _spec(live_registry)["components"]["schemas"]
    backbone = schemas["BackboneCreate"]["properties"]
    assert backbone["hash"]["pattern"] == SHA256_INPUT_PATTERN
    assert backbone["size_bytes"]["anyOf"][0] == {"type": "integer", "minimum": 0, "maximum": JSON_SAFE_INT_MAX}
    evaluation = schemas["EvaluationCreate"]
    assert "`successes` is at most" in evaluation["description"]
    assert str(MAX_DETAILS_CHARS) in evaluation["properties"]["details"]["description"]
    # What the schema refuses, the server refuses; what it allows, the server takes.
    headers = {"Authorization": f"Bearer {admin_token}"}
    h = fake_backbone_hash("openapi-rules")
    for bad in (
        {"hash": h[:-1], "name": "x"},
        {"hash": h, "name": " x"},
        {"hash": h, "name": "x", "size_bytes": False},
        {"hash": h, "name": "x", "size_bytes": "5"},
        {"hash": h, "name": "x", "size_bytes": JSON_SAFE_INT_MAX + 1},
    ):
        res = httpx.post(f"{live_registry.api}/backbones", json=bad, headers=headers, timeout=30)
        assert res.status_code == 422, (bad, res.text)
    res = httpx.post(
        f"{live_registry.api}/backbones",
        json={"hash": h.upper(), "name": "x", "size_bytes": 5.0},
        headers=headers,
        timeout=30,
    )
    assert res.status_code == 201, res.text
    assert (res.json()["hash"], res.json()["size_bytes"]) == (h, 5)


def test_upload_schema_names_exactly_the_parts_the_server_reads(live_registry: LiveRegistry) -> None:
    body = _spec(live_registry)["paths"][f"{API}/experts"]["post"]["requestBody"]
    schema = body["content"]["multipart/form-data"]["schema"]
    assert set(schema["properties"]) == set(PARTS)
    assert schema["additionalProperties"] is False
