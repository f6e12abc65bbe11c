"""The upload flow after the bytes are on disk: validate -> backbone check -> blob -> row.

One way, no back and forth (DESIGN.md, "Flows"): the temp file written by
``registry.api.multipart`` is checked by :func:`manager.format.validate_expert_file`
(no torch), its backbone must be registered, then the upload's intent is given
the sha256, the blob is made durable and only then is the catalog row committed
(with the intent deleted in the same transaction): the protocol in
:mod:`registry.intents` keeps ``coral gc`` on any host off the blob meanwhile.
Any failure before the blob is stored removes the temp file and leaves no row.

Everything here is blocking (file reads, fsync, database); the API runs it in
a worker thread.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError
from sqlalchemy.exc import IntegrityError

from manager.errors import ConflictError, MetadataError
from manager.format import ExpertMetadata, validate_expert_file
from manager.text import normalize_instruction
from registry import crud, intents
from registry.db import Database
from registry.errors import UnknownBackboneError, UploadInterruptedError
from registry.models import Backbone, Expert
from registry.schemas import MAX_TAGS, NAME_RE, TAG_RE, ExpertUploadMetadata
from registry.settings import Settings
from registry.store import BlobStore, BlobWriter

log = logging.getLogger("registry.uploads")
MAX_NORMALIZED_BYTES = 2000
_INSERT_ATTEMPTS = 8


def parse_declared(raw: dict[str, Any] | None) -> ExpertMetadata | None:
    """The multipart ``metadata`` part, checked for unknown keys and types, as ExpertMetadata."""
    if raw is None:
        return None
    try:
        ExpertUploadMetadata.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "metadata"
        known = ", ".join(ExpertUploadMetadata.model_fields)
        raise MetadataError(
            f"metadata field {key!r}: {first['msg']}",
            field=key,
            fix=f"The metadata part is a JSON object with these keys: {known}.",
        ) from None
    return ExpertMetadata.from_mapping(raw, source="metadata")


def check_name_and_tags(meta: ExpertMetadata) -> None:
    """Names and tags end up in file names and URLs: refuse anything path-like."""
    if meta.name is not None and (not NAME_RE.match(meta.name) or ".." in meta.name):
        raise MetadataError(
            f"name {meta.name[:100]!r} is not allowed: use 1-200 letters, digits and _ . + = @ - "
            "(no '/', '\\', '..' or leading dot)",
            field="name",
            fix="Pick a plain name such as 'bowl-on-plate-r16', or leave it out.",
        )
    if len(meta.tags) > MAX_TAGS:
        raise MetadataError(f"{len(meta.tags)} tags is more than the {MAX_TAGS} allowed", field="tags")
    for tag in meta.tags:
        if not TAG_RE.match(tag) or ".." in tag:
            raise MetadataError(
                f"tag {tag[:100]!r} is not allowed: use 1-100 letters, digits and _ . : + / = @ -",
                field="tags",
            )


def default_name(normalized: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "-", normalized).strip("-")[:80].strip("-")
    return slug or "expert"


@dataclass(frozen=True)
class IngestResult:
    expert: Expert
    created: bool


def ingest(
    *,
    db: Database,
    store: BlobStore,
    settings: Settings,
    writer: BlobWriter,
    declared_raw: dict[str, Any] | None,
    uploader: str | None,
    intent_id: str | None = None,
) -> IngestResult:
    """Validate a finished upload and catalog it (201) or find the same expert already there (200).

    ``intent_id`` is the upload's intent (:func:`registry.intents.begin`, before streaming); one is
    recorded here if it is None. It is deleted on every way out: with the row, or on failure.
    """
    if intent_id is None:
        intent_id = intents.begin(db, ttl_seconds=settings.upload_intent_ttl_seconds)
    try:
        return _ingest(db=db, store=store, settings=settings, writer=writer, declared_raw=declared_raw,
                       uploader=uploader, intent_id=intent_id)
    except BaseException:
        intents.drop(db, intent_id)
        raise


def _ingest(
    *,
    db: Database,
    store: BlobStore,
    settings: Settings,
    writer: BlobWriter,
    declared_raw: dict[str, Any] | None,
    uploader: str | None,
    intent_id: str,
) -> IngestResult:
    try:
        declared = parse_declared(declared_raw)
        spec = validate_expert_file(
            writer.path,
            declared,
            max_bytes=settings.max_upload_bytes,
            max_header_bytes=settings.max_header_bytes,
        )
        meta = spec.metadata
        check_name_and_tags(meta)
        assert meta.task_instruction is not None and meta.backbone_hash is not None
        normalized = normalize_instruction(meta.task_instruction)
        if not normalized:
            raise MetadataError(
                f"task_instruction {meta.task_instruction!r} has no words once normalized",
                field="task_instruction",
            )
        if len(normalized.encode()) > MAX_NORMALIZED_BYTES:
            raise MetadataError(
                f"task_instruction is {len(normalized.encode())} bytes once normalized; the limit is {MAX_NORMALIZED_BYTES}",
                field="task_instruction",
            )
        sha = writer.sha256 or writer.finish()
        with db.read() as session:
            if session.get(Backbone, meta.backbone_hash) is None:
                raise UnknownBackboneError(
                    f"backbone {meta.backbone_hash} is not registered on this registry", field="backbone_hash"
                )
            existing = crud.find_expert_by_content(
                session, backbone_hash=meta.backbone_hash, normalized_instruction=normalized, sha256=sha
            )
            # A row whose blob is gone (lost, or quarantined by `coral fsck --repair`) gets these
            # verified bytes back below instead of a 200 that points at nothing.
            duplicate = existing if existing is not None and store.stat(sha) is not None else None
        if duplicate is not None:
            writer.abort()
            intents.drop(db, intent_id)
            return IngestResult(duplicate, False)
        # U3 then U4 (registry.intents): the intent names the sha256 before the blob has its address.
        intents.bind(db, intent_id, sha, ttl_seconds=settings.upload_intent_ttl_seconds)
        store.commit(writer)
    except BaseException:
        writer.abort()
        raise

    name = meta.name or default_name(normalized)
    # From here the bytes are durable; a failure below leaves at most an orphan blob for `coral gc`.
    for _attempt in range(_INSERT_ATTEMPTS):
        try:
            with db.write() as session:
                # U5: under the blob's lock, so no gc or purge deletes it between this check and the commit.
                intents.lock_blob(session, sha)
                if store.stat(sha) is None:
                    raise UploadInterruptedError(
                        f"the stored bytes {sha} were removed before the catalog row was committed", field="file"
                    )
                existing = crud.find_expert_by_content(
                    session, backbone_hash=meta.backbone_hash, normalized_instruction=normalized, sha256=sha
                )
                intents.finish(session, intent_id)
                if existing is not None:
                    return IngestResult(existing, False)
                expert = crud.create_expert(
                    session, metadata=meta, name=name, sha256=sha, size_bytes=writer.size, uploader=uploader
                )
            return IngestResult(expert, True)
        except IntegrityError as exc:
            # Two uploads for one task raced for a version number (PostgreSQL; SQLite
            # serializes writers): the loser retries with the next one.
            log.info("upload insert clashed, retrying: %s", exc.orig)
            continue
    raise ConflictError(
        f"could not assign a version to {meta.task_instruction!r} after {_INSERT_ATTEMPTS} attempts",
        fix="Too many concurrent uploads for one task; retry the upload.",
        status_code=409,
    )
