"""The dashboard in headless Chromium (Debian's, through Playwright) against a real, seeded registry.

Each test's pages run under a guard (``conftest.open_context``): a request that
leaves loopback is aborted and fails the test, as does any console error. The
live-refresh test mutates the catalog, so it runs last in this module.
"""

from __future__ import annotations

import hashlib
from typing import Any

import httpx
import pytest

from manager.selection import select_for_budget
from tests.dashboard.conftest import Seeded, screenshot

pytestmark = pytest.mark.browser


def api_experts(s: Seeded, **params: Any) -> list[dict[str, Any]]:
    body = s.api_get("/experts", limit=1000, **params)
    assert body["next"] is None
    data: list[dict[str, Any]] = body["data"]
    return data


# Adjacent string literals join into one, so the long lines are split without changing the script.
A11Y_CHECK = (
    """() => {
    const problems = [];
    if (!document.documentElement.lang) problems.push("no lang on <html>");
    if (document.querySelectorAll("h1").length !== 1) problems.push("not exactly one h1");
    if (!document.querySelector("main")) problems.push("no <main>");
    for (const el of document.querySelectorAll("input:not([type=hidden]), select, textarea")) {
        if (!(el.labels && el.labels.length) && !el.getAttribute("aria-label")) """
    """problems.push("unlabelled " + (el.name || el.outerHTML.slice(0, 60)));
    }
    for (const el of document.querySelectorAll("a, button")) {
        if (!(el.textContent.trim() || el.getAttribute("aria-label"))) """
    """problems.push("nameless " + el.outerHTML.slice(0, 60));
    }
    for (const svg of document.querySelectorAll("svg.chart-svg")) {
        if (svg.getAttribute("role") !== "img" || !svg.querySelector("title") || !svg.querySelector("desc")) """
    """problems.push("chart without role/title/desc");
    }
    return problems;
}"""
)


def assert_accessible_basics(page: Any) -> None:
    """Landmarks, one h1, labelled controls, named links and buttons, described charts."""
    assert page.evaluate(A11Y_CHECK) == []


def big_backbone(s: Seeded) -> str:
    return next(h for h, b in s.backbones.items() if b["name"] == "coral-vla-0.8b")


def test_the_guard_catches_requests_that_leave_loopback(open_context: Any) -> None:
    """Proof that the guard can fail: a page that asks for an outside image is caught."""
    ctx, guard = open_context()
    page = ctx.new_page()
    page.set_content('<img src="http://192.0.2.1/pixel.png" alt="">')
    page.wait_for_timeout(200)
    assert guard.blocked == ["http://192.0.2.1/pixel.png"]
    guard.blocked.clear()
    guard.requests.clear()
    guard.console_errors.clear()  # the aborted image logs one


def test_overview_shows_the_stats_and_draws_the_charts(seeded_registry: Seeded, open_context: Any) -> None:
    s = seeded_registry
    ctx, _ = open_context()
    page = ctx.new_page()
    page.goto(s.url + "/")
    assert_accessible_basics(page)
    stats = s.api_get("/stats")
    assert page.locator("[data-stat='total-experts']").get_attribute("data-value") == str(stats["expert_count"])
    for b in stats["backbones"]:
        card = page.locator(f"section[data-backbone='{b['hash']}']")
        assert card.locator("[data-stat='experts']").inner_text() == f"{b['expert_count']:,}"
        assert card.locator("[data-stat='total-bytes']").get_attribute("data-value") == str(b["total_bytes"])
        assert card.locator("[data-stat='budget-bytes']").get_attribute("data-value") == str(b["budget_bytes"])
        assert card.locator("[data-stat='more-fit']").get_attribute("data-value") == str(b["experts_that_fit"])
        assert card.locator("[data-stat='full-bytes']").get_attribute("data-value") == str(b["full_checkpoint_bytes"])
        # One marker per upload of a live expert, the line and the budget line drawn.
        points = card.locator("svg.chart-svg circle.point")
        assert points.count() == b["expert_count"]
        assert card.locator("svg.chart-svg path.series-line").count() == 1
        assert card.locator("svg.chart-svg g.ref-budget line").count() == 1
        box = card.locator("svg.chart-svg").bounding_box()
        assert box and box["width"] > 300 and box["height"] > 100
    # Tooltips: hovering the last point of the big backbone shows its cumulative size.
    card = page.locator(f"section[data-backbone='{big_backbone(s)}']")
    card.locator("circle.point").last.hover()
    tip = card.locator(".tooltip")
    tip.wait_for(state="visible")
    assert "total" in tip.inner_text() and "expert" in tip.inner_text()
    # Once the what-if control has answered for the current budget, take the picture.
    page.wait_for_selector(f"section[data-backbone='{big_backbone(s)}'] [data-whatif-count]")
    screenshot(page, "overview")


