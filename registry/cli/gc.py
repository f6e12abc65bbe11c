"""``coral gc``: orphan blobs, stale upload temp files and stale upload intents removed (:mod:`registry.gc`)."""

from __future__ import annotations

from pathlib import Path

import click

from manager.cli_support import Command, examples
from registry.cli_common import local_options, open_db


@click.command(
    "gc",
    cls=Command,
    help="Delete orphan blobs and stale upload temp files.",
    epilog=examples(
        "coral gc --dry-run --data-dir /srv/coral",
        "coral gc --grace-seconds 600",
    ),
)
@local_options
@click.option("--dry-run", is_flag=True, help="only list what would be removed")
@click.option("--grace-seconds", type=float, help="keep files younger than this (CORAL_GC_GRACE_SECONDS, default 3600)")
def gc_command(data_dir: Path | None, database_url: str | None, dry_run: bool, grace_seconds: float | None) -> int:
    from registry.gc import collect_garbage
    from registry.store import open_store

    settings, db = open_db(data_dir, database_url)
    try:
        grace = settings.gc_grace_seconds if grace_seconds is None else grace_seconds
        report = collect_garbage(db=db, store=open_store(settings), grace_seconds=grace, dry_run=dry_run)
    finally:
        db.dispose()
    verb = "would remove" if dry_run else "removed"
    for sha in report.orphan_blobs:
        print(f"{verb} orphan blob {sha}")
    for name in report.temp_files:
        print(f"{verb} stale upload {name}")
    for intent in report.stale_intents:
        print(f"{verb} stale upload intent {intent}")
    print(
        f"gc: {verb} {len(report.orphan_blobs)} orphan blobs ({report.orphan_bytes} bytes) and "
        f"{len(report.temp_files)} stale temp files; kept {report.kept_young} blobs younger than {grace:g}s "
        f"and {report.kept_in_flight} uploads in flight; {verb} {len(report.stale_intents)} stale upload intents, "
        f"kept {report.kept_intent} blobs named by the {report.live_intents} live ones"
    )
    return 0
