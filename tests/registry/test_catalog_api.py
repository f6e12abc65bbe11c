"""Backbones, storage budgets, evaluations (idempotent job ids) and ``/stats`` over HTTP."""

from __future__ import annotations

import threading
import uuid
from typing import Any

import httpx
import pytest

from tests.registry.conftest import Reg, error_of, unique_task
from tests.support.factories import fake_backbone_hash


def new_hash() -> str:
    return fake_backbone_hash(uuid.uuid4().hex)


# --------------------------------------------------------------------------- backbones
def test_register_get_and_list_backbones(reg: Reg) -> None:
    h = new_hash()
    body = {
        "hash": h.upper(),
        "name": "pi0-small",
        "architecture": "paligemma",
        "param_count": 800_000_000,
        "size_bytes": 3_200_000_000,
    }
    r = reg.post("/backbones", json=body, headers=reg.writer)
    assert r.status_code == 201, r.text
    got = r.json()
    assert {k: got[k] for k in ("hash", "name", "architecture", "param_count", "size_bytes", "budget_bytes")} == {
        **body,
        "hash": h,
        "budget_bytes": None,
    }
    assert reg.get(f"/backbones/{h}").json() == got
    again = reg.post("/backbones", json=body, headers=reg.writer)
    assert again.status_code == 200 and again.json() == got
    listed = reg.get("/backbones", params={"limit": 1000}).json()
    assert h in [b["hash"] for b in listed["data"]] and listed["count"] >= 2


def test_backbone_pages(reg: Reg) -> None:
    for _ in range(3):
        assert reg.post("/backbones", json={"hash": new_hash(), "name": "b"}, headers=reg.writer).status_code == 201
    everything = reg.get("/backbones", params={"limit": 1000}).json()
    seen: list[str] = []
    cursor = None
    while True:
        page = reg.get("/backbones", params={"limit": 2, **({"cursor": cursor} if cursor else {})}).json()
        seen += [b["hash"] for b in page["data"]]
        cursor = page["next"]
        if not cursor:
            break
    assert seen == [b["hash"] for b in everything["data"]] == sorted(seen)


def test_backbone_conflict_and_errors(reg: Reg) -> None:
    h = new_hash()
    assert reg.post("/backbones", json={"hash": h, "name": "one"}, headers=reg.writer).status_code == 201
    r = reg.post("/backbones", json={"hash": h, "name": "two"}, headers=reg.writer)
    assert r.status_code == 409 and (error_of(r)["error"], error_of(r)["field"]) == ("conflict", "name")
    r = reg.post("/backbones", json={"hash": "abc", "name": "x"}, headers=reg.writer)
    assert r.status_code == 422 and error_of(r)["field"] == "hash"
    r = reg.post("/backbones", json={"hash": new_hash(), "name": "x", "colour": "red"}, headers=reg.writer)
    assert r.status_code == 422 and error_of(r)["field"] == "colour"
    r = reg.post("/backbones", content=b"{not json", headers={**reg.writer, "Content-Type": "application/json"})
    assert r.status_code == 422 and error_of(r)["error"] == "invalid_request"
    r = reg.post("/backbones", json={"hash": new_hash(), "name": "x"}, headers=reg.reader)
    assert r.status_code == 403 and error_of(r)["error"] == "forbidden"
    r = reg.post("/backbones", json={"hash": new_hash(), "name": "x"})
    assert r.status_code == 401 and error_of(r)["error"] == "unauthorized"
    r = reg.get(f"/backbones/{new_hash()}")
    assert r.status_code == 404 and error_of(r)["error"] == "not_found"
    r = reg.get("/backbones/..%2F..%2Fetc")
    assert r.status_code in (404, 422)
    error_of(r)


def test_oversize_json_body_is_413(reg: Reg) -> None:
    body = {"hash": new_hash(), "name": "x", "architecture": "a" * 2_000_000}
    r = reg.post("/backbones", json=body, headers=reg.writer)
    assert r.status_code == 413 and (error_of(r)["error"], error_of(r)["field"]) == ("payload_too_large", "body")
    assert reg.get(f"/backbones/{body['hash']}").status_code == 404


def test_budget_needs_admin_and_feeds_stats(reg: Reg) -> None:
    h = new_hash()
    assert reg.post("/backbones", json={"hash": h, "name": "budgeted"}, headers=reg.writer).status_code == 201
    url = f"{reg.api}/backbones/{h}/budget"
    r = reg.http.put(url, json={"budget_bytes": 10_000}, headers=reg.writer)
    assert r.status_code == 403 and error_of(r)["error"] == "forbidden"
    r = reg.http.put(url, json={"budget_bytes": -1}, headers=reg.admin)
    assert r.status_code == 422 and error_of(r)["field"] == "budget_bytes"
    r = reg.http.put(f"{reg.api}/backbones/{new_hash()}/budget", json={"budget_bytes": 1}, headers=reg.admin)
    assert r.status_code == 404
    r = reg.http.put(url, json={"budget_bytes": 10_000}, headers=reg.admin)
    assert r.status_code == 200 and r.json()["budget_bytes"] == 10_000
    row = next(b for b in reg.get("/stats").json()["backbones"] if b["hash"] == h)
    assert (row["budget_bytes"], row["budget_source"], row["expert_count"]) == (10_000, "backbone", 0)
    r = reg.http.put(url, json={"budget_bytes": None}, headers=reg.admin)
    assert r.status_code == 200 and r.json()["budget_bytes"] is None
    stats = reg.get("/stats").json()
    row = next(b for b in stats["backbones"] if b["hash"] == h)
    assert (row["budget_bytes"], row["budget_source"]) == (stats["budget_bytes"], "default")