def test_what_if_control_changes_what_fits(seeded_registry: Seeded, open_context: Any) -> None:
    s = seeded_registry
    big = big_backbone(s)
    api = api_experts(s, backbone_hash=big)
    ctx, _ = open_context()
    page = ctx.new_page()
    page.goto(s.url + "/")
    card = page.locator(f"section[data-backbone='{big}']")
    box = card.locator("input[name='whatif']")
    result = card.locator("[data-whatif-result]")
    whatif_line = card.locator("svg.chart-svg g.ref-whatif")
    seen = []
    for budget in (50_000, 150_000, 400_000):
        expected = [int(e["id"]) for e in select_for_budget(api, budget)]
        box.fill(f"{budget / 1000:g}KB")
        page.wait_for_selector(
            f"section[data-backbone='{big}'] [data-whatif-budget='{budget}'][data-whatif-fit='{len(expected)}']"
        )
        kept = [
            int(x)
            for x in result.locator("[data-whatif-selected] li").evaluate_all("els => els.map(e => e.dataset.expertId)")
        ]
        assert kept == expected
        assert whatif_line.get_attribute("display") is None and whatif_line.get_attribute("data-value") == str(budget)
        seen.append((len(kept), float(whatif_line.locator("line").get_attribute("y1") or 0)))
    counts = [c for c, _ in seen]
    ys = [y for _, y in seen]
    assert counts == sorted(counts) and counts[0] < counts[-1], "a bigger budget keeps more experts"
    assert ys == sorted(ys, reverse=True), "and its line is drawn higher"
    # The slider drives the same control.
    slider = card.locator("input[data-whatif-slider]")
    assert slider.is_visible()
    slider.evaluate("(el) => { el.value = el.max; el.dispatchEvent(new Event('input', {bubbles: true})); }")
    page.wait_for_function(
        "(sel) => { const s = document.querySelector(sel); return s && !s.dataset.whatifBudget.startsWith('400000') "
        "&& s.dataset.whatifFit === s.dataset.whatifTasks; }",
        arg=f"section[data-backbone='{big}'] [data-whatif-budget]",
    )
    # A bad budget is explained where the answer would be, without a console error.
    box.fill("plenty")
    page.wait_for_selector(f"section[data-backbone='{big}'] [data-whatif-error]")
    assert "not a size" in result.inner_text()
    box.fill("150KB")
    page.wait_for_selector(f"section[data-backbone='{big}'] [data-whatif-budget='150000']")
    screenshot(page, "overview-whatif")


def _column(page: Any, col: str) -> list[str]:
    values: list[str] = page.locator(f"#experts-table td[data-col='{col}']").evaluate_all(
        "els => els.map(e => e.dataset.value)"
    )
    return values


def wait_summary(page: Any, key: str, value: int) -> None:
    """Wait until the table's summary says ``data-<key>=value`` (a function, not a string: the CSP forbids eval)."""
    page.wait_for_function(
        "([k, v]) => { const el = document.querySelector('[data-table-summary]'); return el && el.dataset[k] === v; }",
        arg=[key, str(value)],
    )


