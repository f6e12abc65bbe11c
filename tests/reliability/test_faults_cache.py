"""The robot's cache on a disk that fills up: mid-download, and before a pull starts.

The download fails with InsufficientDiskSpaceError (``coral-pull`` exit 5, ``[insufficient_disk_space]``),
the partial file is kept (a prefix of the right bytes) and never served, the index and the files agree
(``verify`` clean, no reservation left), and with space back the next pull resumes from the kept bytes.
Run alone: ``pytest -m faults``.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import uuid

import pytest

from tests.reliability.fault_scenarios import FAULTS, Stack, Tally, _big_expert, run_rounds
from tests.support.server import REPO, base_env

pytestmark = pytest.mark.faults


def test_cache_disk_full_rounds(sqlite_faults: Stack) -> None:
    tally = run_rounds(sqlite_faults, FAULTS["cache_disk_full"], 2)
    assert tally.clean and not tally.notes, json.dumps(tally.to_dict(), indent=1)
    assert tally.statuses["insufficient_disk_space"] >= 1 and tally.statuses["resumed"] >= 1, tally.statuses


def test_coral_pull_exits_5_on_a_full_cache_disk(sqlite_faults: Stack) -> None:
    st = sqlite_faults
    assert st.cache_fs is not None
    expert_id = _big_expert(st, Tally("coral-pull", st.backend), random.Random(5))
    cache = st.cache_fs.path / f"cli-{uuid.uuid4().hex[:6]}"
    env = base_env(CORAL_CACHE_DIR=str(cache), CORAL_RETRIES="1")
    st.cache_fs.fill()
    try:
        res = subprocess.run(
            [sys.executable, "-m", "manager.cli", "expert", str(expert_id), "--registry", st.live.url, "-q"],
            env=env,
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=120,
        )
    finally:
        st.cache_fs.release()
    assert res.returncode == 5, (res.returncode, res.stderr)
    assert res.stderr.startswith("coral-pull: [insufficient_disk_space]"), res.stderr
    assert "How to fix" in res.stderr
