"""``/experts``: upload (streamed multipart), list and look up, yank or purge, download with ETag and Range."""

from __future__ import annotations

import logging
import re
import time
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request, Response, status
from fastapi.responses import JSONResponse, RedirectResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool

from manager.text import normalize_instruction
from registry import crud
from registry.api.deps import (
    AdminDep,
    DatabaseDep,
    GenerationDep,
    PageCacheDep,
    ReadDep,
    SessionDep,
    SessionReleasingRoute,
    SettingsDep,
    StoreDep,
    WriteDep,
    WriteSessionDep,
)
from registry.api.multipart import receive_upload
from registry.api.responses import STORAGE_FULL, CursorQuery, responses
from registry.api.zerocopy import FileRangeResponse
from registry.catalog_cache import SCOPE_KEY, Page, PageCache, etag_matches, list_headers, read_generation
from registry.db import Database
from registry.errors import BlobMissingError
from registry.gc import delete_blob_if_unused
from registry.schemas import SHA256_INPUT_PATTERN, ExpertList, ExpertPublic, ExpertSort, expert_page_json
from registry.uploads import LEFTOVERS, ingest
from registry.uploads import begin as begin_upload

log = logging.getLogger("registry.upload")
router = APIRouter(prefix="/experts", tags=["experts"], route_class=SessionReleasingRoute)
ExpertId = Annotated[int, Path(ge=1, le=2**31 - 1, description="The expert's id.")]

_UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    # Any other part is refused (registry.api.multipart.PARTS).
                    "additionalProperties": False,
                    "properties": {
                        "file": {"type": "string", "format": "binary", "description": "The expert (.safetensors)."},
                        "metadata": {
                            "type": "string",
                            "description": (
                                "JSON object: task_instruction, backbone_hash, alpha (required unless the file "
                                "header gives them), optional name, tags, rank, target_modules, modules_to_save, "
                                "scaling, dtype. Values the header also gives must agree."
                            ),
                        },
                    },
                },
                "encoding": {"metadata": {"contentType": "application/json"}},
            }
        },
    }
}


@router.post(
    "",
    response_model=ExpertPublic,
    status_code=status.HTTP_201_CREATED,
    openapi_extra=_UPLOAD_BODY,
    responses={
        200: {
            "model": ExpertPublic,
            "description": "The same bytes for the same task and backbone: the existing expert.",
        },
        **responses(400, 401, 403, 409, 413, 415, 422, STORAGE_FULL),
    },
)
async def upload_expert(
    request: Request, principal: WriteDep, db: DatabaseDep, store: StoreDep, settings: SettingsDep
) -> JSONResponse:
    """Upload an expert file: streamed to disk while hashed, validated without torch, stored once."""
    t0 = time.perf_counter()
    # U1 (registry.intents): the upload is recorded before its first byte; ingest deletes the intent.
    intent_id = await run_in_threadpool(lambda: begin_upload(db, store, ttl_seconds=settings.upload_intent_ttl_seconds))
    try:
        received = await receive_upload(
            request, store, max_file_bytes=settings.max_upload_bytes, max_metadata_bytes=settings.max_metadata_bytes
        )
    except BaseException:
        # Deleted now, or once the database answers again if it is what failed (registry.uploads.Leftovers).
        await run_in_threadpool(lambda: LEFTOVERS.undo(db=db, store=store, intent_id=intent_id, sha256=None))
        raise
    t1 = time.perf_counter()
    result = await run_in_threadpool(
        lambda: ingest(
            db=db,
            store=store,
            settings=settings,
            writer=received.writer,
            declared_raw=received.metadata,
            uploader=principal.name,
            intent_id=intent_id,
        )
    )
    log.info(
        "upload by %s: %d bytes streamed in %.2fs, validated and stored in %.2fs (%s, expert %d)",
        principal.name,
        received.writer.size,
        t1 - t0,
        time.perf_counter() - t1,
        "new" if result.created else "existing",
        result.expert.id,
    )
    body = ExpertPublic.model_validate(result.expert).model_dump(mode="json")
    code = status.HTTP_201_CREATED if result.created else status.HTTP_200_OK
    headers = {"Location": body["file_url"].rsplit("/file", 1)[0]}
    return JSONResponse(body, status_code=code, headers=headers)


