"""Pages of lists: the limit bound and opaque keyset cursors, shared by every list query."""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Sequence
from datetime import datetime
from typing import Any

from registry.errors import RequestError

DEFAULT_LIMIT = 100
MAX_LIMIT = 1000


def encode_cursor(values: Sequence[Any]) -> str:
    raw = json.dumps([v.isoformat() if isinstance(v, datetime) else v for v in values], separators=(",", ":"))
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode_cursor(cursor: str, kinds: Sequence[str]) -> list[Any]:
    """Inverse of :func:`encode_cursor`; ``kinds`` gives each value's type ('int', 'float', 'str', 'datetime')."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        values = json.loads(raw)
        if not isinstance(values, list) or len(values) != len(kinds):
            raise ValueError("wrong length")
        out: list[Any] = []
        for v, kind in zip(values, kinds, strict=True):
            if kind == "datetime":
                out.append(datetime.fromisoformat(v))
            elif kind == "int":
                if not isinstance(v, int) or isinstance(v, bool):
                    raise ValueError("not an int")
                out.append(v)
            elif kind == "float":
                out.append(float(v))
            else:
                if not isinstance(v, str):
                    raise ValueError("not a str")
                out.append(v)
        return out
    except (ValueError, TypeError, binascii.Error, UnicodeDecodeError):
        raise RequestError(
            "the cursor is not one this registry handed out (or the sort changed)",
            field="cursor",
            fix="Pass the 'next' value of the previous page unchanged, with the same filters and sort.",
        ) from None


def check_limit(limit: int) -> int:
    if not 1 <= limit <= MAX_LIMIT:
        raise RequestError(f"limit must be 1..{MAX_LIMIT}, got {limit}", field="limit")
    return limit
