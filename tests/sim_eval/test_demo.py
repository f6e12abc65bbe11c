"""`coral demo --quick`: the whole loop as a user runs it, through the `coral` CLI's plugin hook."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests.support.server import REPO, LiveRegistry, base_env


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "registry.cli", "demo", "--quick", "--data-dir", str(tmp_path)],
        capture_output=True, text=True, cwd=REPO, env=base_env(), timeout=540,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "CORAL" in res.stdout and "Storage" in res.stdout

    summary = json.loads((tmp_path / "demo-results.json").read_text())
    tasks = summary["tasks"]
    assert len(tasks) == 3 and [r["task"] for r in summary["rows"]] == tasks
    for row in summary["rows"]:
        for key in ("base", "joint", "sequential_final", "sequential_own_stage", "coral"):
            assert 0.0 <= row[key] <= 1.0
        assert row["status"] == "posted"
    storage = summary["storage_bytes"]
    assert storage["coral"] == storage["base"] + storage["coral_experts_only"]
    assert storage["coral_experts_only"] < storage["sequential_all_stages"]

    job = json.loads((tmp_path / "eval-job.json").read_text())
    assert set(job["base"]) == set(tasks)

    # The registry the demo left behind holds the experts and their posted evaluations.
    with LiveRegistry(tmp_path / "registry") as reg:
        experts = httpx.get(f"{reg.api}/experts", params={"backbone_hash": summary["backbone_hash"]}, timeout=30).json()["data"]
        assert sorted(e["name"] for e in experts) == sorted(tasks)
        by_task = {r["task"]: r for r in summary["rows"]}
        for e in experts:
            (ev,) = httpx.get(f"{reg.api}/experts/{e['id']}/evaluations", timeout=30).json()["data"]
            assert ev["episodes"] == summary["episodes"]
            assert ev["success_rate"] == pytest.approx(by_task[e["name"]]["coral"])
            assert ev["details"]["base_success_rate"] == pytest.approx(by_task[e["name"]]["base"])
