"""``coral fsck [--repair]``: check every stored blob against the catalog, end to end.

For each distinct ``sha256`` the catalog's expert rows point to, the blob must
exist, be ``size_bytes`` long and hash to that sha256 (the whole file is read:
a flipped byte is found, not only a truncation). Blobs no row points to are
listed as orphans and temp files of dead uploads as leftovers; both are
``coral gc``'s job, so fsck reports them and never deletes anything.

``--repair`` acts on the bad blobs only (wrong size, wrong hash, or missing):

* the bad file is *moved* to ``<data dir>/quarantine/<sha256>.<utc stamp>``
  (never deleted: an operator may want the bytes), with a ``.json`` next to it
  saying why and which expert rows pointed to it;
* every row pointing to it is yanked (hidden from lists and lookups, so robots
  resolving an instruction get the previous good version), and its download
  answers ``410 blob_missing`` (the blob is gone from the store), never the
  bad bytes. The reason is in the quarantine ``.json`` (the catalog has no
  free-text column for it). Uploading the same good file again puts its bytes
  back (the upload answers 200 with the existing record and its download works
  again); the row stays yanked until an admin decides otherwise.

Exit status: 0 when everything is consistent (orphans and leftovers alone do
not fail the check: ``coral gc`` removes them), 1 when some row's blob is bad.
After ``--repair`` the exit status is 0 if every bad blob was quarantined.

Only local folder stores can be repaired (quarantine is a rename on the same
filesystem); other stores are checked through the store protocol.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

import click

from manager.cli_support import Command, examples
from registry.cli_common import local_options, open_db

if TYPE_CHECKING:  # `coral --help` must not import SQLAlchemy
    from registry.db import Database
    from registry.store import BlobStore

QUARANTINE = "quarantine"


@dataclass(frozen=True)
class BadBlob:
    sha256: str
    #: "missing", "size" or "hash".
    problem: str
    detail: str
    expert_ids: tuple[int, ...]


@dataclass
class FsckReport:
    checked: int = 0
    checked_bytes: int = 0
    bad: list[BadBlob] = field(default_factory=list)
    orphans: list[str] = field(default_factory=list)
    temp_files: list[str] = field(default_factory=list)
    quarantined: list[str] = field(default_factory=list)
    #: Blobs without a row that a live upload intent names: an upload between storing and cataloging them.
    in_flight: list[str] = field(default_factory=list)
    #: Upload intents past their expiry (crashed uploaders); ``coral gc`` removes them.
    stale_intents: list[str] = field(default_factory=list)
    #: Missing blobs an earlier ``--repair`` quarantined, all of whose rows are yanked: handled, not bad.
    already_quarantined: list[str] = field(default_factory=list)
    yanked_ids: list[int] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.bad

    @property
    def repaired(self) -> bool:
        return {b.sha256 for b in self.bad} <= set(self.quarantined) | {
            b.sha256 for b in self.bad if b.problem == "missing"
        }


def _hash_blob(store: BlobStore, sha256: str) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    for chunk in store.read(sha256):
        h.update(chunk)
        n += len(chunk)
    return h.hexdigest(), n


def _temp_files(store: BlobStore) -> list[str]:
    incoming = getattr(store, "incoming", None)
    if not isinstance(incoming, Path) or not incoming.is_dir():
        return []
    return sorted(p.name for p in incoming.iterdir() if p.is_file())


def _quarantined(qdir: Path | None) -> set[str]:
    if qdir is None or not qdir.is_dir():
        return set()
    return {p.name.split(".", 1)[0] for p in qdir.glob("*.json")}


def check(*, db: Database, store: BlobStore, quarantine_dir: Path | None = None) -> FsckReport:
    """Read-only: compare every row's blob with its sha256 and size; list orphans and temp files."""
    from sqlalchemy import select

    from registry import crud, intents
    from registry.models import Expert, UploadIntent

    report = FsckReport()
    with db.read() as session:
        rows = session.execute(
            select(Expert.id, Expert.sha256, Expert.size_bytes, Expert.yanked).order_by(Expert.id)
        ).all()
    by_sha: dict[str, tuple[int, list[int]]] = {}
    live: set[str] = set()
    for expert_id, sha, size, yanked in rows:
        by_sha.setdefault(sha, (int(size), []))[1].append(int(expert_id))
        if not yanked:
            live.add(sha)
    done = _quarantined(quarantine_dir)
    for sha, (size, ids) in sorted(by_sha.items()):
        info = store.stat(sha)
        if info is None and sha in done and sha not in live:
            report.already_quarantined.append(sha)
            continue
        if info is None:
            report.bad.append(BadBlob(sha, "missing", "no blob in the store", tuple(ids)))
            continue
        if info.size != size:
            report.bad.append(BadBlob(sha, "size", f"{info.size} bytes, the catalog says {size}", tuple(ids)))
            continue
        try:
            digest, n = _hash_blob(store, sha)
        except OSError as exc:
            report.bad.append(BadBlob(sha, "missing", f"unreadable: {exc}", tuple(ids)))
            continue
        report.checked += 1
        report.checked_bytes += n
        if digest != sha:
            report.bad.append(BadBlob(sha, "hash", f"the bytes hash to {digest}", tuple(ids)))
    unreferenced = sorted(b.sha256 for b in store.iter_blobs() if b.sha256 not in by_sha)
    # Read after the listing (registry.intents): a blob listed while its upload commits is named by a live
    # intent or, by now, by a row; upload intents are bookkeeping, not catalog content, and never fail the check.
    now = datetime.now(timezone.utc)
    with db.read() as session:
        pending = intents.live_sha256s(session, now=now)
        committed = crud.referenced_blobs(session, candidates=unreferenced)
        stale = session.scalars(
            select(UploadIntent).where(UploadIntent.expires_at <= now).order_by(UploadIntent.started_at)
        ).all()
        report.stale_intents = [f"{s.id} by {s.host} pid {s.pid} ({s.sha256 or 'no sha256 yet'})" for s in stale]
    report.in_flight = [sha for sha in unreferenced if sha in pending or sha in committed]
    report.orphans = [sha for sha in unreferenced if sha not in pending and sha not in committed]
    report.temp_files = _temp_files(store)
    return report


