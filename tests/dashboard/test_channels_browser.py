"""/channels in headless Chromium: an admin signs in, promotes a candidate that passes the gate with the
button, and the page (strict CSP, loopback only, no console error) shows the move; the live refresh
picks up a rollback made from a shell."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.dashboard.conftest import POLL_MS, screenshot
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry

pytestmark = pytest.mark.browser
TASK = "put the black bowl in the top drawer"


@pytest.fixture
def release(tmp_path: Path) -> Iterator[dict[str, Any]]:
    with LiveRegistry(tmp_path / "data", env={"CORAL_DASHBOARD_POLL_MS": str(POLL_MS)}) as live:
        token = live.token("admin", name="release-manager")
        h = live.headers(token)
        bb = fake_backbone_hash(f"browser-{uuid.uuid4().hex}")
        with httpx.Client(base_url=live.api, headers=h, timeout=30) as c:
            assert c.post("/backbones", json={"hash": bb, "name": "tiny-vla"}).status_code == 201
            ids = []
            for n, (successes, base) in enumerate([(20, 20), (22, 20), (37, 20)]):
                f = make_expert_file(tmp_path / f"{n}.safetensors", instruction=TASK, backbone_hash=bb, seed=n)
                ids.append(c.post("/experts", files={"file": (f.name, f.read_bytes())}).json()["id"])
                r = c.post(
                    f"/experts/{ids[-1]}/evaluations",
                    json={
                        "suite": "coral-tabletop",
                        "task": "drawer",
                        "episodes": 40,
                        "successes": successes,
                        "details": {"backbone_hash": bb, "base_episodes": 40, "base_successes": base},
                    },
                )
                assert r.status_code == 201
            assert c.put(f"/backbones/{bb}/channels/stable/gate", json={"min_gain": 0.1}).status_code == 200
            assert (
                c.post("/channels/set", json={"expert_id": ids[0], "channel": "stable", "reason": "first"}).status_code
                == 200
            )
        yield {"live": live, "token": token, "backbone": bb, "ids": ids, "headers": h}


def test_an_admin_promotes_with_the_button_and_the_page_follows_a_rollback(
    release: dict[str, Any], open_context: Any
) -> None:
    live, bb = release["live"], release["backbone"]
    first, weak, strong = release["ids"]
    ctx, _guard = open_context()
    page = ctx.new_page()
    page.goto(f"{live.url}/channels?backbone={bb}")
    assert page.locator("form[data-promote]").count() == 0  # not signed in
    assert page.locator(f"tr[data-candidate='{weak}'][data-channel='stable']").get_attribute("data-passes") == "no"
    page.fill("#token", release["token"])
    page.click("form[data-admin-login] button[type=submit]")
    page.wait_for_selector("[data-signed-in]")
    assert page.locator("[data-signed-in]").inner_text() == "release-manager"
    assert page.locator(f"tr[data-candidate='{weak}'][data-channel='stable'] form[data-promote]").count() == 0
    row = page.locator(f"tr[data-candidate='{strong}'][data-channel='stable']")
    row.locator("input[name='reason']").fill("beats the base by 42 points")
    row.locator("button[type=submit]").click()
    page.wait_for_selector("p[data-moved]")
    assert page.locator(f"tr[data-channel='stable'][data-expert='{strong}']").count() == 1
    assert "beats the base by 42 points" in page.locator("table[data-history]").inner_text()
    screenshot(page, "channels-promoted")
    # A rollback from a shell: the open page refreshes itself (the change token moves with the channels).
    r = httpx.post(
        f"{live.api}/channels/rollback",
        headers=release["headers"],
        json={"backbone_hash": bb, "task_instruction": TASK, "channel": "stable", "reason": "field reports"},
        timeout=30,
    )
    assert r.status_code == 200
    page.wait_for_selector(f"tr[data-channel='stable'][data-expert='{first}']", timeout=15_000)
    assert page.locator("table[data-history] tr[data-action='rollback']").count() == 1
