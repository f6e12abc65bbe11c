"""Registry-only errors: requests the service refuses. They extend :mod:`manager.errors`.

The robot side never raises these, so they live here rather than in
``manager/errors.py``; they are still :class:`~manager.errors.CoralError`
subclasses, so ``registry.api.errors`` renders them like every other::

    CoralError
    ├── RequestError (ValueError)             the request itself is wrong           [422]
    │   ├── MalformedRequestError             unparseable multipart body            [400]
    │   ├── UnsupportedMediaTypeError         not multipart/form-data               [415]
    │   ├── PayloadTooLargeError              a part or body over its bound         [413]
    │   └── HeadersTooLargeError              the request head over its bound       [431]
    ├── UnknownBackboneError (LookupError)    an upload names an unregistered one   [422]
    ├── BlobMissingError (OSError)            a catalog row whose blob is gone      [410]
    ├── StorageFullError (OSError)            the disk under blobs/spool/db is full [507]
    └── RetryLaterError                       a fault that passes; ``Retry-After``   [503]
        ├── UploadInterruptedError (OSError)  gc removed the blob before the row
        ├── StorageUnavailableError (OSError) the blob store failed (EIO, S3 5xx/timeout)
        └── DatabaseUnavailableError (ConnectionError)  the database is down, locked or read-only

What a client does with each answer: a 4xx will not heal by asking again; a 503
carries ``Retry-After`` and the same request (uploads and evaluation posts are
idempotent) succeeds once the fault has passed; a 507 needs someone to free
space first, so clients report it instead of retrying.
"""

from __future__ import annotations

from typing import Any

from manager.constants import format_size
from manager.errors import CoralError


class RequestError(CoralError, ValueError):
    code = "invalid_request"
    http_status = 422
    default_fix = "See the API reference at /docs for the expected request."


class MalformedRequestError(RequestError):
    code = "invalid_multipart"
    http_status = 400
    default_fix = (
        "Send multipart/form-data with a 'file' part and a 'metadata' JSON part (curl -F file=@x -F metadata='{...}')."
    )


class UnsupportedMediaTypeError(RequestError):
    code = "unsupported_media_type"
    http_status = 415
    default_fix = "Send the upload as multipart/form-data (curl -F file=@expert.safetensors -F metadata='{...}')."


class PayloadTooLargeError(RequestError):
    code = "payload_too_large"
    http_status = 413
    default_fix = "Keep the metadata part and JSON bodies small; put tensors in the file part."


class HeadersTooLargeError(RequestError):
    code = "headers_too_large"
    http_status = 431
    default_fix = "Send fewer or shorter headers; raise CORAL_MAX_HTTP_HEADER_BYTES on the registry if they are needed."


class UnknownBackboneError(CoralError, LookupError):
    code = "unknown_backbone"
    http_status = 422
    default_fix = (
        "Register the backbone first: POST /api/v1/backbones or `coral backbone register --hash H --name N`, "
        "or check the hash with `coral backbone-hash MODEL`."
    )


class BlobMissingError(CoralError, OSError):
    # 410, not 500: the bytes are gone (lost, or quarantined by `coral fsck --repair`); retrying cannot help.
    code = "blob_missing"
    http_status = 410
    default_fix = "The registry's storage lost this file: run `coral fsck` on the server and re-upload the expert."


def format_bytes(n: int) -> str:
    """``8.4 MB (8,388,608 bytes)``: the unit for reading, the exact count for scripts."""
    return f"{format_size(n)} ({n:,} bytes)"


class StorageFullError(CoralError, OSError):
    # 507 (RFC 4918): the request was fine, the server has no room for it. Not 503: asking again only
    # helps once someone has freed space, so clients report it instead of retrying.
    code = "insufficient_storage"
    http_status = 507
    default_fix = (
        "Nothing was stored; free space on the registry's disk, then send the same request again. "
        "On the server: `coral gc` removes leftovers of failed uploads and unreferenced blobs, `coral fsck` "
        "lists what the store holds, `DELETE /api/v1/experts/ID?purge=true` removes experts no longer needed; "
        "or move CORAL_DATA_DIR / CORAL_STORAGE_URL / CORAL_DATABASE_URL to a larger disk."
    )

    def __init__(
        self,
        message: str,
        *,
        needed_bytes: int | None = None,
        free_bytes: int | None = None,
        where: str = "",
        **kwargs: Any,
    ) -> None:
        self.needed_bytes = needed_bytes
        self.free_bytes = free_bytes
        self.where = where
        super().__init__(message, **kwargs)


class RetryLaterError(CoralError):
    """A fault on the registry's side that passes (or that its operator clears): answered 503 with
    ``Retry-After``; the same request, sent again, succeeds once it has passed."""

    code = "unavailable"
    http_status = 503
    retry_after_seconds = 1
    default_fix = "Retry after the number of seconds in Retry-After."


class StorageUnavailableError(RetryLaterError, OSError):
    code = "storage_unavailable"
    default_fix = (
        "Nothing was stored or changed; retry after Retry-After seconds. If it persists, the server's "
        "disk or object store is failing: check the server log and the kernel log (dmesg) or the bucket's "
        "status, then run `coral fsck` on the server."
    )


class DatabaseUnavailableError(RetryLaterError, ConnectionError):
    code = "database_unavailable"
    default_fix = (
        "Nothing was changed; retry after Retry-After seconds. The registry reconnects by itself once the "
        "database answers again: check that it runs (PostgreSQL: `pg_isready`), that no other process holds a "
        "SQLite lock, and that the database's disk is writable and not full."
    )


class UploadInterruptedError(RetryLaterError, OSError):
    # 503: nothing was cataloged and the same upload again succeeds (robots and clients retry 5xx).
    code = "upload_interrupted"
    http_status = 503
    default_fix = (
        "Retry the upload. The stored bytes were removed (by `coral gc` or `coral fsck --repair`) before the "
        "catalog row was committed, which happens only when committing took longer than "
        "CORAL_UPLOAD_INTENT_TTL_SECONDS."
    )
