"""The Jinja2 environment of the dashboard: autoescaped templates and the formatting filters.

One environment per process, templates compiled once (``auto_reload`` off):
rendering is part of the overview's time to first byte, which the benchmark measures.
"""

from __future__ import annotations

from datetime import datetime, timezone
from functools import cache
from typing import Any

import jinja2

from manager.constants import format_size
from registry.dashboard.assets import TEMPLATE_DIR, static_url
from registry.dashboard.views import budget_text


def _size(n: int | None) -> str:
    return "—" if n is None else format_size(int(n))


def _params(n: int | None) -> str:
    if not n:
        return "—"
    for div, unit in ((10**12, "T"), (10**9, "B"), (10**6, "M"), (10**3, "k")):
        if n >= div:
            return f"{n / div:.1f}".rstrip("0").rstrip(".") + unit
    return str(n)


def _ratio(x: float | None) -> str:
    if not x:
        return "—"
    return f"{x:,.0f}×" if x >= 10 else f"{x:.1f}×"


def _date(d: datetime | None) -> str:
    return "" if d is None else d.astimezone(timezone.utc).strftime("%Y-%m-%d")


def _hm(d: datetime | None) -> str:
    return "" if d is None else d.astimezone(timezone.utc).strftime("%H:%M")


def _datetime(d: datetime | None) -> str:
    return "" if d is None else d.astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


@cache
def environment() -> jinja2.Environment:
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(TEMPLATE_DIR)),
        autoescape=jinja2.select_autoescape(["html"]),
        auto_reload=False,
        trim_blocks=True,
        lstrip_blocks=True,
        undefined=jinja2.StrictUndefined,
    )
    env.filters.update(
        size=_size, params=_params, ratio=_ratio, date=_date, hm=_hm, datetime=_datetime, budget_text=budget_text
    )
    env.globals["static_url"] = static_url
    return env


def render(template: str, **context: Any) -> str:
    return environment().get_template(template).render(**context)
