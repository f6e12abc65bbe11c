"""The pages as a client with JavaScript off sees them: plain HTTP against a real server.

The overview's figures must equal ``GET /api/v1/stats`` (one source); the table's
sort, filters and pages must agree with ``GET /api/v1/experts``; the what-if
answer must be the robot's budget rule applied to the API's own expert list.
"""

from __future__ import annotations

import hashlib
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import pytest

from manager.selection import select_for_budget
from tests.dashboard.conftest import DEFAULT_BUDGET, Seeded
from tests.dashboard.htmlq import Page
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import REPO, LiveRegistry, base_env


def get(s: Seeded, path: str, **params: Any) -> httpx.Response:
    r = httpx.get(s.url + path, params=params, timeout=30)
    return r


def page(s: Seeded, path: str, **params: Any) -> Page:
    r = get(s, path, **params)
    assert r.status_code == 200, r.text[:500]
    assert r.headers["content-type"].startswith("text/html")
    return Page(r.text)


def stat(p: Page, backbone: str, name: str) -> str:
    (section,) = p.find("section", data_backbone=backbone)
    (el,) = p.find(within=section, data_stat=name)
    return el["data-value"]


def all_api_experts(s: Seeded, **filters: Any) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    cursor = None
    while True:
        params = {"limit": 1000, **filters}
        if cursor:
            params["cursor"] = cursor
        body = s.api_get("/experts", **params)
        out += body["data"]
        cursor = body["next"]
        if not cursor:
            return out


def test_overview_numbers_are_the_stats_endpoint(seeded_registry: Seeded) -> None:
    s = seeded_registry
    stats = s.api_get("/stats")
    p = page(s, "/")
    assert p.one(data_stat="total-experts")["data-value"] == str(stats["expert_count"])
    assert len(stats["backbones"]) == 2
    for b in stats["backbones"]:
        h = b["hash"]
        assert stat(p, h, "experts") == str(b["expert_count"])
        assert stat(p, h, "tasks") == str(b["task_count"])
        assert stat(p, h, "total-bytes") == str(b["total_bytes"])
        assert stat(p, h, "median-bytes") == str(b["median_expert_bytes"])
        assert stat(p, h, "budget-bytes") == str(b["budget_bytes"])
        assert float(stat(p, h, "share-used")) == pytest.approx(b["used_fraction"], abs=1e-6)
        assert stat(p, h, "more-fit") == str(b["experts_that_fit"])
        assert stat(p, h, "full-bytes") == str(b["full_checkpoint_bytes"])
    # And the figures themselves are right for what was seeded (the yanked expert is not counted).
    for h in s.backbones:
        live = [e for e in s.experts if e["backbone_hash"] == h and not e.get("yanked")]
        (b,) = [b for b in stats["backbones"] if b["hash"] == h]
        assert b["expert_count"] == len(live)
        assert b["total_bytes"] == sum(e["size_bytes"] for e in live)
        assert b["task_count"] == len({e["normalized_instruction"] for e in live})
    small = next(b for b in stats["backbones"] if b["name"] == "tiny-vla-0.1b")
    assert small["budget_source"] == "default" and small["budget_bytes"] == DEFAULT_BUDGET


def test_overview_chart_is_complete_without_javascript(seeded_registry: Seeded) -> None:
    s = seeded_registry
    p = page(s, "/")
    for h in s.backbones:
        live = [e for e in s.experts if e["backbone_hash"] == h and not e.get("yanked")]
        (svg,) = p.find("svg", id=f"size-chart-{h[:12]}")
        points = p.find("circle", within=svg)
        assert len(points) == len(live) == int(svg["data-points"])
        assert p.find("path", within=svg, **{"class": "series-line"}), "no library line drawn"
        # The budget line is drawn inside the plot box (both budgets are within 8x the library).
        (budget_line,) = [g for g in p.find("g", within=svg) if g.get("data-ref") == "budget"]
        (line,) = p.find("line", within=budget_line)
        assert float(svg["data-plot-top"]) <= float(line["y1"]) <= float(svg["data-plot-bottom"])
        # The last point is the whole library.
        sizes = sum(e["size_bytes"] for e in live)
        assert f"{sizes / 1000:.1f} kB total" in points[-1].text


