"""Fixtures every test area may use: one real registry for the whole session.

* ``live_registry`` (session scope): ``coral serve`` on SQLite in a temp data
  dir, on a free loopback port (:class:`tests.support.server.LiveRegistry`:
  ``.url``, ``.api``, ``.cli()``, ``.token()``, ``.headers()``). Shared by
  every test that asks for it: give your experts unique instructions
  (``unique_instruction``) instead of assuming an empty catalog.
* ``admin_token`` / ``write_token`` / ``read_token`` (session scope): tokens
  made with ``coral token create`` on that registry's data dir.
* ``admin_headers`` / ``write_headers``: ``{"Authorization": "Bearer ..."}``.
* ``backbone_hash`` (session scope): a backbone registered on it through
  ``POST /api/v1/backbones`` (name ``test-backbone``), ready for uploads.
* ``unique_instruction``: a fresh, realistic task instruction per call of the
  returned function.

Registry-area fixtures that run on both SQLite and PostgreSQL live in
``tests/registry/conftest.py``.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator

import httpx
import pytest

from tests.support.factories import fake_backbone_hash
from tests.support.server import LiveRegistry

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# MuJoCo picks its GL backend at first import; whichever test imports it first must not get GLFW (no display).
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def live_registry(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveRegistry]:
    """One SQLite-backed registry server for the whole test session."""
    reg = LiveRegistry(tmp_path_factory.mktemp("live-registry"))
    reg.start()
    try:
        yield reg
    finally:
        reg.stop()


@pytest.fixture(scope="session")
def admin_token(live_registry: LiveRegistry) -> str:
    return live_registry.token("admin", name=f"admin-{uuid.uuid4().hex[:8]}")


@pytest.fixture(scope="session")
def write_token(live_registry: LiveRegistry) -> str:
    return live_registry.token("write", name=f"writer-{uuid.uuid4().hex[:8]}")


@pytest.fixture(scope="session")
def read_token(live_registry: LiveRegistry) -> str:
    return live_registry.token("read", name=f"reader-{uuid.uuid4().hex[:8]}")


@pytest.fixture(scope="session")
def admin_headers(admin_token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {admin_token}"}


@pytest.fixture(scope="session")
def write_headers(write_token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {write_token}"}


@pytest.fixture(scope="session")
def backbone_hash(live_registry: LiveRegistry, admin_headers: dict[str, str]) -> str:
    """A backbone registered on ``live_registry``."""
    h = fake_backbone_hash("session-test-backbone")
    r = httpx.post(
        f"{live_registry.api}/backbones",
        json={"hash": h, "name": "test-backbone", "architecture": "tiny", "param_count": 1000, "size_bytes": 4000},
        headers=admin_headers,
        timeout=30,
    )
    assert r.status_code in (200, 201), r.text
    return h


@pytest.fixture
def unique_instruction() -> Callable[[], str]:
    """``unique_instruction()`` -> 'pick up the red block and place it in bin 3f2a9c' (new each call)."""

    def make() -> str:
        return f"pick up the red block and place it in bin {uuid.uuid4().hex[:10]}"

    return make
