"""Stream a multipart upload straight into a blob store temp file, hashing as it goes.

FastAPI's ``UploadFile`` would spool the whole file to a SpooledTemporaryFile
and make us copy it again; here ``python_multipart``'s streaming parser runs
over ``request.stream()`` and the ``file`` part's bytes go, in 1 MiB batches,
to :class:`registry.store.BlobWriter` in a worker thread (so hashing and disk
writes never block the event loop). The ``metadata`` part (small JSON) may come
before or after the file. Sizes are enforced while streaming: a body that
announces, or turns out, too large is refused with 413 before more is stored.

On any failure the temp file is removed before the error propagates.
"""

from __future__ import annotations

import json
import logging
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect, Request

from manager.errors import FileTooLargeError, MetadataError
from registry.errors import MalformedRequestError, PayloadTooLargeError, RequestError, UnsupportedMediaTypeError
from registry.store import BlobStore, BlobWriter

log = logging.getLogger("registry.upload")
FLUSH_BYTES = 1 << 20
#: After refusing a body we read (and drop) up to this much more, so that a
#: client still sending gets to read our error instead of a reset connection.
DRAIN_BYTES = 64 << 20
#: Multipart framing (boundaries, part headers) allowed on top of the file and metadata.
FRAMING_SLACK = 64 * 1024
PARTS = ("file", "metadata")


@dataclass
class ReceivedUpload:
    writer: BlobWriter
    metadata: dict[str, Any] | None
    filename: str | None


@dataclass
class _State:
    max_file_bytes: int
    max_metadata_bytes: int
    header_field: bytearray = field(default_factory=bytearray)
    header_value: bytearray = field(default_factory=bytearray)
    headers: dict[str, str] = field(default_factory=dict)
    part: str | None = None
    seen: set[str] = field(default_factory=set)
    file_bytes: int = 0
    pending: list[bytes] = field(default_factory=list)
    pending_bytes: int = 0
    metadata: bytearray = field(default_factory=bytearray)
    filename: str | None = None
    ended: bool = False

    # ------------------------------------------------------------------ parser callbacks
    def on_part_begin(self) -> None:
        self.headers = {}
        self.part = None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self.header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self.header_value += data[start:end]

    def on_header_end(self) -> None:
        self.headers[self.header_field.decode("latin-1").strip().lower()] = self.header_value.decode("latin-1").strip()
        self.header_field.clear()
        self.header_value.clear()

    def on_headers_finished(self) -> None:
        disposition, params = parse_options_header(self.headers.get("content-disposition", ""))
        name = params.get(b"name", b"").decode("utf-8", "replace")
        if disposition != b"form-data" or not name:
            raise MalformedRequestError(
                "a multipart part has no 'Content-Disposition: form-data; name=...'", field="multipart"
            )
        if name not in PARTS:
            raise RequestError(
                f"unexpected multipart part {name[:100]!r}; send only {list(PARTS)}",
                field=name[:100],
                fix="Send the expert as the 'file' part and its JSON description as the 'metadata' part.",
            )
        if name in self.seen:
            raise RequestError(f"the multipart part {name!r} is given twice", field=name)
        self.seen.add(name)
        self.part = name
        if name == "file":
            raw = params.get(b"filename")
            # Kept for logs only: a client's file name never reaches the filesystem.
            self.filename = raw.decode("utf-8", "replace")[:200] if raw else None

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        n = end - start
        if self.part == "file":
            self.file_bytes += n
            if self.file_bytes > self.max_file_bytes:
                raise FileTooLargeError(f"the file is over the limit of {self.max_file_bytes} bytes", field="file")
            self.pending.append(bytes(data[start:end]))
            self.pending_bytes += n
        elif self.part == "metadata":
            if len(self.metadata) + n > self.max_metadata_bytes:
                raise PayloadTooLargeError(
                    f"the metadata part is over {self.max_metadata_bytes} bytes", field="metadata"
                )
            self.metadata += data[start:end]

    def on_part_end(self) -> None:
        self.part = None

    def on_end(self) -> None:
        self.ended = True

    def take_pending(self) -> bytes:
        data = b"".join(self.pending)
        self.pending.clear()
        self.pending_bytes = 0
        return data


def _parse_metadata(raw: bytes) -> dict[str, Any]:
    try:
        value = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise MetadataError(
            f"the metadata part is not valid JSON ({exc})",
            field="metadata",
            fix='Send a JSON object, e.g. {"task_instruction": "...", "backbone_hash": "...", "alpha": 32}.',
        ) from None
    if not isinstance(value, dict):
        raise MetadataError(f"the metadata part is a JSON {type(value).__name__}, not an object", field="metadata")
    return value


