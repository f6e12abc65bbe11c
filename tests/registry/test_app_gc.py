"""Start-up freezes the long-lived objects, so full garbage collections do not stall requests walking them."""

from __future__ import annotations

import gc
from pathlib import Path

from fastapi.testclient import TestClient

from registry.app import create_app
from registry.settings import Settings


def test_startup_freezes_what_lives_as_long_as_the_process(tmp_path: Path) -> None:
    gc.unfreeze()
    try:
        assert gc.get_freeze_count() == 0
        with TestClient(create_app(Settings(data_dir=tmp_path))) as client:  # runs the lifespan start-up
            frozen = gc.get_freeze_count()
            # The modules, routes, schemas and ORM mappers of a built app: well over ten thousand objects.
            assert frozen > 10_000, frozen
            assert client.get("/healthz").status_code == 200
            # Requests allocate into the collected generations: the frozen set does not grow (it shrinks when
            # a frozen object is freed by reference counting).
            assert gc.get_freeze_count() <= frozen
    finally:
        gc.unfreeze()
