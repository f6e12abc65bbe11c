"""`coral demo --quick`: the whole loop on both families as a user runs it, through the `coral` CLI's plugin hook."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from sim_eval.comparison import APPROACHES, episode_seeds
from sim_eval.stats import wilson
from tests.support.server import REPO, LiveRegistry, base_env


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path: Path) -> None:
    results = tmp_path / "tables.json"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "registry.cli",
            "demo",
            "--quick",
            "--data-dir",
            str(tmp_path),
            "--results",
            str(results),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=base_env(),
        timeout=540,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    for family in ("coral-tabletop", "coral-doors"):
        assert f"{family} 1.0: success over 8 episodes per task" in res.stdout
    assert "CORAL experts" in res.stdout and ("[held]" in res.stdout or "[NOT held]" in res.stdout)

    summary = json.loads(results.read_text())
    assert summary == json.loads((tmp_path / "demo-results.json").read_text())
    assert summary["cpu"] and summary["wall_s"] > 0
    for family, table in summary["families"].items():
        tasks = table["tasks"]
        assert len(tasks) == 2 and table["seeds"] == [0, 1] and table["episodes_per_task"] == 8
        for approach in APPROACHES:
            row = table["approaches"][approach]
            for t in tasks:
                cell = row["tasks"][t]
                assert cell["episodes"] == 8 and cell["ci95"] == pytest.approx(wilson(cell["successes"], 8))
            assert row["mean"]["episodes"] == 16
            assert row["mean"]["successes"] == sum(row["tasks"][t]["successes"] for t in tasks)
            assert set(row["seed_means"]) == {"0", "1"}
        storage = {a: table["approaches"][a]["storage_bytes"] for a in APPROACHES}
        assert storage["independent"] == 2 * storage["joint"]
        assert storage["base"] < storage["coral"] < storage["base"] + storage["independent"]
        assert {c["claim"] for c in table["claims"]} >= {
            "experts >= base on their own task",
            "experts >= joint fine-tuning (mean)",
            "sequential fine-tuning forgets the earlier tasks, experts do not",
            "an expert is a small fraction of a full checkpoint",
        }
        for runs in table["training"].values():
            assert set(runs) == {"0", "1"}
        # The evaluation job wrote the first seed's episodes: the base and the posted experts.
        job = json.loads((tmp_path / f"eval-job-{family}.json").read_text())
        assert job["config"]["seeds"] == episode_seeds(0, 4)
        assert set(job["base"]) == set(tasks)

    # The registry the demo left behind holds the first seed's experts and their posted evaluations.
    with LiveRegistry(tmp_path / "registry") as reg:
        experts = httpx.get(
            f"{reg.api}/experts", params={"backbone_hash": summary["backbone_hash"]}, timeout=30
        ).json()["data"]
        all_tasks = [t for table in summary["families"].values() for t in table["tasks"]]
        assert sorted(e["name"] for e in experts) == sorted(all_tasks)
        for e in experts:
            (ev,) = httpx.get(f"{reg.api}/experts/{e['id']}/evaluations", timeout=30).json()["data"]
            assert ev["episodes"] == 4 and ev["seeds"] == episode_seeds(0, 4)
            family = ev["suite"]
            job = json.loads((tmp_path / f"eval-job-{family}.json").read_text())
            assert ev["successes"] == next(x["result"]["successes"] for x in job["experts"] if x["task"] == e["name"])
            assert ev["details"]["base_successes"] == job["base"][e["name"]]["successes"]
