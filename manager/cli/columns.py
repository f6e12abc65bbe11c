"""How ``coral-pull``'s listings write a column: a success rate, text cut to a width, an age."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any


def rate(e: Mapping[str, Any]) -> str:
    r = e.get("success_rate")
    return "  -  " if r is None else f"{float(r):.2f}"


def short(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def ago(ts: float) -> str:
    d = max(0.0, time.time() - ts)
    for unit, secs in (("d", 86400), ("h", 3600), ("m", 60)):
        if d >= secs:
            return f"{int(d // secs)}{unit} ago"
    return f"{int(d)}s ago"


__all__ = ["ago", "rate", "short"]
