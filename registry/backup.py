"""``coral backup OUT`` and ``coral restore ARCHIVE --data-dir NEW``: a consistent, verified copy.

The archive is one uncompressed tar (expert files are float tensors; they do not
compress) holding

* ``catalog.json``: every row of every catalog table (backbones, experts, tags,
  evaluations, API tokens as their hashes; not ``upload_intents``, which are
  uploads in flight, not content) and the Alembic revision, exported
  through SQLAlchemy in ONE read transaction — a snapshot on both SQLite (WAL:
  a read transaction sees one commit point) and PostgreSQL (``REPEATABLE
  READ``). The same code serves both, and an archive taken on one restores on
  the other;
* ``blobs/<sha256>``: each file the snapshot's rows point to, once; hashed while
  it is copied, so a corrupt blob fails the backup (run ``coral fsck``) instead
  of being archived;
* ``manifest.json`` (last): the sha256 and size of every blob and of
  ``catalog.json``.

Consistency with a running server: the backup holds the store's commit guard
(shared) from the snapshot until the last blob is copied. Uploads do not take
it, so they go on; purge and ``coral gc`` on the same host take it exclusively,
so no blob a snapshot row points to can be deleted under the backup. (A purge
followed by gc on *another* host during the backup can still remove a blob the
snapshot names; the backup then fails reading it and leaves no archive, never
one with a row but no blob.) Blobs are
immutable and every row's blob is stored before the row is committed, so every
snapshot row's blob is there. The archive is written to ``OUT.partial``,
fsynced and renamed: a crash never leaves a half archive under ``OUT``.

Restore verifies before it makes anything visible: first every blob member is
hashed against the manifest (and the catalog against its hash), then the blobs
are stored through the normal store protocol (durable, content-addressed;
without rows they are invisible), and only then are all rows inserted in one
transaction. It refuses a data dir (or database) that already holds a catalog
unless ``--force`` (which replaces it).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import click

from manager.cli_support import Command, examples
from manager.errors import ConflictError, CoralError
from manager.fs import fsync_dir
from registry.cli_common import local_options, open_db

if TYPE_CHECKING:
    from registry.db import Database
    from registry.store import BlobStore

FORMAT = "coral-backup/1"
CATALOG = "catalog.json"
MANIFEST = "manifest.json"
BLOBS = "blobs/"


class BackupError(CoralError, ValueError):
    """An archive that is not a CORAL backup, or does not match its manifest."""

    code = "invalid_backup"
    http_status = 422
    default_fix = "Use an archive written by `coral backup`, copied whole (compare its size and sha256)."


@dataclass(frozen=True)
class BackupSummary:
    path: Path
    rows: dict[str, int]
    blobs: int
    blob_bytes: int
    seconds: float


class _IterReader(io.RawIOBase):
    """A file object over the store's chunk iterator, hashing as tarfile reads it."""

    def __init__(self, chunks: Iterator[bytes]) -> None:
        self._chunks = chunks
        self._buf = b""
        self.hash = hashlib.sha256()
        self.size = 0

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        while not self._buf:
            try:
                self._buf = next(self._chunks)
            except StopIteration:
                return 0
        n = min(len(b), len(self._buf))
        b[:n] = self._buf[:n]
        self.hash.update(self._buf[:n])
        self.size += n
        self._buf = self._buf[n:]
        return n


def _tables() -> list[Any]:
    """The catalog's tables; not ``upload_intents`` (``info={"catalog": False}``: uploads in flight, not content)."""
    from registry.models import Base

    return [t for t in Base.metadata.sorted_tables if t.info.get("catalog", True)]


