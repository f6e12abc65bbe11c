"""Network faults between a robot and the registry (a loopback proxy): a connection reset, truncated
or stalled mid-body, an evaluation post whose answer is lost, an upload cut on its way up.

``coral-pull`` resumes, or fails with its documented exit status (3: registry unreachable) keeping
what it has; nothing corrupt is ever used; evaluation posts are recorded exactly once, through the
client's retries and through the outbox. Run alone: ``pytest -m faults``.
"""

from __future__ import annotations

import hashlib
import json
import random
import subprocess
import sys
import uuid
from pathlib import Path

import httpx
import pytest

from tests.reliability.fault_scenarios import FAULTS, Stack, Tally, _big_expert, run_rounds
from tests.reliability.faultkit import Cut, TcpFaultProxy
from tests.support.server import REPO, base_env

pytestmark = pytest.mark.faults


@pytest.mark.parametrize("fault", ["net_reset", "net_truncate", "net_stall", "eval_reset", "upload_reset"])
def test_network_fault_rounds(sqlite_faults: Stack, fault: str) -> None:
    tally = run_rounds(sqlite_faults, FAULTS[fault], 2)
    assert tally.clean and not tally.notes, json.dumps(tally.to_dict(), indent=1)
    assert any(k in tally.statuses for k in ("reset", "cut", "timeout")), tally.statuses  # the fault did happen


def _coral_pull(*args: str, cache: Path) -> subprocess.CompletedProcess[str]:
    env = base_env(CORAL_CACHE_DIR=str(cache), CORAL_RETRIES="2", CORAL_TIMEOUT="5")
    return subprocess.run(
        [sys.executable, "-m", "manager.cli", *args, "-q"],
        env=env,
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )


def test_coral_pull_resumes_or_exits_3(sqlite_faults: Stack) -> None:
    st = sqlite_faults
    expert_id = _big_expert(st, Tally("coral-pull", st.backend), random.Random(3))
    sha = st.acked[expert_id]
    # Every connection reset after 300 KB of its answer: each attempt keeps its bytes, so the pull goes on.
    cache = st.workdir / f"pull-cache-{uuid.uuid4().hex[:6]}"
    with TcpFaultProxy(st.live.port, lambda n: Cut("reset", 300_000)) as proxy:
        res = _coral_pull("expert", str(expert_id), "--registry", proxy.url, cache=cache)
        assert res.returncode == 0, (res.returncode, res.stderr)
        assert proxy.connections >= 5  # resumed across the cuts
    assert hashlib.sha256(Path(res.stdout.strip().splitlines()[-1]).read_bytes()).hexdigest() == sha
    # 300 KB, then every connection reset before any byte of a body: the documented exit status 3.
    cache = st.workdir / f"pull-cache-{uuid.uuid4().hex[:6]}"
    with TcpFaultProxy(st.live.port, lambda n: Cut("reset", 300_000 if n == 1 else 100)) as proxy:
        res = _coral_pull("expert", str(expert_id), "--registry", proxy.url, cache=cache)
    assert res.returncode == 3, (res.returncode, res.stderr)
    assert res.stderr.startswith("coral-pull: [registry_unavailable]"), res.stderr
    partials = list((cache / "partial").glob("*.partial"))
    assert partials and partials[0].stat().st_size > 0  # kept for the next pull
    offline = _coral_pull("expert", str(expert_id), "--offline", cache=cache)
    assert offline.returncode == 3, offline.stderr  # not in the cache: a partial file is never used
    ok = _coral_pull("expert", str(expert_id), "--registry", st.live.url, cache=cache)
    assert ok.returncode == 0, ok.stderr
    path = Path(ok.stdout.strip().splitlines()[-1])
    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha


def test_outbox_posts_exactly_once(sqlite_faults: Stack, tmp_path: Path) -> None:
    """A result that could not be posted waits in the outbox; flushes that are cut, repeated or
    interrupted after the registry answered record it once."""
    from manager.client import RegistryClient
    from sim_eval.outbox import Outbox

    st = sqlite_faults
    expert_id = next(iter(st.acked)) if st.acked else int(st.upload(*st.new_file(random.Random(4))).body["id"])
    token = st.writer["Authorization"].split()[1]
    outbox = Outbox(tmp_path / "outbox.jsonl")
    job = f"outbox-{uuid.uuid4().hex}"
    payload = {"suite": "coral-tabletop", "task": "fault", "episodes": 4, "successes": 2, "job_id": job}

    with TcpFaultProxy(st.live.port, lambda n: Cut("reset", 0)) as down:  # every answer lost

        def post_down(url: str, eid: int, body: dict[str, object]) -> object:
            with RegistryClient(down.url, token, retries=2, backoff=0.01, max_backoff=0.05) as client:
                return client.post_evaluation(eid, body)

        outbox.add(registry=st.live.url, expert_id=expert_id, payload=payload, error="queued by the test")
        report = outbox.flush(post_down)
    assert report.posted == 0 and report.kept == 1  # the registry may have recorded it; the outbox keeps it

    def post(url: str, eid: int, body: dict[str, object]) -> object:
        with RegistryClient(st.live.url, token, retries=2) as client:
            return client.post_evaluation(eid, body)

    assert outbox.flush(post).posted == 1
    outbox.add(registry=st.live.url, expert_id=expert_id, payload=payload, error="a flush interrupted after the answer")
    assert outbox.flush(post).posted == 1
    evals = httpx.get(f"{st.live.api}/experts/{expert_id}/evaluations", params={"limit": 500}, timeout=30).json()[
        "data"
    ]
    assert sum(1 for e in evals if e["job_id"] == job) == 1
    st.evaluations[job] = expert_id
