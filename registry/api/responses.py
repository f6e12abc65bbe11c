"""What the API's operations answer besides success, as the OpenAPI document states it.

Shared by every router in :mod:`registry.api.routes` and by the app (statuses every operation
may answer), so the descriptions are written once.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Query

from registry.schemas import ErrorPublic

#: What each error status means on this API; every one of them has the ``ErrorPublic`` body.
ERROR_DESCRIPTIONS: dict[int, str] = {
    400: "The body could not be parsed (not JSON, or a malformed multipart body).",
    401: "A token is needed and none was sent, or the token sent is unknown or revoked.",
    403: "The token lacks the scope this operation needs.",
    404: "No such resource.",
    409: "Clashes with what the registry holds already.",
    410: "The catalog row exists but its file is gone from the store (`coral fsck` on the server).",
    413: (
        "The body is over its bound (CORAL_MAX_JSON_BYTES; uploads: CORAL_MAX_UPLOAD_BYTES, CORAL_MAX_METADATA_BYTES)."
    ),
    415: "The upload is not multipart/form-data.",
    422: "The request is well-formed but refused: `field` names the input at fault.",
    431: "The request head is over CORAL_MAX_HTTP_HEADER_BYTES.",
    503: (
        "A fault that passes; nothing was changed, so the same request succeeds after `Retry-After` seconds. "
        "`error` names the cause: `overloaded` (every database connection stayed busy for "
        "CORAL_DB_POOL_TIMEOUT_SECONDS); `database_unavailable` (PostgreSQL does not answer, SQLite stayed locked "
        "past CORAL_SQLITE_BUSY_TIMEOUT_SECONDS, or the database is read-only or hit an I/O error); "
        "`storage_unavailable` (the blob store's disk hit an I/O error or is read-only, or S3 answered 5xx, "
        "timed out or could not be reached); uploads also `upload_interrupted` (the stored bytes were removed "
        "before the catalog row was committed)."
    ),
    507: (
        "`insufficient_storage`: the disk under the database, the blob store or the upload spool is full, or the "
        "S3 store says it is; nothing was stored (`detail` gives the bytes needed and free where known). Free "
        "space, then send the same request again."
    ),
}
#: Statuses any operation may answer, whatever it does: the head bound is checked before routing,
#: and any database work can meet an exhausted connection pool.
COMMON_ERRORS = (431, 503)
#: Statuses of every operation that reads a JSON body: unparseable, or over CORAL_MAX_JSON_BYTES.
JSON_BODY_ERRORS = (400, 413, 422)
#: Every operation that writes (a row, a blob) can meet a full disk.
STORAGE_FULL = 507

#: The ``cursor`` of every list: whatever the previous page's ``next`` was; nothing a schema can describe.
CursorQuery = Annotated[
    str | None,
    Query(
        max_length=2000,
        description="The `next` of the previous page, passed back unchanged (opaque; 422 if it is not one).",
    ),
]


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI entries for the error statuses a route may answer."""
    return {code: {"model": ErrorPublic, "description": ERROR_DESCRIPTIONS[code]} for code in codes}