def test_what_if_form_without_javascript_uses_the_robot_rule(seeded_registry: Seeded) -> None:
    s = seeded_registry
    big = next(h for h, b in s.backbones.items() if b["name"] == "coral-vla-0.8b")
    api = all_api_experts(s, backbone_hash=big)
    for budget in (60_000, 200_000, 10_000_000):
        expected = [int(e["id"]) for e in select_for_budget(api, budget)]
        p = page(s, "/", whatif_backbone=big, whatif=str(budget))
        (summary,) = p.find(data_whatif_budget=str(budget))
        assert summary["data-whatif-fit"] == str(len(expected))
        kept = [
            int(li["data-expert-id"])
            for li in p.find("li")
            if li.get("data-expert-id") and li.parent and li.parent.get("data-whatif-selected") is not None
        ]
        assert kept == expected[:50]
        # The JSON form answers the same.
        w = s_json(s, big, str(budget))
        assert w["selected"] == expected
    # Best per task: with room for everything, one expert per task, the better version of the duplicated ones.
    w = s_json(s, big, "10MB")
    assert w["tasks_fit"] == w["tasks_total"] == len({e["normalized_instruction"] for e in api})
    assert not w["left_out"]
    # A budget that is not a size is a clear message, not a 500.
    p = page(s, "/", whatif_backbone=big, whatif="lots")
    assert any("is not a size" in e.text for e in p.find("p", role="alert"))
    r = get(s, "/dashboard/what-if", backbone=big, budget="lots", format="json")
    assert r.status_code == 400 and r.json()["field"] == "budget"
    r = get(s, "/dashboard/what-if", backbone="0" * 64, budget="1GB", format="json")
    assert r.status_code == 404 and r.json()["error"] == "not_found"


def test_what_if_is_what_coral_pull_sync_chooses(seeded_registry: Seeded, tmp_path: Path) -> None:
    """The robot's own command, run against the same server, picks the same experts in the same order."""
    s = seeded_registry
    big = next(h for h, b in s.backbones.items() if b["name"] == "coral-vla-0.8b")
    for budget in ("60KB", "250KB"):
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "manager.cli",
                "sync",
                "--registry",
                s.url,
                "--cache-dir",
                str(tmp_path / "cache"),
                "--cache-budget",
                "1GB",
                "--backbone",
                big,
                "--budget",
                budget,
                "--dry-run",
                "-q",
            ],
            env=base_env(),
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        chosen = [int(m.group(1)) for m in re.finditer(r"^\s+(?:would pull|cached)\s+(\d+)\s+v", out.stdout, re.M)]
        assert chosen, out.stdout
        assert chosen == s_json(s, big, budget)["selected"], out.stdout


def s_json(s: Seeded, backbone: str, budget: str) -> dict[str, Any]:
    r = get(s, "/dashboard/what-if", backbone=backbone, budget=budget, format="json")
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def table_ids(p: Page) -> list[int]:
    return [int(tr["data-expert-id"]) for tr in p.find("tr", data_expert_id=True)]


