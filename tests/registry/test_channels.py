"""Release channels on a real server, on SQLite and on PostgreSQL: gates, moves, the history, long polls, signatures.

Each test makes its own backbone (channels are per backbone), so the shared ``reg`` server's other
tests never see these channels and these tests never depend on what else the catalog holds.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import uuid
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import text

from manager.signing import approval_payload, create_key, load_signing_key
from registry.db import make_engine
from tests.registry.conftest import Reg, error_of
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import REPO, base_env

TASK = "open the top drawer of the cabinet"


def _backbone(reg: Reg) -> str:
    bb = fake_backbone_hash(f"channels-{uuid.uuid4().hex}")
    r = reg.post("/backbones", json={"hash": bb, "name": "channels-vla"}, headers=reg.admin)
    assert r.status_code == 201, r.text
    return bb


def _expert(reg: Reg, bb: str, task: str = TASK, seed: int | None = None) -> dict[str, Any]:
    path = make_expert_file(
        reg.workdir / f"c-{uuid.uuid4().hex[:10]}.safetensors",
        instruction=task,
        backbone_hash=bb,
        seed=seed if seed is not None else uuid.uuid4().int % 10**6,
    )
    return reg.upload_ok(path)


def _evaluate(
    reg: Reg,
    expert: dict[str, Any],
    successes: int,
    episodes: int,
    base: int | None,
    *,
    suite: str = "coral-tabletop",
    backbone: str | None = None,
) -> None:
    details: dict[str, Any] = {"backbone_hash": backbone or expert["backbone_hash"]}
    if base is not None:
        details.update(
            base_episodes=episodes,
            base_successes=base,
            base_success_rate=base / episodes,
            gain=successes / episodes - base / episodes,
        )
    r = reg.post(
        f"/experts/{expert['id']}/evaluations",
        headers=reg.writer,
        json={"suite": suite, "task": "drawer", "episodes": episodes, "successes": successes, "details": details},
    )
    assert r.status_code == 201, r.text


def _admin(reg: Reg) -> tuple[str, dict[str, str]]:
    name = f"release-{uuid.uuid4().hex[:8]}"
    r = reg.post("/tokens", json={"name": name, "scope": "admin"}, headers=reg.admin)
    assert r.status_code == 201, r.text
    return name, {"Authorization": f"Bearer {r.json()['token']}"}


def _state(reg: Reg, bb: str, name: str) -> httpx.Response:
    r = reg.get(f"/backbones/{bb}/channels/{name}")
    assert r.status_code == 200, r.text
    return r


def _points_at(reg: Reg, bb: str, name: str, task: str = TASK) -> int | None:
    entries = [e for e in _state(reg, bb, name).json()["entries"] if e["task_instruction"] == task]
    assert len(entries) <= 1
    return entries[0]["expert"]["id"] if entries and entries[0]["expert"] else None


def test_the_gate_refuses_an_expert_that_does_not_beat_the_base_and_accepts_one_that_does(reg: Reg) -> None:
    bb = _backbone(reg)
    first, close, better, short = (_expert(reg, bb) for _ in range(4))
    _evaluate(reg, first, 20, 40, base=20)
    _evaluate(reg, close, 30, 40, base=28)  # +0.05, but 40 episodes cannot tell that from no gain
    _evaluate(reg, better, 36, 40, base=20)  # +0.40, interval well above zero
    _evaluate(reg, short, 10, 10, base=2)
    gate = {"suite": "coral-tabletop", "min_episodes": 40, "min_gain": 0.05}
    r = reg.http.put(f"{reg.api}/backbones/{bb}/channels/stable/gate", json=gate, headers=reg.admin)
    assert r.status_code == 200, r.text
    assert r.json()["min_gain"] == 0.05 and r.json()["confidence"] == 0.95

    r = reg.post(
        "/channels/set",
        json={"expert_id": first["id"], "channel": "stable", "reason": "first release"},
        headers=reg.admin,
    )
    assert r.status_code == 200, r.text
    assert r.json()["event"]["action"] == "set" and r.json()["gate"]["passed"] is False  # recorded, not enforced

    r = reg.post("/channels/promote", json={"expert_id": close["id"], "channel": "stable"}, headers=reg.admin)
    assert r.status_code == 409, r.text  # the request is right; the expert's evaluations do not allow it (yet)
    err = error_of(r)
    assert err["error"] == "gate_failed" and err["field"] == "expert_id"
    # It says which rule and with what numbers.
    assert "min_gain" in err["detail"] and "30/40" in err["detail"] and "28/40" in err["detail"]
    assert "interval" in err["detail"] and "does not exclude zero" in err["detail"]
    assert _points_at(reg, bb, "stable") == first["id"]

    r = reg.post("/channels/promote", json={"expert_id": short["id"], "channel": "stable"}, headers=reg.admin)
    assert r.status_code == 409 and "10 episodes (needs >= 40)" in error_of(r)["detail"]

    dry = reg.get(f"/experts/{better['id']}/gate", params={"channel": "stable"}).json()
    assert dry["passed"] is True and {x["rule"] for x in dry["rules"]} >= {"min_episodes", "min_gain", "same_backbone"}
    assert _points_at(reg, bb, "stable") == first["id"]  # a check changes nothing

    r = reg.post(
        "/channels/promote",
        json={"expert_id": better["id"], "channel": "stable", "reason": "beats the base"},
        headers=reg.admin,
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["gate"]["passed"] is True and body["event"]["from_expert_id"] == first["id"]
    assert body["entry"]["expert"]["sha256"] == better["sha256"]
    assert _points_at(reg, bb, "stable") == better["id"]


def test_gate_rules_on_backbone_suite_and_liveness(reg: Reg) -> None:
    bb = _backbone(reg)
    other_suite, elsewhere, yanked, no_base = (_expert(reg, bb) for _ in range(4))
    _evaluate(reg, other_suite, 40, 40, base=0, suite="libero_goal")
    _evaluate(reg, elsewhere, 40, 40, base=0, backbone=fake_backbone_hash("another backbone"))
    _evaluate(reg, yanked, 40, 40, base=0)
    _evaluate(reg, no_base, 40, 40, base=None)
    assert reg.http.delete(f"{reg.api}/experts/{yanked['id']}", headers=reg.admin).status_code == 200
    r = reg.http.put(
        f"{reg.api}/backbones/{bb}/channels/stable/gate",
        headers=reg.admin,
        json={"suite": "coral-tabletop", "min_success_rate": 0.5, "min_gain": 0.0},
    )
    assert r.status_code == 200, r.text
    cases = {
        other_suite["id"]: "no evaluation on suite 'coral-tabletop'",
        elsewhere["id"]: "ran on backbone",
        yanked["id"]: "the expert is yanked",
        no_base["id"]: "carries no base numbers",
    }
    for expert_id, says in cases.items():
        r = reg.post("/channels/promote", json={"expert_id": expert_id, "channel": "stable"}, headers=reg.admin)
        assert r.status_code == 409 and error_of(r)["error"] == "gate_failed", r.text
        assert says in error_of(r)["detail"], (says, r.text)
    # A channel without a gate takes any live expert; a yanked one never.
    ok = reg.post("/channels/promote", json={"expert_id": no_base["id"], "channel": "canary"}, headers=reg.admin)
    assert ok.status_code == 200 and ok.json()["gate"]["rules"] == []
    r = reg.post(
        "/channels/set", json={"expert_id": yanked["id"], "channel": "canary", "reason": "x"}, headers=reg.admin
    )
    assert r.status_code == 409 and error_of(r)["field"] == "expert_id"
    # `set` bypasses the gate, so its schema requires the reason for the history.
    r = reg.post("/channels/set", json={"expert_id": no_base["id"], "channel": "stable"}, headers=reg.admin)
    assert r.status_code == 422 and error_of(r)["field"] == "reason"


def test_moves_need_an_admin_token_and_reads_are_open(reg: Reg) -> None:
    bb = _backbone(reg)
    x = _expert(reg, bb)
    body = {"expert_id": x["id"], "channel": "stable"}
    assert reg.post("/channels/promote", json=body).status_code == 401
    for headers in (reg.reader, reg.writer):
        assert error_of(reg.post("/channels/promote", json=body, headers=headers))["error"] == "forbidden"
    assert (
        reg.http.put(f"{reg.api}/backbones/{bb}/channels/stable/gate", json={}, headers=reg.writer).status_code == 403
    )
    assert reg.post("/channels/promote", json=body, headers=reg.admin).status_code == 200
    assert reg.get(f"/backbones/{bb}/channels").json()["count"] == 1
    assert reg.get(f"/backbones/{bb}/channel-history").json()["count"] == 1
    assert reg.get(f"/backbones/{fake_backbone_hash('nobody')}/channels/stable").status_code == 404
    assert (
        error_of(reg.post("/channels/promote", json={**body, "channel": "Not A Name"}, headers=reg.admin))["field"]
        == "channel"
    )


def test_the_history_after_a_sequence_of_moves_is_kept_and_append_only(reg: Reg) -> None:
    bb = _backbone(reg)
    actor, headers = _admin(reg)
    a, b, c = (_expert(reg, bb) for _ in range(3))
    name = "canary"
    moves = [
        ("set", {"expert_id": a["id"], "channel": name, "reason": "baseline"}),
        ("promote", {"expert_id": b["id"], "channel": name, "reason": "try b"}),
        ("promote", {"expert_id": c["id"], "channel": name}),
        (
            "rollback",
            {"backbone_hash": bb, "task_instruction": TASK.upper() + "!", "channel": name, "reason": "c regressed"},
        ),
        ("rollback", {"backbone_hash": bb, "task_instruction": TASK, "channel": name, "reason": "b too"}),
    ]
    for action, body in moves:
        r = reg.post(f"/channels/{action}", json=body, headers=headers)
        assert r.status_code == 200, (action, r.text)
    assert _points_at(reg, bb, name) == a["id"]
    r = reg.post(
        "/channels/rollback", json={"backbone_hash": bb, "task_instruction": TASK, "channel": name}, headers=headers
    )
    assert r.status_code == 409 and "no earlier expert" in error_of(r)["detail"]
    # Promoting what it already runs is refused (and is no move).
    assert (
        reg.post("/channels/promote", json={"expert_id": a["id"], "channel": name}, headers=headers).status_code == 409
    )

    page = reg.get(f"/backbones/{bb}/channel-history", params={"channel": name}).json()
    assert page["count"] == 5
    got = [(e["action"], e["from_expert_id"], e["to_expert_id"], e["actor"], e["reason"]) for e in page["data"]]
    assert got == [
        ("rollback", b["id"], a["id"], actor, "b too"),
        ("rollback", c["id"], b["id"], actor, "c regressed"),
        ("promote", b["id"], c["id"], actor, None),
        ("promote", a["id"], b["id"], actor, "try b"),
        ("set", None, a["id"], actor, "baseline"),
    ]
    assert [e["to_sha256"] for e in page["data"]] == [a["sha256"], b["sha256"], c["sha256"], b["sha256"], a["sha256"]]
    stamps = [datetime.fromisoformat(e["created_at"]) for e in page["data"]]
    assert stamps == sorted(stamps, reverse=True)
    # Pages follow the cursor, newest first.
    first = reg.get(f"/backbones/{bb}/channel-history", params={"limit": 2}).json()
    second = reg.get(f"/backbones/{bb}/channel-history", params={"limit": 2, "cursor": first["next"]}).json()
    assert [e["id"] for e in first["data"] + second["data"]] == [e["id"] for e in page["data"][:4]]

    # The database itself refuses to rewrite or delete the history, whoever asks.
    url = reg.live.database_url or f"sqlite:///{reg.live.data_dir / 'coral.db'}"
    engine = make_engine(url)
    try:
        for sql in (
            "UPDATE channel_events SET reason = 'rewritten' WHERE backbone_hash = :bb",
            "DELETE FROM channel_events WHERE backbone_hash = :bb",
        ):
            with pytest.raises(Exception, match="append-only"), engine.begin() as conn:
                conn.execute(text(sql), {"bb": bb})
    finally:
        engine.dispose()
    assert reg.get(f"/backbones/{bb}/channel-history").json()["count"] == 5


def test_a_long_poll_answers_a_move_at_once_and_304_when_nothing_moves(reg: Reg) -> None:
    bb = _backbone(reg)
    a, b = _expert(reg, bb), _expert(reg, bb)
    assert (
        reg.post("/channels/promote", json={"expert_id": a["id"], "channel": "stable"}, headers=reg.admin).status_code
        == 200
    )
    first = _state(reg, bb, "stable")
    etag = first.headers["etag"]
    url = f"/backbones/{bb}/channels/stable"
    assert reg.get(url, headers={"If-None-Match": etag}).status_code == 304
    t0 = time.monotonic()
    idle = reg.get(url, params={"wait": 1}, headers={"If-None-Match": etag})
    assert idle.status_code == 304 and time.monotonic() - t0 >= 0.9
    # An evaluation or another channel's move is no change of this channel.
    _evaluate(reg, a, 5, 10, base=5)
    assert (
        reg.post("/channels/promote", json={"expert_id": b["id"], "channel": "canary"}, headers=reg.admin).status_code
        == 200
    )
    assert reg.get(url, headers={"If-None-Match": etag}).status_code == 304

    got: dict[str, Any] = {}

    def poll() -> None:
        with httpx.Client(timeout=60) as c:
            got["response"] = c.get(reg.api + url, params={"wait": 30}, headers={"If-None-Match": etag})
            got["at"] = time.monotonic()

    waiter = threading.Thread(target=poll)
    waiter.start()
    time.sleep(1.0)  # the poll is waiting
    moved_at = time.monotonic()
    assert (
        reg.post("/channels/promote", json={"expert_id": b["id"], "channel": "stable"}, headers=reg.admin).status_code
        == 200
    )
    waiter.join(30)
    r = got["response"]
    assert r.status_code == 200 and r.headers["etag"] != etag
    assert r.json()["entries"][0]["expert"]["id"] == b["id"]
    assert got["at"] - moved_at < 5.0


def test_signed_promotions_store_and_serve_the_approval(reg: Reg, tmp_path: Path) -> None:
    bb = _backbone(reg)
    a, b = _expert(reg, bb), _expert(reg, bb)
    key = load_signing_key(create_key("team", tmp_path).private_path)

    def signed(expert: dict[str, Any], channel: str, **kw: Any) -> dict[str, str]:
        payload = approval_payload(
            sha256=expert["sha256"], backbone_hash=bb, task=expert["task_instruction"], channel=channel, **kw
        )
        sig = key.sign(payload)
        return {"public_key": sig.public_key, "payload": sig.payload, "signature": sig.signature}

    r = reg.http.put(
        f"{reg.api}/backbones/{bb}/channels/stable/gate", json={"require_signature": True}, headers=reg.admin
    )
    assert r.status_code == 200
    r = reg.post("/channels/promote", json={"expert_id": a["id"], "channel": "stable"}, headers=reg.admin)
    assert r.status_code == 409 and error_of(r)["error"] == "gate_failed" and "signature" in error_of(r)["detail"]
    bad = [
        ({**signed(a, "stable"), "payload": signed(b, "stable")["payload"]}, "does not verify"),
        (signed(b, "stable"), "approves something else"),
        (signed(a, "canary"), "approves something else"),
        (signed(a, "stable", signed_at=datetime.now(timezone.utc) - timedelta(hours=3)), "within the last"),
    ]
    for sig, says in bad:
        r = reg.post(
            "/channels/promote", json={"expert_id": a["id"], "channel": "stable", "signature": sig}, headers=reg.admin
        )
        assert r.status_code == 422 and error_of(r)["field"] == "signature" and says in error_of(r)["detail"], r.text
    sig = signed(a, "stable")
    r = reg.post(
        "/channels/promote", json={"expert_id": a["id"], "channel": "stable", "signature": sig}, headers=reg.admin
    )
    assert r.status_code == 200, r.text
    assert r.json()["event"]["signature_key_id"] == key.public.key_id
    entry = _state(reg, bb, "stable").json()["entries"][0]
    assert [(s["payload"], s["signature"], s["key_id"]) for s in entry["signatures"]] == [
        (sig["payload"], sig["signature"], key.public.key_id)
    ]
    listed = reg.get(f"/experts/{a['id']}/signatures").json()
    assert listed["count"] == 1 and listed["data"][0]["public_key"] == key.public.b64
    # A rollback reuses the approval the expert was promoted with; the channel requires one.
    r = reg.post(
        "/channels/promote",
        json={"expert_id": b["id"], "channel": "stable", "signature": signed(b, "stable")},
        headers=reg.admin,
    )
    assert r.status_code == 200, r.text
    r = reg.post(
        "/channels/rollback",
        json={"backbone_hash": bb, "task_instruction": TASK, "channel": "stable"},
        headers=reg.admin,
    )
    assert r.status_code == 200 and r.json()["entry"]["signatures"][0]["signature"] == sig["signature"]


def test_the_history_survives_backup_and_restore_and_force_cannot_erase_it(reg: Reg, tmp_path: Path) -> None:
    bb = _backbone(reg)
    a, b = _expert(reg, bb), _expert(reg, bb)
    for body in ({"expert_id": a["id"], "channel": "stable"}, {"expert_id": b["id"], "channel": "stable"}):
        assert reg.post("/channels/promote", json=body, headers=reg.admin).status_code == 200
    archive = tmp_path / "coral.tar"
    reg.live.cli("backup", str(archive))
    restored = tmp_path / "restored"
    env_url = {"CORAL_DATABASE_URL": ""}  # the restore goes to the new data dir's SQLite, whatever the server uses
    res = subprocess.run(
        [sys.executable, "-m", "registry.cli", "restore", str(archive), "--data-dir", str(restored)],
        env=base_env(**env_url),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    engine = make_engine(f"sqlite:///{restored / 'coral.db'}")
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                text("SELECT action, to_expert_id FROM channel_events WHERE backbone_hash = :bb ORDER BY id"),
                {"bb": bb},
            ).all()
            pointer = conn.execute(
                text("SELECT expert_id FROM channels WHERE backbone_hash = :bb"), {"bb": bb}
            ).scalar()
    finally:
        engine.dispose()
    assert [tuple(r) for r in rows] == [("promote", a["id"]), ("promote", b["id"])] and pointer == b["id"]
    again = subprocess.run(
        [sys.executable, "-m", "registry.cli", "restore", str(archive), "--data-dir", str(restored), "--force"],
        env=base_env(**env_url),
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert again.returncode == 1 and "append-only: --force cannot replace it" in again.stderr, again.stderr
    assert "Traceback" not in again.stderr
