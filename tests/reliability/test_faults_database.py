"""Database faults: PostgreSQL restarted mid-request, SQLite locked, read-only (EROFS) or with its WAL on a
full disk (ENOSPC), both through libfiu in the server process, the lock from a second connection.

Requests fail with 503 ``database_unavailable`` and ``Retry-After`` (507 for the full disk), uploads in
flight leave no orphan blob or row (their undo waits for the database), every acknowledged write is
there afterwards, and the same server process serves again as soon as the database is back.
Run alone: ``pytest -m faults``.
"""

from __future__ import annotations

import json

import pytest

from tests.reliability.fault_scenarios import FAULTS, Stack, run_rounds

pytestmark = pytest.mark.faults


@pytest.mark.parametrize(
    ("fault", "answers"),
    [
        ("db_locked", {"503 database_unavailable"}),
        ("db_readonly", {"503 database_unavailable"}),
        # SQLite reports most failed WAL writes as SQLITE_FULL (507), some (a failed rollback) as an I/O error (503).
        ("db_full", {"507 insufficient_storage", "503 database_unavailable"}),
    ],
)
def test_sqlite_fault_rounds(sqlite_faults: Stack, fault: str, answers: set[str]) -> None:
    pid = sqlite_faults.live.proc.pid if sqlite_faults.live.proc else None
    tally = run_rounds(sqlite_faults, FAULTS[fault], 2)
    assert tally.clean and not tally.notes, json.dumps(tally.to_dict(), indent=1)
    assert sum(tally.statuses[a] for a in answers) >= 1, tally.statuses  # the fault did happen
    assert sqlite_faults.live.proc is not None and sqlite_faults.live.proc.pid == pid  # no restart needed


def test_postgresql_restart_rounds(pg_s3_faults: Stack) -> None:
    pid = pg_s3_faults.live.proc.pid if pg_s3_faults.live.proc else None
    tally = run_rounds(pg_s3_faults, FAULTS["db_restart"], 2)
    assert tally.clean and not tally.notes, json.dumps(tally.to_dict(), indent=1)
    assert tally.statuses["503 database_unavailable"] >= 1, tally.statuses
    assert pg_s3_faults.live.proc is not None and pg_s3_faults.live.proc.pid == pid
    assert all(r < 30 for r in tally.recover_s), tally.recover_s