def test_table_sorts_filters_and_pages_in_the_database(seeded_registry: Seeded) -> None:
    s = seeded_registry
    live = all_api_experts(s)
    assert len(live) > 25, "the seed must span more than one page"
    first = page(s, "/experts", per_page=25)
    assert table_ids(first) == [e["id"] for e in live][:25]  # newest first, like the API's default
    summary = first.one(data_table_summary=True)
    assert summary["data-total"] == str(len(live)) and summary["data-first"] == "1" and summary["data-last"] == "25"
    second = page(s, "/experts", per_page=25, page=2)
    assert table_ids(second) == [e["id"] for e in live][25:50]
    assert set(table_ids(first)).isdisjoint(table_ids(second))

    by_size = page(s, "/experts", sort="size", order="desc", per_page=200)
    sizes = [int(td["data-value"]) for td in by_size.find("td", data_col="size")]
    assert sizes == sorted(sizes, reverse=True) and len(sizes) == len(live)
    asc = page(s, "/experts", sort="instruction", order="asc", per_page=200)
    instr = [tr.text for tr in asc.find("td", **{"class": "instr"})]
    assert instr == sorted(instr, key=lambda t: re.sub(r"\s+", " ", t).lower())

    gains = page(s, "/experts", sort="gain", order="desc", per_page=200)
    values = [td["data-value"] for td in gains.find("td", data_col="gain")]
    known = [float(v) for v in values if v]
    assert known == sorted(known, reverse=True) and known, "gains sorted, best first"
    assert values[: len(known)] == [v for v in values if v], "unknown gains come last"
    success = page(s, "/experts", sort="success", order="asc", per_page=200)
    rates = [td["data-value"] for td in success.find("td", data_col="success")]
    assert [float(r) for r in rates if r] == sorted(float(r) for r in rates if r)

    # Filters are the API's filters.
    for params, api_params in (
        ({"q": "black bowl"}, {"q": "black bowl"}),
        ({"min_success": "60"}, {"min_success_rate": 0.6}),
        ({"backbone": next(iter(s.backbones))}, {"backbone_hash": next(iter(s.backbones))}),
        ({"include_yanked": "1"}, {"include_yanked": "true"}),
    ):
        p = page(s, "/experts", per_page=200, **params)
        assert table_ids(p) == [e["id"] for e in all_api_experts(s, **api_params)], params
    yanked = page(s, "/experts", include_yanked="1", per_page=200).find("tr", **{"class": "yanked"})
    assert len(yanked) == 1
    # Bad parameters fall back with a notice instead of failing.
    p = page(s, "/experts", sort="nonsense", min_success="abc", page="-3", per_page="7")
    assert len(p.find("p", role="alert")) == 2 and table_ids(p)


def test_table_links_and_forms_work_without_javascript(seeded_registry: Seeded) -> None:
    s = seeded_registry
    p = page(s, "/experts", q="bowl", sort="size", order="asc")
    hrefs = {a["data-sort"]: a["href"] for a in p.find("a", data_sort=True)}
    assert set(hrefs) == {"instruction", "backbone", "rank", "size", "version", "success", "base", "gain", "created"}
    assert "q=bowl" in hrefs["rank"] and "sort=size" in hrefs["size"] and "order=desc" in hrefs["size"]
    (form,) = p.find("form", data_table_filters=True)
    assert form["method"] == "get" and form["action"] == "/experts"
    names = {i["name"] for i in p.find("input", within=form) if i.get("name")} | {
        sel["name"] for sel in p.find("select", within=form)
    }
    assert {"q", "backbone", "min_success", "include_yanked", "per_page", "sort", "order"} <= names
    (th,) = p.find("th", aria_sort="ascending")
    assert th["data-col"] == "size"


def test_expert_page_shows_what_a_robot_needs(seeded_registry: Seeded) -> None:
    s = seeded_registry
    e = s.experts[0]
    evals = s.api_get(f"/experts/{e['id']}/evaluations")
    p = page(s, f"/experts/{e['id']}")
    assert p.one("code", data_sha256=True).text == e["sha256"]
    cmd = p.one("code", data_pull_command=True).text
    assert cmd == f"coral-pull expert {e['sha256']} --backbone {e['backbone_hash']} --registry {s.url}"
    (svg,) = p.find("svg", id=f"eval-chart-{e['id']}")
    assert len(p.find("circle", within=svg)) == evals["count"] == 3
    (link,) = p.find("a", data_download=True)
    r = httpx.get(s.url + link["href"], timeout=30)
    assert r.status_code == 200 and hashlib.sha256(r.content).hexdigest() == e["sha256"]
    assert get(s, "/experts/999999").status_code == 404
    assert get(s, "/experts/not-a-number").status_code == 404


