"""Storage faults: a really full disk (tmpfs), fsync failing with EIO (libfiu), an S3 bucket that fails.

Every answer while the fault lasts is a documented 507 (with the bytes needed and free) or 503 (with
``Retry-After``); nothing is half-written (no temp file, no orphan blob, no stale intent, no unfinished
multipart upload); once the fault is lifted the same request succeeds, without restarting anything.
Run alone: ``pytest -m faults``.
"""

from __future__ import annotations

import json
import random

import httpx
import pytest

from tests.reliability.fault_scenarios import FAULTS, Stack, Tally, run_rounds
from tests.reliability.faultkit import audit

pytestmark = pytest.mark.faults

MB = 1_000_000


def _assert_clean(tally: Tally) -> None:
    assert tally.clean, json.dumps(tally.to_dict(), indent=1)
    assert not tally.notes, tally.notes


def test_full_disk_answers_507_with_bytes_needed_and_free(sqlite_faults: Stack) -> None:
    """The reported case: 8.4 MB experts uploaded one after another until the data dir's disk is full."""
    st = sqlite_faults
    assert st.tmpfs is not None
    rng = random.Random(7)
    listed_before = len(httpx.get(f"{st.live.api}/experts", params={"limit": 500}, timeout=30).json()["data"])
    files = [st.new_file(rng, size=8_400_000) for _ in range(4)]
    st.tmpfs.fill(leave=int(2.5 * 8.4 * MB))  # room for two of them
    answers = [st.upload(p, i) for p, i in files]
    statuses = [a.status for a in answers]
    assert statuses[:2] == [201, 201] and statuses[2:] == [507, 507], [a.kind for a in answers]
    for a, (path, _) in zip(answers[2:], files[2:], strict=True):
        assert a.code == "insufficient_storage" and a.retry_after is None
        detail = a.body["detail"]
        assert f"needs 8.4 MB ({path.stat().st_size:,} bytes)" in detail, detail
        assert "free" in detail and "coral gc" in detail and "coral fsck" in detail and "How to fix" in detail, detail
    # Nothing half-written: two more listed, no temp file, no intent, the server healthy.
    listed = httpx.get(f"{st.live.api}/experts", params={"limit": 500}, timeout=30).json()["data"]
    assert len(listed) == listed_before + 2
    found = audit(st.audit_env)
    assert found.temp_files == [] and found.intents == 0 and found.orphan_blobs == [], found
    assert st.healthy()
    st.tmpfs.release()
    again = st.upload(*files[2])
    assert again.status == 201, again.kind
    # Give the tmpfs its room back for the other tests.
    for a in [*answers[:2], again]:
        expert_id = int(a.body["id"])
        r = httpx.delete(f"{st.live.api}/experts/{expert_id}", params={"purge": "true"}, headers=st.admin, timeout=30)
        assert r.status_code == 200, r.text
        st.acked.pop(expert_id)


def test_client_reports_507_at_once(sqlite_faults: Stack) -> None:
    """The robot's client does not retry a 507: the disk will not empty itself."""
    from manager.client import RegistryClient
    from manager.errors import RegistryStorageFullError, RegistryUnavailableError

    st = sqlite_faults
    assert st.tmpfs is not None
    path, instruction = st.new_file(random.Random(8), size=2_000_000)
    st.tmpfs.fill()
    try:
        with RegistryClient(st.live.url, st.writer["Authorization"].split()[1], retries=4) as client:
            with pytest.raises(RegistryStorageFullError) as info:
                client.push_expert(path, task_instruction=instruction, backbone_hash=st.backbone, alpha=8.0)
            assert client.requests_sent == 1
    finally:
        st.tmpfs.release()
    assert isinstance(info.value, RegistryUnavailableError)  # an evaluation job keeps its result for later
    assert info.value.code == "insufficient_storage" and "How to fix" in str(info.value)


@pytest.mark.parametrize("fault", ["disk_full", "io_error"])
def test_storage_fault_rounds(fault_stack: Stack, fault: str) -> None:
    tally = run_rounds(fault_stack, FAULTS[fault], 2)
    _assert_clean(tally)
    expected = "507 insufficient_storage" if fault == "disk_full" else "503"
    assert any(k.startswith(expected) for k in tally.statuses), tally.statuses  # the fault did happen


@pytest.mark.parametrize("fault", ["s3_5xx", "s3_slow", "s3_drop_part", "s3_reset"])
def test_s3_fault_rounds(pg_s3_faults: Stack, fault: str) -> None:
    tally = run_rounds(pg_s3_faults, FAULTS[fault], 1 if fault == "s3_slow" else 2)
    _assert_clean(tally)
    assert pg_s3_faults.s3 is not None and pg_s3_faults.s3.applied, "no fault was injected"
    if fault == "s3_drop_part":
        assert tally.statuses["503 storage_unavailable"] >= 2, tally.statuses  # each lost part refuses its upload


def test_s3_download_while_bucket_fails_is_503(pg_s3_faults: Stack) -> None:
    """A download of an S3 blob while every bucket request fails: a 503 before any byte, never a cut body."""
    from tests.reliability.faultkit import S3Rule

    st = pg_s3_faults
    assert st.s3 is not None
    expert_id = next(iter(st.acked)) if st.acked else None
    if expert_id is None:
        a = st.upload(*st.new_file(random.Random(9)))
        assert a.ok
        expert_id = int(a.body["id"])
    st.s3.set_rules(S3Rule(lambda m, t: True, "status", status=503))
    try:
        answer, body = st.download(expert_id, timeout=120)
    finally:
        st.s3.clear()
    assert answer.status == 503 and answer.code == "storage_unavailable" and answer.retry_after, answer
    assert body == b""
    ok, data = st.download(expert_id)
    assert ok.status == 200 and data
