"""One JSON error shape for every failure: ``{"error": code, "detail": message, "field": name}``.

* :class:`manager.errors.CoralError` (and the registry's subclasses in
  ``registry.errors``) -> its ``http_status`` and ``to_dict()``. Bad expert
  files are 422 (the request is well-formed, its content is refused), an
  unparseable multipart body 400, oversize 413, auth 401/403, missing 404,
  clashes 409.
* FastAPI's request validation -> 422 ``invalid_request`` naming the first bad field.
* Starlette HTTP errors (unknown route, wrong method) -> their status with a code.
* The PostgreSQL pool staying exhausted for its timeout -> 503 ``overloaded`` with ``Retry-After``.
* Anything else -> 500 ``internal_error`` without a stack trace (it is logged).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from manager.errors import CoralError

log = logging.getLogger("registry.api")

_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    416: "range_not_satisfiable",
    422: "invalid_request",
}


def error_body(code: str, detail: str, field: str | None = None) -> dict[str, Any]:
    return {"error": code, "detail": detail, "field": field}


def coral_error_response(exc: CoralError) -> JSONResponse:
    status = exc.http_status
    headers = {"WWW-Authenticate": 'Bearer realm="coral"'} if status == 401 else None
    return JSONResponse(exc.to_dict(), status_code=status, headers=headers)


def _field_of(loc: tuple[Any, ...] | list[Any]) -> str | None:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    return ".".join(parts) or None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(CoralError)
    async def _coral(_: Request, exc: CoralError) -> JSONResponse:
        return coral_error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        if not errors:
            return JSONResponse(error_body("invalid_request", "the request is invalid"), status_code=422)
        parts = []
        for e in errors[:5]:
            where = _field_of(e.get("loc", ())) or "request"
            parts.append(f"{where}: {e.get('msg', 'invalid')}")
        detail = "; ".join(parts) + ". How to fix: see the API reference at /docs."
        return JSONResponse(
            error_body("invalid_request", detail, _field_of(errors[0].get("loc", ()))), status_code=422
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _HTTP_CODES.get(exc.status_code, "http_error")
        return JSONResponse(error_body(code, str(exc.detail)), status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(PoolTimeoutError)
    async def _pool_exhausted(request: Request, exc: PoolTimeoutError) -> JSONResponse:
        # Overload, not a bug: every pooled connection stayed busy for the pool timeout.
        # 503 + Retry-After lets clients (the robot's retrying client) back off and come back.
        log.warning("database pool exhausted on %s %s: %s", request.method, request.url.path, exc)
        return JSONResponse(
            error_body(
                "overloaded",
                "every database connection of this registry worker stayed busy for CORAL_DB_POOL_TIMEOUT_SECONDS; "
                "retry later, or raise CORAL_DB_POOL_SIZE / CORAL_DB_MAX_OVERFLOW (within the server's max_connections) "
                "or add replicas",
            ),
            status_code=503,
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse(
            error_body("internal_error", "the registry hit an internal error; it has been logged"), status_code=500
        )