# --------------------------------------------------------------------------- stats
def test_stats_count_bytes_per_backbone(reg: Reg) -> None:
    h = new_hash()
    assert (
        reg.post(
            "/backbones", json={"hash": h, "name": "stats-vla", "size_bytes": 1_000_000}, headers=reg.writer
        ).status_code
        == 201
    )
    assert (
        reg.http.put(f"{reg.api}/backbones/{h}/budget", json={"budget_bytes": 100_000}, headers=reg.admin).status_code
        == 200
    )
    before = reg.get("/stats").json()
    made = []
    shared = reg.expert_file(header_metadata=False, backbone_hash=h, seed=1)
    for i, task in enumerate(["task a", "task b", "task b"]):
        path = shared if i < 2 else reg.expert_file(header_metadata=False, backbone_hash=h, seed=2, extra_bytes=4000)
        made.append(reg.upload_ok(path, {"task_instruction": f"{task} {h[:8]}", "backbone_hash": h, "alpha": 8}))
    stats = reg.get("/stats").json()
    sizes = [e["size_bytes"] for e in made]
    assert stats["expert_count"] == before["expert_count"] + 3
    assert stats["total_bytes"] == before["total_bytes"] + sum(sizes)
    # The first two are the same bytes: stored once.
    assert stats["stored_bytes"] == before["stored_bytes"] + sizes[0] + sizes[2]
    assert stats["bytes_per_backbone"][h] == sum(sizes)
    row = next(b for b in stats["backbones"] if b["hash"] == h)
    assert (row["expert_count"], row["task_count"], row["total_bytes"]) == (3, 2, sum(sizes))
    assert row["median_expert_bytes"] == sorted(sizes)[1]
    assert row["used_fraction"] == pytest.approx(sum(sizes) / 100_000)
    assert row["experts_that_fit"] == (100_000 - sum(sizes)) // sorted(sizes)[1]
    assert row["full_checkpoint_bytes"] == 2 * 1_000_000
    assert reg.http.delete(f"{reg.api}/experts/{made[2]['id']}", headers=reg.admin).status_code == 200
    after = reg.get("/stats").json()
    assert after["bytes_per_backbone"][h] == sizes[0] + sizes[1]
    assert after["yanked_count"] == stats["yanked_count"] + 1


# --------------------------------------------------------------------------- evaluations
@pytest.fixture(scope="module")
def expert(reg: Reg) -> dict[str, Any]:
    return reg.upload_ok(reg.expert_file(unique_task()), None)


def evaluation(**over: Any) -> dict[str, Any]:
    body = {
        "suite": "libero_spatial",
        "task": "pick up the black bowl",
        "episodes": 50,
        "successes": 41,
        "seeds": [0, 1, 2],
        "simulator_version": "mujoco-3.1",
        "suite_version": "1.0",
        "details": {"max_steps": 300},
        "job_id": f"job-{uuid.uuid4().hex}",
    }
    body.update(over)
    return body


def test_post_and_list_evaluations(reg: Reg, expert: dict[str, Any]) -> None:
    url = f"/experts/{expert['id']}/evaluations"
    first = reg.post(url, json=evaluation(successes=10), headers=reg.writer)
    second = reg.post(url, json=evaluation(), headers=reg.writer)
    assert (first.status_code, second.status_code) == (201, 201), second.text
    e = second.json()
    for key in ("suite", "task", "episodes", "successes", "success_rate", "seeds", "job_id", "details"):
        assert key in e
    assert e["success_rate"] == pytest.approx(41 / 50)
    assert (e["seeds"], e["details"], e["expert_id"]) == ([0, 1, 2], {"max_steps": 300}, expert["id"])
    assert e["uploader"].startswith("write-")
    listed = reg.get(url).json()
    assert [x["id"] for x in listed["data"][:2]] == [second.json()["id"], first.json()["id"]]
    assert reg.get(f"/experts/{expert['id']}").json()["success_rate"] == pytest.approx(0.82)
    page = reg.get(url, params={"limit": 1}).json()
    assert len(page["data"]) == 1 and page["next"]
    nxt = reg.get(url, params={"limit": 1, "cursor": page["next"]}).json()
    assert nxt["data"][0]["id"] == first.json()["id"]


def test_same_job_id_is_idempotent(reg: Reg, expert: dict[str, Any]) -> None:
    url = f"/experts/{expert['id']}/evaluations"
    body = evaluation()
    before = reg.get("/stats").json()["evaluation_count"]
    a = reg.post(url, json=body, headers=reg.writer)
    b = reg.post(url, json=body, headers=reg.writer)
    assert (a.status_code, b.status_code) == (201, 200)
    assert a.json() == b.json()
    assert reg.get("/stats").json()["evaluation_count"] == before + 1


