"""``benchmarks/lookup_scale.py`` runs end to end at a toy size: catalog seeded through crud, real server,
checked answers.

Figures are not asserted (the machine is shared); what is: every phase ran, every
answer was a 200 and the sampled bodies matched the catalog (the script exits 1
otherwise), and the result JSON has the fields docs/scale.md quotes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.server import REPO, base_env


@pytest.mark.slow  # ~20 s: a server start, 9 one-second phases and a stop
def test_quick_mode_runs_and_checks_its_answers(tmp_path: Path) -> None:
    out = tmp_path / "lookup_scale.json"
    cmd = [
        sys.executable,
        str(REPO / "benchmarks" / "lookup_scale.py"),
        "--quick",
        "--experts",
        "300",
        "--seconds",
        "1",
        "--clients",
        "8",
        "--workers",
        "1",
        "--client-procs",
        "1",
        "--backends",
        "sqlite",
        "--cache-dir",
        str(tmp_path / "cache"),
        "--work-dir",
        str(tmp_path / "work"),
        "--out",
        str(out),
    ]
    res = subprocess.run(cmd, env=base_env(), cwd=REPO, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["catalog"]["experts"] == 300 and doc["catalog"]["yanked"] > 0 and doc["catalog"]["evaluations"] > 0
    (sqlite,) = doc["results"]
    assert sqlite["backend"] == "sqlite" and sqlite["server_alive_after"]
    for kind in ("healthz", "exact", "filtered", "cursor"):
        assert set(sqlite["phases"][kind]) == {"closed", "paced_50"}
        for phase in sqlite["phases"][kind].values():
            assert phase["requests"] > 0 and phase["errors"] == 0, (kind, phase)
            assert phase["p99_ms"] >= phase["p50_ms"] > 0
            assert 0 <= phase["cpu"]["client_share"] <= 1
            if kind != "healthz":
                assert phase["checked_bodies"] > 0 and "p99_under_50ms" in phase and "vs_healthz" in phase
    assert sqlite["phases"]["filtered"]["closed"]["by_label"]  # one entry per sort