@router.get(
    "",
    response_model=ExpertList,
    responses={
        **responses(401, 422),
        304: {"description": "If-None-Match matched the page's ETag: the catalog has not changed that page."},
    },
)
async def list_experts(
    request: Request,
    db: DatabaseDep,
    cache: PageCacheDep,
    generations: GenerationDep,
    _: ReadDep,
    backbone_hash: Annotated[str | None, Query(pattern=SHA256_INPUT_PATTERN)] = None,
    instruction: Annotated[
        str | None,
        Query(max_length=4000, description="Exact task, compared after normalization (case, punctuation, spaces)."),
    ] = None,
    q: Annotated[str | None, Query(max_length=200, description="Substring of the instruction or the name.")] = None,
    tag: Annotated[list[str] | None, Query(description="Repeat for several; all must match.")] = None,
    min_success_rate: Annotated[float | None, Query(ge=0, le=1, description="On the latest evaluation.")] = None,
    include_yanked: bool = False,
    latest: Annotated[bool, Query(description="Only the highest version per (backbone, task).")] = False,
    sha256: Annotated[str | None, Query(pattern=SHA256_INPUT_PATTERN)] = None,
    sort: ExpertSort = "-created_at",
    limit: Annotated[int, Query(ge=1, le=crud.MAX_LIMIT)] = crud.DEFAULT_LIMIT,
    cursor: CursorQuery = None,
) -> Response:
    """A page of experts, newest first by default; the ETag changes only when the catalog does.

    Pages are kept per catalog generation (``registry.catalog_cache``): a repeated query reads one
    counter and sends bytes it already has; any write to the catalog moves the counter first.
    """
    filters = crud.ExpertFilters(
        backbone_hash=backbone_hash.lower() if backbone_hash else None,
        instruction=None if instruction is None else normalize_instruction(instruction),
        q=q,
        tags=tuple(tag or ()),
        min_success_rate=min_success_rate,
        include_yanked=include_yanked,
        latest=latest,
        sha256=sha256.lower() if sha256 else None,
    )
    key = (filters, sort, limit, cursor)
    generation = request.scope.get(SCOPE_KEY) if cache.max_bytes else None
    if generation is None and cache.max_bytes:
        generation = await generations.current()
    cached = cache.page(generation, key) if generation is not None else None
    served = "hit"
    if cached is None:
        served = "miss"
        generation, page = await run_in_threadpool(_compute_page, db, cache, filters, sort, limit, cursor)
    else:
        page = cached
    if generation is not None:
        cache.remember_query(generation, request.scope.get("query_string", b""), key)
    headers = {k.decode(): v.decode() for k, v in list_headers(page, served)}
    inm = request.headers.get("if-none-match")
    if inm is not None and etag_matches(inm, page.etag):
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    return Response(page.body, media_type="application/json", headers=headers)


def _compute_page(
    db: Database, cache: PageCache, filters: crud.ExpertFilters, sort: str, limit: int, cursor: str | None
) -> tuple[int | None, Page]:
    """One read transaction: the generation first, then rows and count as new as it (registry.catalog_cache)."""
    with db.read() as session:
        generation = read_generation(session) if cache.max_bytes else None

        def count() -> int:
            if generation is not None and (hit := cache.count(generation, filters)) is not None:
                return hit
            n = crud.count_experts(session, filters=filters)
            if generation is not None:
                cache.put_count(generation, filters, n)
            return n

        rows, total, nxt = crud.list_expert_rows(
            session, filters=filters, sort=sort, limit=limit, cursor=cursor, count=count
        )
    page = Page.of(expert_page_json(rows, total, nxt))
    if generation is not None:
        cache.put_page(generation, (filters, sort, limit, cursor), page)
    return generation, page


@router.get("/{expert_id}", response_model=ExpertPublic, responses=responses(401, 404, 422))
def get_expert(expert_id: ExpertId, session: SessionDep, _: ReadDep) -> ExpertPublic:
    return ExpertPublic.model_validate(crud.get_expert(session, expert_id=expert_id))


@router.delete("/{expert_id}", response_model=ExpertPublic, responses=responses(401, 403, 404, 422, STORAGE_FULL))
def delete_expert(
    expert_id: ExpertId,
    session: WriteSessionDep,
    db: DatabaseDep,
    store: StoreDep,
    _: AdminDep,
    purge: Annotated[
        bool, Query(description="Delete the row, its evaluations and (if unused) the file, instead of yanking.")
    ] = False,
) -> ExpertPublic:
    """Yank (hidden from lists, still downloadable by id), or with ``purge=true`` delete for good."""
    if not purge:
        expert = crud.yank_expert(session, expert_id=expert_id)
        session.commit()
        return ExpertPublic.model_validate(expert)
    # The row goes first; its blob only if no other row or upload in flight (on any host) names it,
    # checked and deleted under the blob's lock (registry.intents). The guard keeps a backup on this host whole.
    with store.gc_guard():
        expert, unused = crud.delete_expert(session, expert_id=expert_id)
        public = ExpertPublic.model_validate(expert)
        session.commit()
        if unused:
            delete_blob_if_unused(db=db, store=store, sha256=expert.sha256)
    return public


#: Bigger chunks mean fewer worker-thread hops and event-loop turns per byte (profiled: 1 MiB chunks
#: spent most of the time on per-chunk overhead, not on copying).
DOWNLOAD_CHUNK = 4 << 20


_RANGE_RE = re.compile(r"^bytes=(\d*)-(\d*)$")


def _parse_range(header: str, size: int) -> tuple[int, int] | None:
    """A single ``bytes=`` range as [start, end) — None to serve the whole file (absent/multi/invalid)."""
    m = _RANGE_RE.match(header.strip())
    if not m or (not m.group(1) and not m.group(2)):
        return None  # RFC 9110: a Range we do not understand is ignored
    first, last = m.group(1), m.group(2)
    if first:
        start = int(first)
        end = min(int(last) + 1, size) if last else size
        if last and int(last) < start:
            return None
    else:
        suffix = int(last)
        if suffix == 0:
            raise _Unsatisfiable
        start, end = max(0, size - suffix), size
    if start >= size:
        raise _Unsatisfiable
    return start, end