def test_concurrent_retries_of_one_job_record_it_once(reg: Reg, expert: dict[str, Any]) -> None:
    url = f"{reg.api}/experts/{expert['id']}/evaluations"
    body = evaluation()
    codes: list[int] = []

    def post() -> None:
        codes.append(httpx.post(url, json=body, headers=reg.writer, timeout=60).status_code)

    threads = [threading.Thread(target=post) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(codes) == [200] * 5 + [201]


def test_job_id_reused_for_other_results_is_409(reg: Reg, expert: dict[str, Any]) -> None:
    url = f"/experts/{expert['id']}/evaluations"
    body = evaluation()
    assert reg.post(url, json=body, headers=reg.writer).status_code == 201
    r = reg.post(url, json={**body, "successes": 3}, headers=reg.writer)
    assert r.status_code == 409 and (error_of(r)["error"], error_of(r)["field"]) == ("conflict", "job_id")


def test_job_id_is_optional(reg: Reg, expert: dict[str, Any]) -> None:
    body = evaluation()
    del body["job_id"]
    r = reg.post(f"/experts/{expert['id']}/evaluations", json=body, headers=reg.writer)
    assert r.status_code == 201 and r.json()["job_id"].startswith("auto-")


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"successes": 51}, None),
        ({"successes": -1}, "successes"),
        ({"episodes": 0}, "episodes"),
        ({"success_rate": 0.5}, None),
        ({"suite": ""}, "suite"),
        ({"seeds": ["a"]}, "seeds.0"),
        ({"job_id": "has space"}, "job_id"),
        ({"unexpected": 1}, "unexpected"),
    ],
)
def test_bad_evaluations(reg: Reg, expert: dict[str, Any], over: dict[str, Any], field: str | None) -> None:
    before = reg.get("/stats").json()["evaluation_count"]
    r = reg.post(f"/experts/{expert['id']}/evaluations", json=evaluation(**over), headers=reg.writer)
    assert r.status_code == 422, r.text
    body = error_of(r)
    assert body["error"] == "invalid_request"
    if field:
        assert body["field"] == field
    assert reg.get("/stats").json()["evaluation_count"] == before


def test_evaluations_auth_and_missing_expert(reg: Reg, expert: dict[str, Any]) -> None:
    url = f"/experts/{expert['id']}/evaluations"
    assert reg.post(url, json=evaluation()).status_code == 401
    assert reg.post(url, json=evaluation(), headers=reg.reader).status_code == 403
    r = reg.post("/experts/999999/evaluations", json=evaluation(), headers=reg.writer)
    assert r.status_code == 404 and error_of(r)["error"] == "not_found"
    assert reg.get("/experts/999999/evaluations").status_code == 404


def test_health(reg: Reg) -> None:
    for url in (f"{reg.live.url}/healthz", f"{reg.api}/healthz"):
        body = httpx.get(url, timeout=10).json()
        assert body["status"] == "ok"
        assert body["database"] == ("sqlite" if reg.backend == "sqlite" else "postgresql")


def test_openapi_lists_the_api(reg: Reg) -> None:
    spec = httpx.get(f"{reg.live.url}/openapi.json", timeout=10).json()
    paths = spec["paths"]
    for path, methods in {
        "/api/v1/backbones": {"get", "post"},
        "/api/v1/backbones/{hash}": {"get"},
        "/api/v1/backbones/{hash}/budget": {"put"},
        "/api/v1/experts": {"get", "post"},
        "/api/v1/experts/{expert_id}": {"get", "delete"},
        "/api/v1/experts/{expert_id}/file": {"get", "head"},
        "/api/v1/experts/{expert_id}/evaluations": {"get", "post"},
        "/api/v1/stats": {"get"},
        "/healthz": {"get"},
    }.items():
        assert methods <= set(paths[path]), path
    assert "multipart/form-data" in paths["/api/v1/experts"]["post"]["requestBody"]["content"]
    assert httpx.get(f"{reg.live.url}/docs", timeout=10).status_code == 200


def test_cors_is_off_by_default(reg: Reg) -> None:
    origin = {"Origin": "http://evil.example"}
    r = reg.get("/experts", headers=origin)
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    pre = reg.http.options(f"{reg.api}/experts", headers={**origin, "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in pre.headers


def test_huge_request_head_is_refused_and_the_server_lives_on(reg: Reg) -> None:
    """The request head is bounded (CORAL_MAX_HTTP_HEADER_BYTES): 2 MB of headers never reach the app."""
    try:
        r = httpx.get(f"{reg.live.url}/healthz", headers={"X-Big": "a" * 2_000_000}, timeout=30)
        assert r.status_code in (400, 413, 431), r.status_code
    except httpx.TransportError:
        pass  # the server closed the connection on the oversized head: also a refusal
    assert httpx.get(f"{reg.live.url}/healthz", timeout=10).status_code == 200