def _jsonable(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.astimezone(timezone.utc).isoformat()
    return value


def _snapshot(db: Database) -> dict[str, Any]:
    """Every catalog row, read in one transaction (see module docstring)."""
    from sqlalchemy import text

    tables: dict[str, list[dict[str, Any]]] = {}
    with db.engine.connect() as conn:
        if db.dialect == "postgresql":
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        with conn.begin():
            revision = conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
            for table in _tables():
                pk = list(table.primary_key.columns)
                rows = conn.execute(table.select().order_by(*pk)).mappings().all()
                tables[table.name] = [{k: _jsonable(v) for k, v in row.items()} for row in rows]
    return {"format": FORMAT, "revision": revision, "dialect": db.dialect, "tables": tables}


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = int(time.time())
    info.mode = 0o444
    tar.addfile(info, io.BytesIO(data))


def backup(*, db: Database, store: BlobStore, out: Path) -> BackupSummary:
    """Write a consistent archive of the catalog and its blobs to ``out`` (atomically)."""
    t0 = time.monotonic()
    out = Path(out)
    if out.exists():
        raise ConflictError(f"{out} exists", field="OUT", fix="Pick a new file name; a backup never overwrites one.")
    partial = out.with_name(out.name + ".partial")
    out.parent.mkdir(parents=True, exist_ok=True)
    blobs: dict[str, int] = {}
    try:
        with store.commit_guard(), open(partial, "wb") as raw:
            snapshot = _snapshot(db)
            catalog = json.dumps(snapshot, sort_keys=True).encode()
            with tarfile.open(fileobj=raw, mode="w", format=tarfile.PAX_FORMAT) as tar:
                _add_bytes(tar, CATALOG, catalog)
                wanted = {(r["sha256"], int(r["size_bytes"])) for r in snapshot["tables"].get("experts", [])}
                for sha, size in sorted(wanted):
                    info = tarfile.TarInfo(BLOBS + sha)
                    info.size = size
                    info.mode = 0o444
                    info.mtime = int(time.time())
                    reader = _IterReader(store.read(sha, 0, size))
                    tar.addfile(info, io.BufferedReader(reader, 1 << 20))
                    if reader.size != size or reader.hash.hexdigest() != sha:
                        raise BackupError(
                            f"blob {sha} does not hash to its name (read {reader.size} of {size} bytes)",
                            field=sha,
                            fix="Run `coral fsck --repair` on the registry, then back up again.",
                        )
                    blobs[sha] = size
                manifest = {
                    "format": FORMAT,
                    "created_at": datetime.now(timezone.utc).isoformat(),
                    "revision": snapshot["revision"],
                    "dialect": snapshot["dialect"],
                    "rows": {name: len(rows) for name, rows in snapshot["tables"].items()},
                    "catalog_sha256": hashlib.sha256(catalog).hexdigest(),
                    "blobs": blobs,
                }
                _add_bytes(tar, MANIFEST, json.dumps(manifest, indent=2, sort_keys=True).encode())
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(partial, out)
        fsync_dir(out.parent)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return BackupSummary(out, manifest["rows"], len(blobs), sum(blobs.values()), time.monotonic() - t0)


def _read_member(tar: tarfile.TarFile, name: str) -> bytes:
    try:
        fh = tar.extractfile(name)
    except KeyError:
        fh = None
    if fh is None:
        raise BackupError(f"the archive has no {name}", field=name)
    return fh.read()


def _hash_member(fh: IO[bytes]) -> tuple[str, int]:
    h = hashlib.sha256()
    n = 0
    while chunk := fh.read(1 << 20):
        h.update(chunk)
        n += len(chunk)
    return h.hexdigest(), n


def verify_archive(archive: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Check the manifest, the catalog and every blob; returns (manifest, catalog). Writes nothing."""
    try:
        tar = tarfile.open(archive, mode="r:")  # noqa: SIM115 - closed by the `with tar` below
    except (OSError, tarfile.TarError) as exc:
        raise BackupError(f"{archive} is not a readable tar archive: {exc}", field="ARCHIVE") from None
    with tar:
        try:
            manifest = json.loads(_read_member(tar, MANIFEST))
            raw_catalog = _read_member(tar, CATALOG)
        except (tarfile.TarError, ValueError) as exc:
            raise BackupError(f"{archive}: unreadable manifest or catalog: {exc}", field="ARCHIVE") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise BackupError(f"{archive} is not a {FORMAT} archive", field="manifest.json")
        if hashlib.sha256(raw_catalog).hexdigest() != manifest.get("catalog_sha256"):
            raise BackupError("catalog.json does not match the manifest's sha256", field=CATALOG)
        catalog = json.loads(raw_catalog)
        expected: dict[str, int] = dict(manifest.get("blobs") or {})
        seen: set[str] = set()
        for member in tar:
            if not member.name.startswith(BLOBS):
                continue
            sha = member.name[len(BLOBS) :]
            if sha not in expected or not member.isfile():
                raise BackupError(
                    f"the archive holds {member.name!r}, which the manifest does not list", field=member.name
                )
            fh = tar.extractfile(member)
            assert fh is not None
            digest, size = _hash_member(fh)
            if digest != sha or size != expected[sha]:
                raise BackupError(
                    f"blob {sha} in the archive is damaged ({size} bytes hashing to {digest[:16]}…)", field=member.name
                )
            seen.add(sha)
        missing = set(expected) - seen
        if missing:
            raise BackupError(
                f"{len(missing)} blob(s) listed in the manifest are not in the archive", field=sorted(missing)[0]
            )
        for row in catalog["tables"].get("experts", []):
            if row["sha256"] not in expected:
                raise BackupError(
                    f"expert {row['id']} points to blob {row['sha256']} that the archive lacks", field="experts"
                )
    return manifest, catalog


def _parse_row(table: Any, row: dict[str, Any]) -> dict[str, Any]:
    from registry.models import UTCDateTime

    out: dict[str, Any] = {}
    for col in table.columns:
        if col.name not in row:
            continue
        value = row[col.name]
        if isinstance(col.type, UTCDateTime) and isinstance(value, str):
            value = datetime.fromisoformat(value)
        out[col.name] = value
    return out


def _catalog_rows(db: Database) -> int:
    from sqlalchemy import func, inspect, select

    if "experts" not in inspect(db.engine).get_table_names():
        return 0
    from registry.models import ApiToken, Backbone, Expert

    with db.read() as session:
        return sum(int(session.scalar(select(func.count()).select_from(m)) or 0) for m in (Expert, Backbone, ApiToken))


def _channel_history_rows(db: Database) -> int:
    from sqlalchemy import func, select

    from registry.models import ChannelEvent

    with db.read() as session:
        return int(session.scalar(select(func.count()).select_from(ChannelEvent)) or 0)


def restore(*, archive: Path, data_dir: Path, database_url: str | None, force: bool) -> dict[str, Any]:
    """Verify ``archive`` whole, then store its blobs, then insert its rows (one transaction)."""
    from registry import migrate
    from registry.db import Database
    from registry.settings import Settings
    from registry.store import open_store

    manifest, catalog = verify_archive(archive)
    data_dir = Path(data_dir).expanduser().absolute()
    if data_dir.exists() and any(data_dir.iterdir()) and not force:
        raise ConflictError(
            f"{data_dir} is not empty",
            field="--data-dir",
            fix="Restore into a new folder, or pass --force to replace it.",
        )
    overrides: dict[str, Any] = {"data_dir": data_dir}
    if database_url:
        overrides["database_url"] = database_url
    settings = Settings(**overrides)
    migrate.upgrade(settings.database_url)
    db = Database(settings)
    try:
        _check_restore_target(db, settings.database_url, catalog, force=force)
        _restore_blobs(archive, open_store(settings))
        _restore_rows(db, catalog)
    finally:
        db.dispose()
    return manifest


def _check_restore_target(db: Database, database_url: str, catalog: dict[str, Any], *, force: bool) -> None:
    """Refuse, before anything is written, a database the archive may not replace or a schema it does not match."""
    from registry import migrate

    where = database_url.split("@")[-1]
    if _catalog_rows(db) and not force:
        raise ConflictError(
            f"the database {where} already holds a catalog",
            field="--database-url",
            fix="Restore into an empty database, or pass --force to replace it.",
        )
    if force and _channel_history_rows(db):
        # The database refuses to delete it (migration 0007): say so before anything is written.
        raise ConflictError(
            f"the database {where} holds a history of channel moves, which is append-only: --force cannot replace it",
            field="--force",
            fix="Restore into a new data dir or an empty database (the archive carries its own channel history).",
        )
    head = migrate.head_revision()
    if catalog.get("revision") != head:
        raise BackupError(
            f"the archive is at schema revision {catalog.get('revision')}, this registry at {head}",
            field="revision",
            fix="Restore with the CORAL version that wrote the archive, then upgrade it (`coral db upgrade`).",
        )


def _restore_blobs(archive: Path, store: BlobStore) -> None:
    """Every blob of the archive into ``store``, each checked again against its name as it is written."""
    with tarfile.open(archive, mode="r:") as tar:
        for member in tar:
            if not member.name.startswith(BLOBS):
                continue
            sha = member.name[len(BLOBS) :]
            fh = tar.extractfile(member)
            assert fh is not None
            writer = store.new_upload()
            try:
                while chunk := fh.read(1 << 20):
                    writer.write(chunk)
                if writer.finish() != sha:  # the archive changed since it was verified
                    raise BackupError(f"blob {sha} changed while being restored", field=member.name)
            except BaseException:
                writer.abort()
                raise
            store.commit(writer)


def _restore_rows(db: Database, catalog: dict[str, Any]) -> None:
    """Replace every table's rows with the archive's, in one transaction."""
    from sqlalchemy import delete, insert

    tables = _tables()
    with db.write() as session:
        for table in reversed(tables):
            session.execute(delete(table))
        for table in tables:
            rows = [_parse_row(table, r) for r in catalog["tables"].get(table.name, [])]
            if rows:
                session.execute(insert(table), rows)
        if db.dialect == "postgresql":
            _reset_sequences(session, tables)


def _reset_sequences(session: Any, tables: list[Any]) -> None:
    """PostgreSQL: move each serial key's sequence past the restored ids, so the next insert does not collide."""
    from sqlalchemy import text

    for table in tables:
        for col in table.primary_key.columns:
            if col.autoincrement is True or (col.autoincrement == "auto" and col.type.python_type is int):
                session.execute(
                    text(
                        f"SELECT setval(pg_get_serial_sequence('{table.name}', '{col.name}'), "
                        f"COALESCE((SELECT MAX({col.name}) FROM {table.name}), 0) + 1, false)"
                    )
                )


# =========================================================================== CLI
@click.command(
    "backup",
    cls=Command,
    help="Write a consistent archive of the catalog and its blobs to OUT (a new .tar file).",
    short_help="Write a consistent archive of the catalog and its blobs.",
    epilog=examples(
        "coral backup /backups/coral-2024-06-01.tar --data-dir /srv/coral",
        "coral backup coral.tar --database-url postgresql+psycopg://coral@db/coral",
    ),
)
@local_options
@click.argument("out", type=click.Path(path_type=Path))
def backup_command(data_dir: Path | None, database_url: str | None, out: Path) -> int:
    from registry.store import open_store

    settings, db = open_db(data_dir, database_url)
    try:
        summary = backup(db=db, store=open_store(settings), out=out)
    finally:
        db.dispose()
    rows = ", ".join(f"{n} {t}" for t, n in summary.rows.items())
    print(
        f"backup: {summary.path}: {rows}; {summary.blobs} blob(s), {summary.blob_bytes} bytes in {summary.seconds:.1f}s"
    )
    return 0


@click.command(
    "restore",
    cls=Command,
    help="Verify the archive ARCHIVE, then restore it into a new data dir.",
    short_help="Verify an archive, then restore it into a new data dir.",
    epilog=examples(
        "coral restore /backups/coral-2024-06-01.tar --data-dir /srv/coral-new",
        "coral restore coral.tar --data-dir /srv/coral --force",
    ),
)
@local_options
@click.argument("archive", type=click.Path(path_type=Path))
@click.option("--force", is_flag=True, help="replace a non-empty data dir or database")
def restore_command(data_dir: Path | None, database_url: str | None, archive: Path, force: bool) -> int:
    from registry.settings import Settings

    target = data_dir or Settings().data_dir
    manifest = restore(archive=archive, data_dir=target, database_url=database_url, force=force)
    rows = ", ".join(f"{n} {t}" for t, n in manifest["rows"].items())
    print(f"restore: {archive} -> {target}: verified and restored {rows}; {len(manifest['blobs'])} blob(s)")
    return 0