def repair(*, db: Database, store: BlobStore, data_dir: Path, report: FsckReport) -> None:
    """Quarantine each bad blob (move, never delete) and yank the rows that point to it."""
    from registry.models import Expert, utcnow

    local_path = getattr(store, "local_path", None)
    qdir = data_dir / QUARANTINE
    # Unique per run: a second quarantine of the same sha256 never replaces the first one's bytes.
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    from registry import intents

    # The guard keeps a backup on this host whole; the blob's lock (registry.intents) orders the move with every
    # upload's row commit on every host: an upload that commits after it finds the blob gone and stores it again.
    with store.gc_guard():
        for bad in report.bad:
            note = {
                "sha256": bad.sha256,
                "problem": bad.problem,
                "detail": bad.detail,
                "expert_ids": list(bad.expert_ids),
                "quarantined_at": stamp,
            }
            qdir.mkdir(parents=True, exist_ok=True)
            dest = qdir / f"{bad.sha256}.{stamp}"
            with db.write() as session:
                intents.lock_blob(session, bad.sha256)
                if bad.problem != "missing":
                    if local_path is None:
                        raise NotImplementedError(f"{store.describe()}: quarantine needs a local folder store")
                    src = Path(local_path(bad.sha256))
                    note["from"] = str(src)
                    os.replace(src, dest)
                    fd = os.open(src.parent, os.O_RDONLY | os.O_DIRECTORY)
                    try:
                        os.fsync(fd)
                    finally:
                        os.close(fd)
                    report.quarantined.append(bad.sha256)
                # The note makes the next fsck count this sha256 as handled; written after the move.
                Path(f"{dest}.json").write_text(json.dumps(note, indent=2) + "\n")
                for expert_id in bad.expert_ids:
                    expert = session.get(Expert, expert_id)
                    if expert is not None and not expert.yanked:
                        expert.yanked = True
                        expert.yanked_at = utcnow()
                        report.yanked_ids.append(expert_id)


def format_report(report: FsckReport, *, repair_requested: bool, elapsed_s: float) -> list[str]:
    lines: list[str] = []
    for bad in report.bad:
        ids = ", ".join(str(i) for i in bad.expert_ids)
        lines.append(f"BAD      {bad.sha256} ({bad.problem}: {bad.detail}); expert(s) {ids}")
    for sha in report.orphans:
        lines.append(f"ORPHAN   {sha} (no row points to it; `coral gc` removes it)")
    for name in report.temp_files:
        lines.append(f"TEMP     {name} (an upload's temp file; `coral gc` removes dead ones)")
    for sha in report.in_flight:
        lines.append(f"IN FLIGHT {sha} (an upload is cataloging it; `coral gc` keeps it)")
    for intent in report.stale_intents:
        lines.append(f"STALE INTENT {intent} (its uploader is gone; `coral gc` removes it)")
    for sha in report.quarantined:
        lines.append(f"QUARANTINED {sha}")
    for sha in report.already_quarantined:
        lines.append(f"(quarantined earlier) {sha}: its experts are yanked and answer 410")
    if report.yanked_ids:
        lines.append("YANKED   expert(s) " + ", ".join(str(i) for i in report.yanked_ids))
    lines.append(
        f"fsck: {report.checked} blob(s) verified ({report.checked_bytes} bytes) in {elapsed_s:.1f}s; "
        f"{len(report.bad)} bad, {len(report.already_quarantined)} quarantined earlier, "
        f"{len(report.orphans)} orphan(s), {len(report.temp_files)} temp file(s)"
    )
    if report.bad and not repair_requested:
        lines.append("fsck: run `coral fsck --repair` to quarantine the bad blobs and yank their experts")
    return lines


def run(*, db: Database, store: BlobStore, data_dir: Path, do_repair: bool) -> tuple[FsckReport, list[str], int]:
    """Check (and optionally repair); returns the report, its printable lines and the exit status."""
    t0 = time.monotonic()
    report = check(db=db, store=store, quarantine_dir=data_dir / QUARANTINE)
    if do_repair and report.bad:
        repair(db=db, store=store, data_dir=data_dir, report=report)
    lines = format_report(report, repair_requested=do_repair, elapsed_s=time.monotonic() - t0)
    code = 0 if report.ok or (do_repair and report.repaired) else 1
    return report, lines, code


@click.command(
    "fsck",
    cls=Command,
    help="Verify every blob against the catalog (sha256 and size).",
    epilog=examples(
        "coral fsck --data-dir /srv/coral",
        "coral fsck --repair --data-dir /srv/coral",
    ),
)
@local_options
@click.option("--repair", is_flag=True, help="quarantine bad blobs into <data dir>/quarantine and yank their experts")
def fsck_command(data_dir: Path | None, database_url: str | None, repair: bool) -> int:
    from registry.store import open_store

    settings, db = open_db(data_dir, database_url)
    try:
        _, lines, code = run(db=db, store=open_store(settings), data_dir=settings.data_dir, do_repair=repair)
    finally:
        db.dispose()
    for line in lines:
        print(line)
    return code