def test_table_sorts_filters_and_pages(seeded_registry: Seeded, open_context: Any) -> None:
    s = seeded_registry
    ctx, _ = open_context()
    page = ctx.new_page()
    page.goto(s.url + "/experts?per_page=25")
    assert_accessible_basics(page)
    page.evaluate("window.__noReload = true")
    total = len(api_experts(s))
    rows = page.locator("#experts-table tbody tr[data-expert-id]")
    assert rows.count() == 25
    # Sort by size: one click ascending (numbers default to descending first), the arrow and the URL follow.
    page.click("a[data-sort='size']")
    page.wait_for_selector("th[data-col='size'][aria-sort='descending']")
    sizes = [int(v) for v in _column(page, "size")]
    assert sizes == sorted(sizes, reverse=True)
    assert sizes[0] == max(e["size_bytes"] for e in api_experts(s))
    page.click("a[data-sort='size']")
    page.wait_for_selector("th[data-col='size'][aria-sort='ascending']")
    sizes = [int(v) for v in _column(page, "size")]
    assert sizes == sorted(sizes)
    assert "sort=size" in page.url and "order=asc" in page.url
    # Gain, best first, unknown last.
    page.click("a[data-sort='gain']")
    page.wait_for_selector("th[data-col='gain'][aria-sort='descending']")
    gains = [float(v) for v in _column(page, "gain") if v]
    assert gains == sorted(gains, reverse=True) and gains
    # Filter by text: typing is enough.
    page.fill("#f-q", "black bowl")
    expected = api_experts(s, q="black bowl")
    wait_summary(page, "total", len(expected))
    texts = page.locator("#experts-table td.instr").all_inner_texts()
    assert texts and all("black bowl" in t for t in texts)
    assert "q=black+bowl" in page.url or "q=black%20bowl" in page.url
    # Filter by backbone through the select.
    page.fill("#f-q", "")
    small = next(h for h in s.backbones if h != big_backbone(s))
    page.select_option("#f-backbone", small)
    wait_summary(page, "total", len(api_experts(s, backbone_hash=small)))
    page.select_option("#f-backbone", "")
    wait_summary(page, "total", total)
    # Pages: the second page holds the rest, and Back returns to the first.
    page.click("a[data-sort='created']")
    page.wait_for_selector("th[data-col='created'][aria-sort='descending']")
    first_ids = rows.evaluate_all("els => els.map(e => e.dataset.expertId)")
    page.click("nav.pager a[rel='next']")
    wait_summary(page, "first", 26)
    assert rows.count() == total - 25
    assert set(rows.evaluate_all("els => els.map(e => e.dataset.expertId)")).isdisjoint(first_ids)
    page.go_back()
    wait_summary(page, "first", 1)
    assert page.evaluate("window.__noReload") is True, "sorting, filtering and paging reloaded the page"
    screenshot(page, "experts")
    # Each row links to its expert page.
    page.locator("#experts-table td.instr a").first.click()
    page.wait_for_selector("[data-sha256]")
    assert page.url.startswith(s.url + "/experts/")


def test_expert_page(seeded_registry: Seeded, open_context: Any) -> None:
    s = seeded_registry
    e = s.experts[0]
    ctx, _ = open_context()
    page = ctx.new_page()
    page.goto(f"{s.url}/experts/{e['id']}")
    assert_accessible_basics(page)
    assert page.locator("h1").inner_text() == e["task_instruction"]
    assert page.locator("[data-sha256]").inner_text() == e["sha256"]
    assert page.locator("[data-pull-command]").inner_text() == (
        f"coral-pull expert {e['sha256']} --backbone {e['backbone_hash']} --registry {s.url}"
    )
    n = s.api_get(f"/experts/{e['id']}/evaluations")["count"]
    assert page.locator(f"#eval-chart-{e['id']} circle.point").count() == n == 3
    assert page.locator(f"#eval-chart-{e['id']} g.ref-base").count() == 1
    href = page.locator("a[data-download]").get_attribute("href")
    body = page.request.get(s.url + str(href)).body()
    assert hashlib.sha256(body).hexdigest() == e["sha256"]
    page.locator(f"#eval-chart-{e['id']}").focus()
    page.keyboard.press("ArrowRight")
    assert "%" in page.locator("#expert-evals .tooltip").inner_text()
    screenshot(page, "expert")


