"""The upload flow after the bytes are on disk: validate -> backbone check -> blob -> row.

One way, no back and forth: the temp file written by
``registry.api.multipart`` is checked by :func:`manager.format.validate_expert_file`
(no torch), its backbone must be registered, then the upload's intent is given
the sha256, the blob is made durable and only then is the catalog row committed
(with the intent deleted in the same transaction): the protocol in
:mod:`registry.intents` keeps ``coral gc`` on any host off the blob meanwhile.
Any failure before the blob is stored removes the temp file and leaves no row.

A failure after the intent was recorded is undone through the database
(:class:`Leftovers`): the intent is deleted and, if the upload got as far as
naming its sha256, the blob too unless a row or another live intent names it
(under the blob's lock, as gc does). When the failure *is* the database (a
PostgreSQL restart, a locked or read-only SQLite file), that undo cannot run
yet: it is kept and retried in the background until the database answers, so
an upload cut by a database fault leaves no orphan blob and no stale intent
once the database is back. Only a process that dies before then leaves them
to ``coral gc`` (the intent expires after ``CORAL_UPLOAD_INTENT_TTL_SECONDS``).

Everything here is blocking (file reads, fsync, database); the API runs it in
a worker thread.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import uuid
from dataclasses import dataclass
from typing import Any

from pydantic import ValidationError
from sqlalchemy import delete
from sqlalchemy.exc import IntegrityError

from manager.errors import ConflictError, MetadataError
from manager.format import ExpertMetadata, validate_expert_file
from manager.text import normalize_instruction
from registry import crud, intents
from registry.db import Database
from registry.errors import UnknownBackboneError, UploadInterruptedError
from registry.models import Backbone, Expert, UploadIntent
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


@dataclass(frozen=True)
class _Leftover:
    intent_id: str
    #: The blob this upload may have put under its address (it named it in its intent), else None.
    sha256: str | None
    db: Database
    store: BlobStore


class Leftovers:
    """What failed uploads must undo in the database, done now or, while the database fails, later.

    One per process (:data:`LEFTOVERS`); a daemon thread retries with backoff until the queue
    is empty (see the module docstring).
    """

    def __init__(self, *, first_delay: float = 0.25, max_delay: float = 5.0) -> None:
        self._pending: dict[str, _Leftover] = {}
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.first_delay = first_delay
        self.max_delay = max_delay

    def undo(self, *, db: Database, store: BlobStore, intent_id: str, sha256: str | None, now: bool = True) -> bool:
        """Delete the intent (and the blob if unused); True if done. ``now=False``: straight to the queue
        (the database has just failed; waiting for it here would only hold the request)."""
        item = _Leftover(intent_id, sha256, db, store)
        if now:
            try:
                _undo(item)
                return True
            except Exception as exc:
                log.warning(
                    "could not undo upload %s yet (retrying in the background): %s",
                    intent_id,
                    str(exc).splitlines()[0] if str(exc) else type(exc).__name__,
                )
        with self._lock:
            self._pending[intent_id] = item
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="coral-upload-undo", daemon=True)
                self._thread.start()
        self._wake.set()
        return False

    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def _run(self) -> None:
        delay = self.first_delay
        while True:
            self._wake.wait(delay)
            self._wake.clear()
            with self._lock:
                items = list(self._pending.values())
            if not items:
                with self._lock:
                    if not self._pending:
                        self._thread = None
                        return
                continue
            failed = False
            for item in items:
                try:
                    _undo(item)
                except Exception:
                    failed = True
                    break  # the database still fails; the rest would too
                with self._lock:
                    self._pending.pop(item.intent_id, None)
                log.info("undid failed upload %s%s", item.intent_id, f" (blob {item.sha256})" if item.sha256 else "")
            delay = min(self.max_delay, delay * 2) if failed else self.first_delay


def _undo(item: _Leftover) -> None:
    """One transaction under the blob's lock (as gc's deleter): drop the intent; drop the blob unless named."""
    # The store's guard only where a blob may go: a backup on this host then keeps it whole (as purge does).
    guard = item.store.gc_guard() if item.sha256 is not None else contextlib.nullcontext()
    with guard, item.db.write() as session:
        if item.sha256 is not None:
            intents.lock_blob(session, item.sha256)
        session.execute(delete(UploadIntent).where(UploadIntent.id == item.intent_id))
        if item.sha256 is not None and not intents.blob_in_use(session, item.sha256):
            item.store.delete(item.sha256)


#: The process's queue of uploads to undo.
LEFTOVERS = Leftovers()


def begin(db: Database, store: BlobStore, *, ttl_seconds: float) -> str:
    """U1 (:func:`registry.intents.begin`) with the id chosen first: a commit that failed may still have
    happened (SQLite after a failed fsync, a PostgreSQL connection lost at COMMIT), so a failure queues
    the intent's removal too."""
    intent_id = uuid.uuid4().hex
    try:
        return intents.begin(db, ttl_seconds=ttl_seconds, intent_id=intent_id)
    except BaseException as exc:
        LEFTOVERS.undo(db=db, store=store, intent_id=intent_id, sha256=None, now=db.fault(exc) is None)
        raise


@dataclass
class _Progress:
    #: Set once the intent names the sha256 (U3): from then on the blob may exist under its address.
    bound_sha256: str | None = None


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
        intent_id = begin(db, store, ttl_seconds=settings.upload_intent_ttl_seconds)
    progress = _Progress()
    try:
        return _ingest(
            db=db,
            store=store,
            settings=settings,
            writer=writer,
            declared_raw=declared_raw,
            uploader=uploader,
            intent_id=intent_id,
            progress=progress,
        )
    except BaseException as exc:
        LEFTOVERS.undo(db=db, store=store, intent_id=intent_id, sha256=progress.bound_sha256, now=db.fault(exc) is None)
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
    progress: _Progress,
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
                f"task_instruction is {len(normalized.encode())} bytes once normalized; "
                f"the limit is {MAX_NORMALIZED_BYTES}",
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
            LEFTOVERS.undo(db=db, store=store, intent_id=intent_id, sha256=None)
            return IngestResult(duplicate, False)
        # U3 then U4 (registry.intents): the intent names the sha256 before the blob has its address.
        intents.bind(db, intent_id, sha, ttl_seconds=settings.upload_intent_ttl_seconds)
        progress.bound_sha256 = sha
        store.commit(writer)
    except BaseException:
        writer.abort()
        raise

    name = meta.name or default_name(normalized)
    # From here the bytes are durable; a failure below is undone by ingest (Leftovers).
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