def test_no_external_references_and_a_strict_policy(seeded_registry: Seeded) -> None:
    s = seeded_registry
    for path in ("/", "/experts", f"/experts/{s.experts[0]['id']}"):
        r = get(s, path)
        csp = r.headers["content-security-policy"]
        assert "default-src 'none'" in csp and "script-src 'self'" in csp and "connect-src 'self'" in csp
        # Every URL the markup references is relative or this server (the commands name it).
        for url in re.findall(r"""(?:src|href|action)=["']([^"']+)""", r.text):
            assert url.startswith(("/", "#", "?")) or url.startswith(s.url), url
        assert "<style" not in r.text and " style=" not in r.text, "inline styles would need 'unsafe-inline'"
        assert re.search(r"<script(?![^>]*\bsrc=)", r.text) is None, "inline scripts would need 'unsafe-inline'"
    for name in ("dashboard.css", "dashboard.js"):
        body = get(s, f"/dashboard/static/{name}").text
        assert not re.search(r"https?://", body.replace("http://www.w3.org/2000/svg", "")), name
    assert get(s, "/dashboard/static/../routes.py").status_code == 404
    assert get(s, "/dashboard/static/nothing.js").status_code == 404
    r = get(s, "/dashboard/static/dashboard.css")
    assert (
        httpx.get(s.url + "/dashboard/static/dashboard.css", headers={"If-None-Match": r.headers["etag"]}).status_code
        == 304
    )


def test_change_token_moves_when_the_catalog_does(seeded_registry: Seeded) -> None:
    s = seeded_registry
    before = get(s, "/dashboard/changes").json()["token"]
    assert get(s, "/dashboard/changes").json()["token"] == before, "stable while nothing changes"
    e = s.experts[1]
    s.evaluate(e["id"], successes=49, base=0.2)
    after_eval = get(s, "/dashboard/changes").json()["token"]
    assert after_eval != before
    h = next(iter(s.backbones))
    r = httpx.put(f"{s.reg.api}/backbones/{h}/budget", json={"budget_bytes": 2_000_000}, headers=s.admin, timeout=30)
    assert r.status_code == 200
    assert get(s, "/dashboard/changes").json()["token"] != after_eval


def test_pages_ask_for_a_token_when_reads_need_one(tmp_path: Path) -> None:
    with LiveRegistry(tmp_path, env={"CORAL_REQUIRE_READ_TOKEN": "1"}) as reg:
        read, write = reg.token("read"), reg.token("write")
        r = httpx.get(reg.url + "/experts", timeout=30)
        assert r.status_code == 401 and "Sign in" in r.text and 'name="token"' in r.text
        assert httpx.get(reg.url + "/dashboard/changes", timeout=30).status_code == 401
        assert httpx.get(reg.url + "/", headers=reg.headers(read), timeout=30).status_code == 200
        bad = httpx.post(reg.url + "/dashboard/login", data={"token": "coral_nope", "next": "/experts"}, timeout=30)
        assert bad.status_code == 401 and "not valid" in bad.text
        with httpx.Client(base_url=reg.url, timeout=30) as browser_like:
            ok = browser_like.post("/dashboard/login", data={"token": write, "next": "/experts"})
            assert ok.status_code == 303 and ok.headers["location"] == "/experts"
            cookie = ok.headers["set-cookie"].lower()
            assert "httponly" in cookie and "samesite=strict" in cookie
            assert browser_like.get("/experts").status_code == 200
            assert browser_like.get("/dashboard/changes").json()["token"]
            # The page's Download button: a plain link, authorised by the cookie (the API URL needs a header).
            backbone = fake_backbone_hash("dashboard-download")
            admin = reg.headers(reg.token("admin"))
            assert (
                httpx.post(reg.api + "/backbones", json={"hash": backbone, "name": "b"}, headers=admin).status_code
                == 201
            )
            data = make_expert_file(tmp_path / "e.safetensors", backbone_hash=backbone).read_bytes()
            e = httpx.post(reg.api + "/experts", files={"file": ("e.safetensors", data)}, headers=admin).json()
            page = browser_like.get(f"/experts/{e['id']}").text
            assert f'href="/experts/{e["id"]}/download"' in page
            got = browser_like.get(f"/experts/{e['id']}/download")
            assert got.status_code == 200 and got.content == data and got.headers["etag"] == f'"{e["sha256"]}"'
            assert browser_like.get("/experts/999999/download").status_code == 404
        assert httpx.get(f"{reg.url}/experts/{e['id']}/download", timeout=30).status_code == 401
        assert httpx.get(f"{reg.api}/experts/{e['id']}/file", timeout=30).status_code == 401
        # An open redirect is refused: "next" must be a path on this server.
        r = httpx.post(reg.url + "/dashboard/login", data={"token": read, "next": "//evil.example/"}, timeout=30)
        assert r.status_code == 303 and r.headers["location"] == "/"
