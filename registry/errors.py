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
    └── UploadInterruptedError (OSError)      gc removed the blob before the row     [503]
"""

from __future__ import annotations

from manager.errors import CoralError


class RequestError(CoralError, ValueError):
    code = "invalid_request"
    http_status = 422
    default_fix = "See the API reference at /docs for the expected request."


class MalformedRequestError(RequestError):
    code = "invalid_multipart"
    http_status = 400
    default_fix = "Send multipart/form-data with a 'file' part and a 'metadata' JSON part (curl -F file=@x -F metadata='{...}')."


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


class UploadInterruptedError(CoralError, OSError):
    # 503: nothing was cataloged and the same upload again succeeds (robots and clients retry 5xx).
    code = "upload_interrupted"
    http_status = 503
    default_fix = (
        "Retry the upload. The stored bytes were removed (by `coral gc` or `coral fsck --repair`) before the "
        "catalog row was committed, which happens only when committing took longer than CORAL_UPLOAD_INTENT_TTL_SECONDS."
    )
