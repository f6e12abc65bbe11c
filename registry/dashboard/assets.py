"""The dashboard's own static files, served from the package (never from a CDN).

Only the files that exist in ``static/`` at start-up can be served, looked up
by exact name, so no request path ever reaches the filesystem. URLs carry a
content hash (``dashboard.css?v=1a2b3c4d``) so browsers may cache them for a
long time and still see a new release at once.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

STATIC_DIR = Path(__file__).with_name("static")
TEMPLATE_DIR = Path(__file__).with_name("templates")
STATIC_PREFIX = "/dashboard/static"

_MEDIA_TYPES = {
    ".css": "text/css; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".woff2": "font/woff2",
    ".txt": "text/plain; charset=utf-8",
}


@dataclass(frozen=True)
class Asset:
    name: str
    body: bytes
    media_type: str
    digest: str

    @property
    def url(self) -> str:
        return f"{STATIC_PREFIX}/{self.name}?v={self.digest[:10]}"


@cache
def assets() -> dict[str, Asset]:
    """Every servable file by name, read once per process (a few kilobytes)."""
    out: dict[str, Asset] = {}
    for path in sorted(STATIC_DIR.rglob("*")):
        if not path.is_file() or path.suffix not in _MEDIA_TYPES:
            continue
        body = path.read_bytes()
        name = path.relative_to(STATIC_DIR).as_posix()
        out[name] = Asset(name, body, _MEDIA_TYPES[path.suffix], hashlib.sha256(body).hexdigest())
    return out


def static_url(name: str) -> str:
    """The cache-busting URL of one static file; a typo fails the render, not the browser."""
    return assets()[name].url
