"""The catalog over HTTP: upload, dedupe, versions, filters, sort, cursor pages, download, yank and purge."""

from __future__ import annotations

import hashlib
import threading
import uuid
from pathlib import Path
from typing import Any

import pytest

from manager.text import normalize_instruction
from tests.registry.conftest import Reg, error_of, unique_task
from tests.support.factories import fake_backbone_hash, make_expert_file


def meta(reg: Reg, instruction: str, **extra: Any) -> dict[str, Any]:
    return {"task_instruction": instruction, "backbone_hash": reg.backbone, "alpha": 8, **extra}


def test_upload_returns_the_record(reg: Reg) -> None:
    task = unique_task()
    path = reg.expert_file(task, header_metadata=False, rank=4, modules_to_save=["action_head"])
    r = reg.upload(path, meta(reg, task, name="bowl-r4", tags=["libero", "spatial"]))
    assert r.status_code == 201, r.text
    e = r.json()
    assert r.headers["location"] == f"/api/v1/experts/{e['id']}"
    for key in (
        "id",
        "name",
        "task_instruction",
        "backbone_hash",
        "rank",
        "alpha",
        "target_modules",
        "size_bytes",
        "sha256",
        "version",
        "tags",
        "created_at",
    ):
        assert key in e
    assert e["name"] == "bowl-r4"
    assert e["task_instruction"] == task
    assert e["normalized_instruction"] == normalize_instruction(task)
    assert e["backbone_hash"] == reg.backbone
    assert (e["rank"], e["alpha"], e["scaling"], e["dtype"]) == (4, 8.0, "standard", "float32")
    assert e["target_modules"] == ["q_proj", "v_proj"]
    assert e["modules_to_save"] == ["action_head"]
    assert e["size_bytes"] == path.stat().st_size
    assert e["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert (e["version"], e["format_version"], e["yanked"], e["success_rate"]) == (1, 1, False, None)
    assert e["tags"] == ["libero", "spatial"]
    assert e["uploader"].startswith("write-")
    assert e["file_url"] == f"/api/v1/experts/{e['id']}/file"
    assert reg.get(f"/experts/{e['id']}").json() == e


def test_header_metadata_alone_is_enough(reg: Reg) -> None:
    task = unique_task()
    e = reg.upload_ok(reg.expert_file(task, alpha=16.0), None)
    assert (e["task_instruction"], e["alpha"]) == (task, 16.0)


def test_same_bytes_same_task_is_200_with_the_same_record(reg: Reg) -> None:
    task = unique_task()
    path = reg.expert_file(task, header_metadata=False)
    first = reg.upload(path, meta(reg, task))
    before = reg.snapshot()
    again = reg.upload(path, meta(reg, task.upper() + "!"))  # same task once normalized
    assert (first.status_code, again.status_code) == (201, 200)
    assert again.json()["id"] == first.json()["id"]
    reg.assert_nothing_left(before)


def test_same_bytes_for_another_task_is_stored_once(reg: Reg) -> None:
    path = reg.expert_file(header_metadata=False, seed=77)
    before = reg.snapshot()
    a = reg.upload_ok(path, meta(reg, unique_task()))
    b = reg.upload_ok(path, meta(reg, unique_task()))
    assert a["id"] != b["id"] and a["sha256"] == b["sha256"]
    after = reg.snapshot()
    assert after.rows == before.rows + 2
    assert len(after.blobs - before.blobs) <= 1


def test_versions_increment_per_task_and_backbone(reg: Reg) -> None:
    task = unique_task()
    versions = [reg.upload_ok(reg.expert_file(task, seed=s), None)["version"] for s in range(3)]
    assert versions == [1, 2, 3]
    other = reg.upload_ok(reg.expert_file(unique_task()), None)
    assert other["version"] == 1
    listed = reg.get("/experts", params={"instruction": task, "sort": "-version"}).json()
    assert [e["version"] for e in listed["data"]] == [3, 2, 1]
    latest = reg.get("/experts", params={"instruction": task, "latest": "true"}).json()
    assert [e["version"] for e in latest["data"]] == [3]


def test_concurrent_uploads_get_distinct_versions_and_dedupe(reg: Reg) -> None:
    """Writers race: distinct files for one task get versions 1..n; the same file stays one expert."""
    task = unique_task()
    paths = [reg.expert_file(task, seed=100 + i) for i in range(4)]
    twin = reg.expert_file(task, seed=999)
    results: list[tuple[int, dict[str, Any]]] = []
    lock = threading.Lock()

    def go(path: Path) -> None:
        r = reg.upload(path, None)
        with lock:
            results.append((r.status_code, r.json()))

    threads = [threading.Thread(target=go, args=(p,)) for p in [*paths, twin, twin, twin]]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert all(code in (200, 201) for code, _ in results), results
    assert sorted(b["version"] for code, b in results if code == 201) == [1, 2, 3, 4, 5]
    twins = [b for _, b in results if b["sha256"] == hashlib.sha256(twin.read_bytes()).hexdigest()]
    assert len(twins) == 3 and len({b["id"] for b in twins}) == 1


# --------------------------------------------------------------------------- list, filters, sort, pages
@pytest.fixture(scope="module")
def catalog(reg: Reg) -> dict[str, Any]:
    """A small catalog of its own: 7 experts, two backbones, tags, one yanked, evaluations."""
    tag = f"cat-{uuid.uuid4().hex[:8]}"
    other = fake_backbone_hash(f"other-{tag}")
    assert reg.post("/backbones", json={"hash": other, "name": "other-vla"}, headers=reg.admin).status_code == 201
    stem = f"open the top drawer {tag}"
    made: list[dict[str, Any]] = []
    for i in range(6):
        task = f"{stem} variant {i}"
        tags = [tag, "even" if i % 2 == 0 else "odd"]
        made.append(reg.upload_ok(reg.expert_file(task, seed=i, extra_bytes=100 * i), meta(reg, task, tags=tags)))
    on_other = reg.expert_file(f"{stem} variant 0", backbone_hash=other, seed=50)
    made.append(reg.upload_ok(on_other, {"tags": [tag]}))
    yanked = reg.http.delete(f"{reg.api}/experts/{made[5]['id']}", headers=reg.admin)
    assert yanked.status_code == 200 and yanked.json()["yanked"] is True
    for e, (successes, episodes) in zip(made[:3], [(9, 10), (5, 10), (2, 10)], strict=True):
        r = reg.post(
            f"/experts/{e['id']}/evaluations",
            json={"suite": "libero", "task": e["task_instruction"], "episodes": episodes, "successes": successes},
            headers=reg.writer,
        )
        assert r.status_code == 201, r.text
    return {"tag": tag, "stem": stem, "experts": made, "other": other}


def ids(body: dict[str, Any]) -> list[int]:
    return [e["id"] for e in body["data"]]


def test_filter_by_tag_hides_yanked(reg: Reg, catalog: dict[str, Any]) -> None:
    body = reg.get("/experts", params={"tag": catalog["tag"], "sort": "id"}).json()
    made = catalog["experts"]
    assert ids(body) == [e["id"] for e in made if e["id"] != made[5]["id"]]
    assert body["count"] == 6 and body["next"] is None
    with_yanked = reg.get("/experts", params={"tag": catalog["tag"], "include_yanked": "true"}).json()
    assert with_yanked["count"] == 7


def test_filter_by_several_tags(reg: Reg, catalog: dict[str, Any]) -> None:
    body = reg.get("/experts", params=[("tag", catalog["tag"]), ("tag", "even"), ("sort", "id")]).json()
    assert ids(body) == [catalog["experts"][i]["id"] for i in (0, 2, 4)]


def test_filter_by_backbone(reg: Reg, catalog: dict[str, Any]) -> None:
    body = reg.get("/experts", params={"backbone_hash": catalog["other"]}).json()
    assert ids(body) == [catalog["experts"][6]["id"]]


def test_exact_instruction_is_normalized(reg: Reg, catalog: dict[str, Any]) -> None:
    messy = f"  {catalog['stem'].upper()},   VARIANT 0. "
    body = reg.get("/experts", params={"instruction": messy, "sort": "id"}).json()
    assert ids(body) == [catalog["experts"][0]["id"], catalog["experts"][6]["id"]]
    both = reg.get("/experts", params={"instruction": messy, "backbone_hash": reg.backbone}).json()
    assert ids(both) == [catalog["experts"][0]["id"]]
    assert reg.get("/experts", params={"instruction": catalog["stem"]}).json()["count"] == 0


def test_substring_search(reg: Reg, catalog: dict[str, Any]) -> None:
    body = reg.get("/experts", params={"q": f"{catalog['tag']} VARIANT 3"}).json()
    assert ids(body) == [catalog["experts"][3]["id"]]
    assert reg.get("/experts", params={"q": "100%_no_such"}).json()["count"] == 0


def test_min_success_rate_uses_the_latest_evaluation(reg: Reg, catalog: dict[str, Any]) -> None:
    made = catalog["experts"]
    body = reg.get("/experts", params={"tag": catalog["tag"], "min_success_rate": 0.5, "sort": "-success_rate"}).json()
    assert ids(body) == [made[0]["id"], made[1]["id"]]
    assert [e["success_rate"] for e in body["data"]] == [0.9, 0.5]
    # A newer, worse evaluation replaces the expert's rate.
    r = reg.post(
        f"/experts/{made[1]['id']}/evaluations",
        json={"suite": "libero", "task": "t", "episodes": 10, "successes": 1},
        headers=reg.writer,
    )
    assert r.status_code == 201
    body = reg.get("/experts", params={"tag": catalog["tag"], "min_success_rate": 0.5}).json()
    assert ids(body) == [made[0]["id"]]


def test_sort_orders(reg: Reg, catalog: dict[str, Any]) -> None:
    live = [e for e in catalog["experts"] if e["id"] != catalog["experts"][5]["id"]]
    by_size = reg.get("/experts", params={"tag": catalog["tag"], "sort": "-size_bytes"}).json()
    sizes = [e["size_bytes"] for e in by_size["data"]]
    assert sizes == sorted(sizes, reverse=True)
    newest = reg.get("/experts", params={"tag": catalog["tag"]}).json()
    assert ids(newest) == [e["id"] for e in sorted(live, key=lambda e: (e["created_at"], e["id"]), reverse=True)]
    by_name = reg.get("/experts", params={"tag": catalog["tag"], "sort": "instruction"}).json()
    names = [e["normalized_instruction"] for e in by_name["data"]]
    assert names == sorted(names)


@pytest.mark.parametrize("sort", ["-created_at", "size_bytes", "-success_rate", "instruction", "version"])
def test_cursor_pages_cover_everything_once(reg: Reg, catalog: dict[str, Any], sort: str) -> None:
    whole = reg.get("/experts", params={"tag": catalog["tag"], "sort": sort, "limit": 100}).json()
    seen: list[int] = []
    cursor = None
    pages = 0
    while True:
        params: dict[str, Any] = {"tag": catalog["tag"], "sort": sort, "limit": 2}
        if cursor:
            params["cursor"] = cursor
        page = reg.get("/experts", params=params).json()
        assert page["count"] == 6
        seen += ids(page)
        pages += 1
        cursor = page["next"]
        if cursor is None:
            break
    assert pages == 3
    assert seen == ids(whole)


def test_bad_list_parameters(reg: Reg) -> None:
    for params, field in [
        ({"cursor": "not-a-cursor"}, "cursor"),
        ({"limit": 0}, "limit"),
        ({"limit": 5000}, "limit"),
        ({"sort": "password"}, "sort"),
        ({"backbone_hash": "xyz"}, "backbone_hash"),
        ({"min_success_rate": 2}, "min_success_rate"),
    ]:
        r = reg.get("/experts", params=params)
        assert r.status_code == 422, (params, r.text)
        body = error_of(r)
        assert body["error"] == "invalid_request" and body["field"] == field, body


def test_get_unknown_and_malformed_ids(reg: Reg) -> None:
    r = reg.get("/experts/987654")
    assert r.status_code == 404 and error_of(r)["error"] == "not_found"
    r = reg.get("/experts/abc")
    assert r.status_code == 422 and error_of(r)["field"] == "expert_id"
    r = reg.get("/experts/987654/file")
    assert r.status_code == 404 and error_of(r)["error"] == "not_found"
    r = reg.http.delete(f"{reg.api}/experts/987654", headers=reg.admin)
    assert r.status_code == 404 and error_of(r)["error"] == "not_found"
    r = reg.http.delete(f"{reg.api}/experts/987654", params={"purge": "true"}, headers=reg.admin)
    assert r.status_code == 404 and error_of(r)["error"] == "not_found"
    r = reg.http.put(f"{reg.api}/experts/1")
    assert r.status_code == 405 and error_of(r)["error"] == "method_not_allowed"
    r = reg.get("/no/such/route")
    assert r.status_code == 404 and error_of(r)["error"] == "not_found"


# --------------------------------------------------------------------------- download
@pytest.fixture(scope="module")
def stored(reg: Reg) -> dict[str, Any]:
    path = reg.expert_file(unique_task(), extra_bytes=300_000, seed=5)
    record = reg.upload_ok(path, None)
    record["bytes"] = path.read_bytes()
    return record


def test_download_whole_file(reg: Reg, stored: dict[str, Any]) -> None:
    r = reg.get(f"/experts/{stored['id']}/file")
    assert r.status_code == 200
    assert r.content == stored["bytes"]
    assert hashlib.sha256(r.content).hexdigest() == stored["sha256"]
    assert r.headers["etag"] == f'"{stored["sha256"]}"'
    assert r.headers["content-length"] == str(len(stored["bytes"]))
    assert r.headers["accept-ranges"] == "bytes"
    assert r.headers["content-type"] == "application/octet-stream"


def test_head(reg: Reg, stored: dict[str, Any]) -> None:
    r = reg.http.head(f"{reg.api}/experts/{stored['id']}/file")
    assert r.status_code == 200 and r.content == b""
    assert r.headers["content-length"] == str(len(stored["bytes"]))
    assert r.headers["etag"] == f'"{stored["sha256"]}"'


def test_if_none_match_gives_304(reg: Reg, stored: dict[str, Any]) -> None:
    etag = f'"{stored["sha256"]}"'
    r = reg.get(f"/experts/{stored['id']}/file", headers={"If-None-Match": etag})
    assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == etag
    r = reg.get(f"/experts/{stored['id']}/file", headers={"If-None-Match": '"0000", ' + etag})
    assert r.status_code == 304
    r = reg.get(f"/experts/{stored['id']}/file", headers={"If-None-Match": '"deadbeef"'})
    assert r.status_code == 200 and r.content == stored["bytes"]


@pytest.mark.parametrize(
    ("header", "start", "end"),
    [("bytes=0-99", 0, 100), ("bytes=1000-", 1000, None), ("bytes=-500", -500, None), ("bytes=10-99999999", 10, None)],
)
def test_single_range_gives_206(reg: Reg, stored: dict[str, Any], header: str, start: int, end: int | None) -> None:
    data: bytes = stored["bytes"]
    want = data[start:end] if end is not None else data[start:]
    r = reg.get(f"/experts/{stored['id']}/file", headers={"Range": header})
    assert r.status_code == 206, r.text
    assert r.content == want
    assert r.headers["content-length"] == str(len(want))
    first = start if start >= 0 else len(data) + start
    assert r.headers["content-range"] == f"bytes {first}-{first + len(want) - 1}/{len(data)}"


def test_resume_download_with_range_reassembles_the_file(reg: Reg, stored: dict[str, Any]) -> None:
    url = f"/experts/{stored['id']}/file"
    head = reg.get(url, headers={"Range": "bytes=0-65535"}).content
    rest = reg.get(url, headers={"Range": f"bytes={len(head)}-", "If-Range": f'"{stored["sha256"]}"'}).content
    assert hashlib.sha256(head + rest).hexdigest() == stored["sha256"]


def test_range_past_the_end_is_416(reg: Reg, stored: dict[str, Any]) -> None:
    size = len(stored["bytes"])
    r = reg.get(f"/experts/{stored['id']}/file", headers={"Range": f"bytes={size}-"})
    assert r.status_code == 416 and r.headers["content-range"] == f"bytes */{size}"


def test_unusable_ranges_serve_the_whole_file(reg: Reg, stored: dict[str, Any]) -> None:
    for header in ("bytes=0-1,5-9", "items=0-1", "bytes=9-2"):
        r = reg.get(f"/experts/{stored['id']}/file", headers={"Range": header})
        assert r.status_code == 200 and r.content == stored["bytes"], header
    stale = reg.get(f"/experts/{stored['id']}/file", headers={"Range": "bytes=0-9", "If-Range": '"other"'})
    assert stale.status_code == 200 and len(stale.content) == len(stored["bytes"])


# --------------------------------------------------------------------------- yank and purge
def test_yank_needs_admin_and_hides_from_lists(reg: Reg) -> None:
    task = unique_task()
    e = reg.upload_ok(reg.expert_file(task), None)
    assert reg.http.delete(f"{reg.api}/experts/{e['id']}").status_code == 401
    r = reg.http.delete(f"{reg.api}/experts/{e['id']}", headers=reg.writer)
    assert r.status_code == 403 and error_of(r)["error"] == "forbidden"
    r = reg.http.delete(f"{reg.api}/experts/{e['id']}", headers=reg.admin)
    assert r.status_code == 200 and r.json()["yanked"] is True and r.json()["yanked_at"]
    assert reg.get("/experts", params={"instruction": task}).json()["count"] == 0
    assert reg.get("/experts", params={"instruction": task, "include_yanked": "true"}).json()["count"] == 1
    # Robots that pinned it can still fetch it by id.
    assert reg.get(f"/experts/{e['id']}").json()["yanked"] is True
    assert reg.get(f"/experts/{e['id']}/file").status_code == 200
    # A new upload for the task gets the next version, not a reused one.
    assert reg.upload_ok(reg.expert_file(task, seed=3), None)["version"] == 2


def test_purge_deletes_row_evaluations_and_unused_blob(reg: Reg) -> None:
    before = reg.snapshot()
    e = reg.upload_ok(reg.expert_file(unique_task(), seed=404, extra_bytes=1234), None)
    r = reg.post(
        f"/experts/{e['id']}/evaluations",
        json={"suite": "s", "task": "t", "episodes": 4, "successes": 2},
        headers=reg.writer,
    )
    assert r.status_code == 201
    r = reg.http.delete(f"{reg.api}/experts/{e['id']}", params={"purge": "true"}, headers=reg.admin)
    assert r.status_code == 200, r.text
    assert reg.get(f"/experts/{e['id']}").status_code == 404
    assert reg.get(f"/experts/{e['id']}/evaluations").status_code == 404
    reg.assert_nothing_left(before)


def test_purge_keeps_a_blob_another_expert_uses(reg: Reg) -> None:
    path = reg.expert_file(header_metadata=False, seed=405)
    a = reg.upload_ok(path, meta(reg, unique_task()))
    b = reg.upload_ok(path, meta(reg, unique_task()))
    assert (
        reg.http.delete(f"{reg.api}/experts/{a['id']}", params={"purge": "true"}, headers=reg.admin).status_code == 200
    )
    r = reg.get(f"/experts/{b['id']}/file")
    assert r.status_code == 200 and hashlib.sha256(r.content).hexdigest() == b["sha256"]


def test_make_expert_file_factory_is_what_we_think(tmp_path: Path) -> None:
    """Guard for the tests above: distinct seeds give distinct bytes, equal seeds equal bytes."""
    a = make_expert_file(tmp_path / "a", seed=1).read_bytes()
    b = make_expert_file(tmp_path / "b", seed=1).read_bytes()
    c = make_expert_file(tmp_path / "c", seed=2).read_bytes()
    assert a == b != c
