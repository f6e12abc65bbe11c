"""What the registry's answers mean: which statuses are worth another attempt, and the error each becomes.

Error responses (``{"error", "detail", "field"}``) become :mod:`manager.errors` classes:
401 AuthenticationError, 403 PermissionDeniedError, 404 NotFoundError, 409 ConflictError,
502/503/504 (after the retries) RegistryUnavailableError, 507 RegistryStorageFullError,
anything else RegistryError. Each message names the request and says how to fix it.

Retried: connection errors, timeouts and 5xx, never 4xx (a 4xx will not get better by asking
again) nor 501/505 (the server cannot do it at all) nor 507 (the registry's disk is full: asking
again only helps once someone freed space).
"""

from __future__ import annotations

import httpx

from manager.errors import (
    AuthenticationError,
    ConflictError,
    NotFoundError,
    PermissionDeniedError,
    RegistryError,
    RegistryStorageFullError,
    RegistryUnavailableError,
)

#: 5xx worth asking again for: not 501/505 (the server cannot do it at all) nor 507 (its disk is full).
RETRY_STATUSES = frozenset(range(500, 600)) - {501, 505, 507}
#: What the registry (or a proxy in front of it) answers when it cannot serve now.
UNAVAILABLE_STATUSES = frozenset({502, 503, 504})

_CLASSES: dict[int, type[RegistryError]] = {
    401: AuthenticationError,
    403: PermissionDeniedError,
    404: NotFoundError,
    409: ConflictError,
    507: RegistryStorageFullError,
}


def error_for(request: str, resp: httpx.Response) -> RegistryError:
    """The error for a refusal of ``request`` (``"GET http://…/api/v1/experts"``), built from the registry's body."""
    try:
        body = resp.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and "error" in body:
        code, detail, fld = str(body.get("error")), str(body.get("detail", "")), body.get("field")
    else:
        code, detail, fld = "http_error", resp.text[:500].strip() or resp.reason_phrase, None
    message = f"{request} failed with {resp.status_code} {code}: {detail}"
    # The registry's detail usually ends with its own "How to fix"; do not add a second one.
    fix: str | None = "" if "How to fix" in detail else None
    cls = _CLASSES.get(
        resp.status_code, RegistryUnavailableError if resp.status_code in UNAVAILABLE_STATUSES else RegistryError
    )
    if resp.status_code >= 500 and fix is None and cls is RegistryError:
        fix = "The registry failed; retry later or ask its operator to check the server log."
    err = cls(message, status_code=resp.status_code, field=fld if isinstance(fld, str) else None, fix=fix)
    err.code = code if code != "http_error" else err.code
    return err


__all__ = ["RETRY_STATUSES", "UNAVAILABLE_STATUSES", "error_for"]
