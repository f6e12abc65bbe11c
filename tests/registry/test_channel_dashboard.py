"""The dashboard's /channels page on a real server (SQLite and PostgreSQL): channels per task, candidates that
pass or fail the gate and why, the history, and a promote button only for a signed-in admin."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import httpx

from tests.dashboard.htmlq import Page
from tests.registry.conftest import Reg
from tests.support.factories import fake_backbone_hash, make_expert_file

TASK = "hang the mug on the hook"


def _setup(reg: Reg, tmp_path: Path) -> dict[str, Any]:
    bb = fake_backbone_hash(f"dash-{uuid.uuid4().hex}")
    assert reg.post("/backbones", json={"hash": bb, "name": f"dash-{bb[:6]}"}, headers=reg.admin).status_code == 201
    ids = [
        reg.upload_ok(make_expert_file(tmp_path / f"{n}.safetensors", instruction=TASK, backbone_hash=bb, seed=n))["id"]
        for n in range(3)
    ]
    for expert_id, (successes, base) in zip(ids, [(20, 20), (21, 20), (38, 20)], strict=True):
        r = reg.post(
            f"/experts/{expert_id}/evaluations",
            headers=reg.writer,
            json={
                "suite": "coral-tabletop",
                "task": "mug",
                "episodes": 40,
                "successes": successes,
                "details": {
                    "backbone_hash": bb,
                    "base_episodes": 40,
                    "base_successes": base,
                    "base_success_rate": base / 40,
                },
            },
        )
        assert r.status_code == 201, r.text
    r = reg.http.put(
        f"{reg.api}/backbones/{bb}/channels/stable/gate",
        headers=reg.admin,
        json={"suite": "coral-tabletop", "min_gain": 0.05},
    )
    assert r.status_code == 200
    r = reg.post("/channels/set", json={"expert_id": ids[0], "channel": "stable", "reason": "first"}, headers=reg.admin)
    assert r.status_code == 200
    return {"backbone": bb, "ids": ids}


def _page(http: httpx.Client, reg: Reg, bb: str) -> Page:
    r = http.get(f"{reg.live.url}/channels", params={"backbone": bb})
    assert r.status_code == 200, r.text
    assert "default-src 'none'" in r.headers["content-security-policy"]
    return Page(r.text)


def test_the_release_page_shows_channels_candidates_and_history(reg: Reg, tmp_path: Path) -> None:
    s = _setup(reg, tmp_path)
    first, weak, strong = s["ids"]
    with httpx.Client(timeout=30) as anon:
        page = _page(anon, reg, s["backbone"])
    stable = page.one("tr", data_channel="stable", data_expert=str(first))
    assert "unsigned" in stable.text
    weak_row = page.one("tr", data_candidate=str(weak), data_channel="stable")
    strong_row = page.one("tr", data_candidate=str(strong), data_channel="stable")
    assert weak_row["data-passes"] == "no" and "min_gain" in weak_row.text and "21/40" in weak_row.text
    assert "does not exclude zero" in weak_row.text
    assert strong_row["data-passes"] == "yes"
    assert f"coral channel promote {strong} --channel stable --key TEAM.key" in strong_row.text
    assert not page.find("form", data_promote=True)  # not signed in: no button
    assert page.one("form", data_admin_login=True)
    history = page.find("tr", data_event=True)
    assert [h["data-action"] for h in history] == ["set"] and "first" in history[0].text


def test_only_a_signed_in_admin_gets_the_promote_button_and_it_moves_the_channel(reg: Reg, tmp_path: Path) -> None:
    s = _setup(reg, tmp_path)
    first, weak, strong = s["ids"]
    bb = s["backbone"]
    reader = reg.reader["Authorization"].split()[1]
    admin = reg.admin["Authorization"].split()[1]
    with httpx.Client(timeout=30) as browser:
        r = browser.post(f"{reg.live.url}/dashboard/login", data={"token": reader, "next": f"/channels?backbone={bb}"})
        assert r.status_code == 303
        page = _page(browser, reg, bb)
        assert (
            not page.find("form", data_promote=True) and "not an admin token" in page.one("section", id="signin").text
        )
        refused = browser.post(
            f"{reg.live.url}/dashboard/channels/promote",
            data={"expert_id": str(strong), "channel": "stable", "backbone": bb},
        )
        assert refused.status_code == 403
    with httpx.Client(timeout=30) as browser:
        r = browser.post(f"{reg.live.url}/dashboard/login", data={"token": admin, "next": f"/channels?backbone={bb}"})
        assert r.status_code == 303
        page = _page(browser, reg, bb)
        forms = page.find("form", data_promote=True)
        # Only candidates that pass the gate get a button.
        assert {f.within(page.one("tr", data_candidate=str(strong), data_channel="stable")) for f in forms} >= {True}
        assert not any(f.within(page.one("tr", data_candidate=str(weak), data_channel="stable")) for f in forms)
        # A form posted from another site is refused even with the cookie.
        foreign = browser.post(
            f"{reg.live.url}/dashboard/channels/promote",
            headers={"Origin": "https://evil.example"},
            data={"expert_id": str(strong), "channel": "stable", "backbone": bb},
        )
        assert foreign.status_code == 403
        cross = browser.post(
            f"{reg.live.url}/dashboard/channels/promote",
            headers={"Sec-Fetch-Site": "cross-site", "Origin": "null"},
            data={"expert_id": str(strong), "channel": "stable", "backbone": bb},
        )
        assert cross.status_code == 403
        r = browser.post(
            f"{reg.live.url}/dashboard/channels/promote",
            data={"expert_id": str(strong), "channel": "stable", "backbone": bb, "reason": "from the dashboard"},
        )
        assert r.status_code == 303 and "moved=" in r.headers["location"]
        page = Page(browser.get(reg.live.url + r.headers["location"]).text)
        assert page.one("p", data_moved=True)
        assert page.one("tr", data_channel="stable", data_expert=str(strong))
        # The gate still applies to the button's promotions: the weak one is refused with the rule named.
        r = browser.post(
            f"{reg.live.url}/dashboard/channels/promote",
            data={"expert_id": str(weak), "channel": "stable", "backbone": bb},
        )
        page = Page(browser.get(reg.live.url + r.headers["location"]).text)
        assert "min_gain" in page.one("p", data_move_error=True).text
    events = reg.get(f"/backbones/{bb}/channel-history").json()["data"]
    assert [(e["action"], e["to_expert_id"], e["reason"]) for e in events] == [
        ("promote", strong, "from the dashboard"),
        ("set", first, "first"),
    ]
    assert events[0]["actor"] != "" and events[0]["signature_key_id"] is None
