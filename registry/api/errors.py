"""One JSON error shape for every failure: ``{"error": code, "detail": message, "field": name}``.

* :class:`manager.errors.CoralError` (and the registry's subclasses in
  ``registry.errors``) -> its ``http_status`` and ``to_dict()``. Bad expert
  files are 422 (the request is well-formed, its content is refused), an
  unparseable multipart body 400, oversize 413, auth 401/403, missing 404,
  clashes 409.
* FastAPI's request validation -> 422 ``invalid_request`` naming the first bad field.
* Starlette HTTP errors (unknown route, wrong method) -> their status with a code.
* The PostgreSQL pool staying exhausted for its timeout -> 503 ``overloaded`` with ``Retry-After``.
* Faults of the disk or the database (:mod:`registry.errors`): a full disk -> 507
  ``insufficient_storage`` (bytes needed and free); an I/O error, an object store that
  fails, a database that is down, locked or read-only -> 503 with ``Retry-After``. A
  :class:`~registry.errors.RetryLaterError` carries its ``Retry-After``; an ``OSError``
  or database error that reaches this far unconverted is classified here
  (:func:`registry.store.base.storage_fault`, :func:`registry.db.database_fault`).
* Anything else -> 500 ``internal_error`` without a stack trace (it is logged).
"""

from __future__ import annotations

import errno
import logging
import sqlite3
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from manager.errors import CoralError
from registry.store.base import FULL_ERRNOS, storage_fault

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


#: errnos of a failing disk (beyond a full one, FULL_ERRNOS): answered 503, retry.
_IO_ERRNOS = frozenset({errno.EIO, errno.EROFS})


def coral_error_response(exc: CoralError) -> JSONResponse:
    status = exc.http_status
    headers: dict[str, str] = {}
    if status == 401:
        headers["WWW-Authenticate"] = 'Bearer realm="coral"'
    retry_after = getattr(exc, "retry_after_seconds", None)
    if retry_after:
        headers["Retry-After"] = str(int(retry_after))
    return JSONResponse(exc.to_dict(), status_code=status, headers=headers or None)


def _internal_error(request: Request) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return JSONResponse(
        error_body("internal_error", "the registry hit an internal error; it has been logged"), status_code=500
    )


def _fault_response(request: Request, fault: CoralError, exc: BaseException) -> JSONResponse:
    # A fault of the machine, not a bug: one line in the log, no stack trace.
    log.warning(
        "%s %s: %s (%s: %s)",
        request.method,
        request.url.path,
        fault.code,
        type(exc).__name__,
        str(exc).splitlines()[0] if str(exc) else "",
    )
    return coral_error_response(fault)


def _field_of(loc: tuple[Any, ...] | list[Any]) -> str | None:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    return ".".join(parts) or None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(CoralError)
    async def _coral(request: Request, exc: CoralError) -> JSONResponse:
        if exc.http_status >= 500:
            log.warning("%s %s: %s: %s", request.method, request.url.path, exc.code, exc.message)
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
        return JSONResponse(error_body("invalid_request", detail, _field_of(errors[0].get("loc", ()))), status_code=422)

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
                "retry later, or raise CORAL_DB_POOL_SIZE / CORAL_DB_MAX_OVERFLOW "
                "(within the server's max_connections) or add replicas",
            ),
            status_code=503,
            headers={"Retry-After": "1"},
        )

    @app.exception_handler(DBAPIError)
    @app.exception_handler(sqlite3.Error)
    async def _database(request: Request, exc: Exception) -> JSONResponse:
        db = getattr(request.app.state, "db", None)
        fault = db.fault(exc) if db is not None else None
        return _internal_error(request) if fault is None else _fault_response(request, fault, exc)

    @app.exception_handler(OSError)
    async def _os_error(request: Request, exc: OSError) -> JSONResponse:
        if exc.errno not in FULL_ERRNOS and exc.errno not in _IO_ERRNOS:
            return _internal_error(request)
        where = exc.filename or getattr(getattr(request.app.state, "settings", None), "data_dir", "the data dir")
        return _fault_response(
            request, storage_fault(exc, action=f"{request.method} {request.url.path}", where=where), exc
        )

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        return _internal_error(request)