def test_pages_work_with_javascript_off(seeded_registry: Seeded, open_context: Any) -> None:
    s = seeded_registry
    big = big_backbone(s)
    ctx, _ = open_context(java_script_enabled=False)
    page = ctx.new_page()
    page.goto(s.url + "/")
    stats = {b["hash"]: b for b in s.api_get("/stats")["backbones"]}
    card = page.locator(f"section[data-backbone='{big}']")
    assert card.locator("[data-stat='experts']").inner_text() == str(stats[big]["expert_count"])
    assert card.locator("[data-stat='total-bytes']").get_attribute("data-value") == str(stats[big]["total_bytes"])
    assert card.locator("circle.point").count() == stats[big]["expert_count"]
    assert card.locator("input[data-whatif-slider]").is_hidden(), "the slider needs JS and stays hidden without it"
    # The what-if form is a plain GET form.
    card.locator("input[name='whatif']").fill("100KB")
    card.locator("button[type='submit']").click()
    page.wait_for_load_state()
    expected = select_for_budget(api_experts(s, backbone_hash=big), 100_000)
    card = page.locator(f"section[data-backbone='{big}']")
    assert card.locator("[data-whatif-fit]").get_attribute("data-whatif-fit") == str(len(expected))
    assert card.locator("svg.chart-svg g.ref-whatif").get_attribute("display") is None
    screenshot(page, "overview-nojs")
    # The table: sort by link, filter by submitting the form, page by link.
    page.goto(s.url + "/experts?per_page=25")
    page.click("a[data-sort='success']")
    page.wait_for_selector("th[data-col='success'][aria-sort='descending']")
    rates = [float(v) for v in _column(page, "success") if v]
    assert rates == sorted(rates, reverse=True)
    page.fill("#f-q", "basket")
    page.click("form[data-table-filters] button[type='submit']")
    page.wait_for_selector("th[data-col='success'][aria-sort='descending']")
    assert "q=basket" in page.url and "sort=success" in page.url
    texts = page.locator("#experts-table td.instr").all_inner_texts()
    assert len(texts) == len(api_experts(s, q="basket")) and all("basket" in t for t in texts)
    screenshot(page, "experts-nojs")


def test_pages_refresh_when_experts_and_evaluations_arrive(seeded_registry: Seeded, open_context: Any) -> None:
    """Runs last: it adds to the catalog."""
    s = seeded_registry
    big = big_backbone(s)
    ctx, _ = open_context()
    overview = ctx.new_page()
    overview.goto(s.url + "/")
    table = ctx.new_page()
    table.goto(s.url + "/experts")
    for p in (overview, table):
        p.evaluate("window.__noReload = true")
    before = int(
        overview.locator(f"section[data-backbone='{big}'] [data-stat='experts']").get_attribute("data-value") or 0
    )

    new = s.upload("pick up the ketchup and place it in the basket", big, extra_bytes=33_000, seed=999)
    stats = {b["hash"]: b for b in s.api_get("/stats")["backbones"]}
    overview.wait_for_selector(
        f"section[data-backbone='{big}'] [data-stat='experts'][data-value='{before + 1}']", timeout=15_000
    )
    card = overview.locator(f"section[data-backbone='{big}']")
    assert card.locator("[data-stat='total-bytes']").get_attribute("data-value") == str(stats[big]["total_bytes"])
    assert card.locator("circle.point").count() == before + 1
    table.wait_for_selector(f"#experts-table tbody tr[data-expert-id='{new['id']}']", timeout=15_000)
    assert table.locator("#experts-table tbody tr").first.get_attribute("data-expert-id") == str(new["id"])

    s.evaluate(new["id"], successes=47, base=0.25)
    table.wait_for_selector(
        f"#experts-table tr[data-expert-id='{new['id']}'] td[data-col='success'][data-value='0.94']", timeout=15_000
    )
    assert (
        "+69 pt" in table.locator(f"#experts-table tr[data-expert-id='{new['id']}'] td[data-col='gain']").inner_text()
    )
    for p in (overview, table):
        assert p.evaluate("window.__noReload") is True, "the page reloaded instead of refreshing in place"
    screenshot(table, "experts-live")
    r = httpx.get(s.url + "/dashboard/changes", timeout=10)
    assert r.json()["token"] == table.evaluate("document.body.dataset.changeToken")