async def _drain(stream: AsyncIterator[bytes]) -> None:
    drained = 0
    try:
        async for chunk in stream:
            drained += len(chunk)
            if drained > DRAIN_BYTES:
                break
    except (ClientDisconnect, OSError):
        pass


async def receive_upload(
    request: Request,
    store: BlobStore,
    *,
    max_file_bytes: int,
    max_metadata_bytes: int,
) -> ReceivedUpload:
    """Read the request body into a finished (fsynced, hashed) temp upload plus the parsed metadata."""
    boundary = _boundary(request)
    stream = request.stream().__aiter__()
    await _refuse_declared_oversize(
        request, stream, max_file_bytes + max_metadata_bytes + FRAMING_SLACK, max_file_bytes
    )
    state = _State(max_file_bytes=max_file_bytes, max_metadata_bytes=max_metadata_bytes)
    parser = _parser(boundary, state)
    writer = await run_in_threadpool(store.new_upload)
    try:
        await _stream_into(stream, parser, state, writer)
        _check_complete(state)
        metadata = _parse_metadata(bytes(state.metadata)) if "metadata" in state.seen else None
        await run_in_threadpool(writer.finish)
        return ReceivedUpload(writer=writer, metadata=metadata, filename=state.filename)
    except BaseException:
        writer.abort()  # synchronous on purpose: it must run even when the task is being cancelled
        raise


def _boundary(request: Request) -> bytes:
    """The multipart boundary of the request's Content-Type; a clear refusal if it has none."""
    mime, params = parse_options_header(request.headers.get("content-type", ""))
    if mime != b"multipart/form-data":
        raise UnsupportedMediaTypeError(
            f"expected multipart/form-data, got {mime.decode('latin-1')[:100] or 'no Content-Type'!r}",
            field="Content-Type",
        )
    boundary = params.get(b"boundary")
    if not boundary:
        raise MalformedRequestError("the multipart Content-Type has no boundary", field="Content-Type")
    return boundary


async def _refuse_declared_oversize(
    request: Request, stream: AsyncIterator[bytes], max_request_bytes: int, max_file_bytes: int
) -> None:
    """A Content-Length over the limits is refused before a byte is stored (the body drained, so the answer arrives)."""
    declared = request.headers.get("content-length")
    if declared is None:
        return
    try:
        length = int(declared)
    except ValueError:
        raise MalformedRequestError(
            f"Content-Length {declared[:40]!r} is not a number", field="Content-Length"
        ) from None
    if length > max_request_bytes:
        await _drain(stream)
        raise FileTooLargeError(
            f"the request is {length} bytes, over the upload limit of {max_file_bytes} bytes", field="file"
        )


def _parser(boundary: bytes, state: _State) -> MultipartParser:
    callbacks: Any = {
        "on_part_begin": state.on_part_begin,
        "on_part_data": state.on_part_data,
        "on_part_end": state.on_part_end,
        "on_header_field": state.on_header_field,
        "on_header_value": state.on_header_value,
        "on_header_end": state.on_header_end,
        "on_headers_finished": state.on_headers_finished,
        "on_end": state.on_end,
    }
    try:
        return MultipartParser(boundary, callbacks)
    except Exception as exc:  # a boundary python_multipart refuses (e.g. too long)
        raise MalformedRequestError(f"bad multipart boundary: {exc}", field="Content-Type") from None


async def _stream_into(
    stream: AsyncIterator[bytes], parser: MultipartParser, state: _State, writer: BlobWriter
) -> None:
    """The body through the parser, the file part's bytes into ``writer`` in FLUSH_BYTES batches (the hot loop)."""
    try:
        async for chunk in stream:
            parser.write(chunk)
            if state.pending_bytes >= FLUSH_BYTES:
                await run_in_threadpool(writer.write, state.take_pending())
        parser.finalize()
    except ClientDisconnect:
        raise MalformedRequestError("the client disconnected before the upload finished", field="file") from None
    except MultipartParseError as exc:
        await _drain(stream)
        raise MalformedRequestError(f"the multipart body is malformed: {exc}", field="multipart") from None
    except (FileTooLargeError, RequestError):
        await _drain(stream)
        raise
    if state.pending_bytes:
        await run_in_threadpool(writer.write, state.take_pending())


def _check_complete(state: _State) -> None:
    if not state.ended:
        raise MalformedRequestError("the multipart body ended before its closing boundary", field="multipart")
    if "file" not in state.seen:
        raise RequestError(
            "the upload has no 'file' part",
            field="file",
            fix="Send the expert file as the multipart part named 'file' (curl -F file=@expert.safetensors).",
        )
