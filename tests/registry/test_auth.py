"""Tokens: the CLI on the server's machine, the admin API, scopes, revocation, hash-only storage.

This module's servers run with ``CORAL_REQUIRE_READ_TOKEN=1`` (``strict_reg``);
the open-read behaviour is checked on the session's default registry.
"""

from __future__ import annotations

import hashlib
import re
import uuid

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.registry.conftest import Reg, error_of
from tests.support.server import LiveRegistry

TOKEN_RE = re.compile(r"^coral_[A-Za-z0-9_-]{40,}$")


@pytest.fixture
def reg(strict_reg: Reg) -> Reg:
    """This module's tests run on the servers that require read tokens."""
    return strict_reg


def db_url(reg: Reg) -> str:
    return reg.live.database_url or f"sqlite:///{reg.live.data_dir / 'coral.db'}"


def test_only_the_hash_is_stored(reg: Reg) -> None:
    name = f"secret-{uuid.uuid4().hex[:6]}"
    token = reg.live.token("read", name=name)
    engine = create_engine(db_url(reg))
    try:
        with engine.connect() as conn:
            row = conn.execute(text("SELECT * FROM api_tokens WHERE name = :n"), {"n": name}).mappings().one()
    finally:
        engine.dispose()
    assert row["token_hash"] == hashlib.sha256(token.encode()).hexdigest()
    assert all(token not in str(v) for v in row.values())
    if reg.backend == "sqlite":
        raw = b"".join(p.read_bytes() for p in reg.live.data_dir.glob("coral.db*") if p.is_file())
        assert token.encode() not in raw and token[6:].encode() not in raw


def test_reads_need_a_token_when_configured(reg: Reg) -> None:
    for path in ("/experts", "/backbones", f"/backbones/{reg.backbone}", "/stats", "/experts/1/file"):
        r = reg.get(path)
        assert r.status_code == 401, path
        assert error_of(r)["error"] == "unauthorized"
        assert reg.get(path, headers=reg.reader).status_code in (200, 404), path
    # Health stays open for load balancers.
    assert httpx.get(f"{reg.live.url}/healthz", timeout=10).status_code == 200


def test_scopes_are_ordered(reg: Reg) -> None:
    tokens = {
        scope: reg.post(
            "/tokens", json={"name": f"{scope}-{uuid.uuid4().hex[:6]}", "scope": scope}, headers=reg.admin
        ).json()
        for scope in ("read", "write", "admin")
    }
    assert tokens["read"]["scopes"] == ["read"]
    assert tokens["write"]["scopes"] == ["read", "write"]
    assert tokens["admin"]["scopes"] == ["read", "write", "admin"]
    h = {s: reg.live.headers(t["token"]) for s, t in tokens.items()}
    new_backbone = {"hash": hashlib.sha256(uuid.uuid4().bytes).hexdigest(), "name": "x"}
    assert reg.post("/backbones", json=new_backbone, headers=h["read"]).status_code == 403
    assert reg.post("/backbones", json=new_backbone, headers=h["write"]).status_code == 201
    assert reg.get("/tokens", headers=h["write"]).status_code == 403
    assert reg.get("/tokens", headers=h["admin"]).status_code == 200


def test_token_api_create_list_revoke(reg: Reg) -> None:
    name = f"api-{uuid.uuid4().hex[:6]}"
    r = reg.post("/tokens", json={"name": name, "scope": "write"}, headers=reg.admin)
    assert r.status_code == 201 and TOKEN_RE.match(r.json()["token"])
    token = r.json()["token"]
    listed = reg.get("/tokens", headers=reg.admin).json()
    entry = next(t for t in listed["data"] if t["name"] == name)
    assert "token" not in entry and entry["revoked"] is False
    assert reg.post("/tokens", json={"name": name, "scope": "read"}, headers=reg.admin).status_code == 409
    assert reg.post("/tokens", json={"name": "../x", "scope": "read"}, headers=reg.admin).status_code == 422
    assert reg.post("/tokens", json={"name": "ok-name", "scope": "root"}, headers=reg.admin).status_code == 422
    r = reg.http.delete(f"{reg.api}/tokens/{name}", headers=reg.admin)
    assert r.status_code == 200 and r.json()["revoked"] is True
    assert reg.get("/experts", headers=reg.live.headers(token)).status_code == 401
    assert reg.http.delete(f"{reg.api}/tokens/nobody-{uuid.uuid4().hex[:4]}", headers=reg.admin).status_code == 404


def test_malformed_authorization_headers(reg: Reg) -> None:
    for header in ("Bearer", "Token coral_abc", "coral_abc", "Bearer coral_" + "x" * 300):
        r = reg.get("/experts", headers={"Authorization": header})
        assert r.status_code == 401, header
        assert error_of(r)["field"] == "Authorization"


# --------------------------------------------------------------------------- open reads (default settings)
def test_reads_are_open_by_default(live_registry: LiveRegistry) -> None:
    assert httpx.get(f"{live_registry.api}/experts", timeout=10).status_code == 200
    assert httpx.get(f"{live_registry.api}/stats", timeout=10).status_code == 200


def test_a_bad_token_is_refused_even_where_none_is_needed(live_registry: LiveRegistry) -> None:
    r = httpx.get(f"{live_registry.api}/experts", headers={"Authorization": "Bearer coral_nope"}, timeout=10)
    assert r.status_code == 401 and error_of(r)["error"] == "unauthorized"


def test_shared_fixtures(live_registry: LiveRegistry, write_headers: dict[str, str], backbone_hash: str) -> None:
    r = httpx.get(f"{live_registry.api}/backbones/{backbone_hash}", headers=write_headers, timeout=10)
    assert r.status_code == 200 and r.json()["name"] == "test-backbone"