class _Unsatisfiable(Exception):
    pass


_FILE_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"application/octet-stream": {}}, "description": "The expert file."},
    206: {"content": {"application/octet-stream": {}}, "description": "The requested byte range."},
    304: {"description": "If-None-Match matched the ETag (the sha256)."},
    416: {"description": "The range starts past the end of the file."},
    **responses(401, 404, 410, 422),
}


@router.head(
    "/{expert_id}/file",
    response_class=Response,
    operation_id="head_expert_file",
    summary="Expert file headers",
    description="The headers a GET would answer (size, ETag = sha256, Accept-Ranges), without the bytes.",
    responses=_FILE_RESPONSES,
)
@router.get(
    "/{expert_id}/file",
    response_class=Response,
    operation_id="download_expert_file",
    summary="Download expert file",
    responses={
        **_FILE_RESPONSES,
        307: {
            "description": "CORAL_PRESIGN_DOWNLOADS=1 on S3: a time-limited URL of the object; "
            "ETag still names the sha256."
        },
    },
)
def download_expert(
    expert_id: ExpertId, request: Request, session: SessionDep, store: StoreDep, settings: SettingsDep, _: ReadDep
) -> Response:
    """The file, streamed from the store; ``ETag`` is its sha256, one ``Range`` gives 206.

    With ``CORAL_PRESIGN_DOWNLOADS=1`` on a store that can presign (S3), a GET is
    answered 307 to a time-limited URL of the object instead: the bytes go from
    the object store to the robot, which follows the redirect (keeping its
    ``Range``) and still checks the sha256 named in ``ETag``/``X-Coral-Sha256``.
    """
    expert = crud.get_expert(session, expert_id=expert_id)
    session.close()  # the rest only reads the blob; give the connection back
    sha = expert.sha256
    etag = f'"{sha}"'
    headers = {
        "ETag": etag,
        "Accept-Ranges": "bytes",
        # Content-addressed: these bytes never change under this ETag.
        "Cache-Control": "private, max-age=31536000, immutable",
        "Content-Disposition": f'attachment; filename="{expert.name}.safetensors"',
        "X-Coral-Sha256": sha,
    }
    inm = request.headers.get("if-none-match")
    if inm is not None and etag_matches(inm, etag):
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    info = store.stat(sha)
    if info is None:
        raise BlobMissingError(f"expert {expert_id}'s file {sha} is missing from the store", field="sha256")
    size = info.size
    presign = getattr(store, "presigned_url", None)
    if settings.presign_downloads and presign is not None and request.method == "GET":
        headers["Cache-Control"] = "no-store"  # the URL expires; the bytes behind it do not
        return RedirectResponse(presign(sha), status_code=status.HTTP_307_TEMPORARY_REDIRECT, headers=headers)
    if settings.accel_redirect_prefix and request.method == "GET" and getattr(store, "local_path", None) is not None:
        # nginx serves the bytes (sendfile, its own Range handling) from the same blob folder.
        headers["X-Accel-Redirect"] = f"{settings.accel_redirect_prefix.rstrip('/')}/{sha[:2]}/{sha[2:4]}/{sha}"
        del headers["Accept-Ranges"]  # nginx adds its own; two would be sent (deploy/nginx-accel-location.conf)
        return Response(status_code=status.HTTP_200_OK, headers=headers, media_type="application/octet-stream")
    start, end, code = 0, size, status.HTTP_200_OK
    range_header = request.headers.get("range")
    if_range = request.headers.get("if-range")
    if range_header and (if_range is None or if_range.strip() == etag):
        try:
            rng = _parse_range(range_header, size)
        except _Unsatisfiable:
            return Response(
                status_code=status.HTTP_416_RANGE_NOT_SATISFIABLE,
                headers={**headers, "Content-Range": f"bytes */{size}"},
            )
        if rng is not None:
            start, end = rng
            code = status.HTTP_206_PARTIAL_CONTENT
            headers["Content-Range"] = f"bytes {start}-{end - 1}/{size}"
    headers["Content-Length"] = str(end - start)
    if request.method == "HEAD":
        return Response(status_code=code, headers=headers, media_type="application/octet-stream")
    local_path = getattr(store, "local_path", None)
    if local_path is not None:
        # Opened here, on the route's thread: from now on a concurrent delete cannot take the bytes away.
        try:
            fh = open(local_path(sha), "rb")  # noqa: SIM115 - FileRangeResponse closes it
        except FileNotFoundError:
            raise BlobMissingError(
                f"expert {expert_id}'s file {sha} is missing from the store", field="sha256"
            ) from None
        return FileRangeResponse(fh, offset=start, count=end - start, status_code=code, headers=headers)
    return StreamingResponse(
        store.read(sha, start, end, chunk_size=DOWNLOAD_CHUNK),
        status_code=code,
        headers=headers,
        media_type="application/octet-stream",
    )
