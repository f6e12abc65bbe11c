"""Evaluation jobs against a real registry server: posted numbers, idempotent retries, outbox and flush."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest
import torch

from manager.errors import BackboneMismatchError, ConfigError
from sim_eval.cli import main as coral_eval
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.episodes import ModelSpec, RolloutPool
from sim_eval.jobs import EvalConfig, evaluate_checkpoint, run_job
from sim_eval.outbox import Outbox
from sim_eval.results import job_id
from sim_eval.suites import get_suite
from tests.sim_eval.conftest import Trained, train_tiny_library
from tests.support.server import LiveRegistry

torch.set_num_threads(1)
TASKS = ["push-red-left", "push-blue-right"]


def mujoco_version() -> str:
    import mujoco

    return str(mujoco.__version__)


EPISODES = 4


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    return train_tiny_library(tmp_path_factory.mktemp("sim-trained"), TASKS, base_steps=150, expert_steps=60)


def _setup_registry(reg: LiveRegistry, trained: Trained) -> tuple[str, dict[str, int]]:
    """Register the backbone and push the experts; returns a write token and expert ids by task."""
    from manager.client import RegistryClient

    token = reg.token("write")
    r = httpx.post(
        f"{reg.api}/backbones",
        json={"hash": trained.backbone, "name": "sim-test-base"},
        headers=reg.headers(token),
        timeout=30,
    )
    assert r.status_code in (200, 201, 409), r.text
    client = RegistryClient(reg.url, token=token)
    ids = {}
    for task, path in trained.experts.items():
        rec = client.push_expert(
            path, task_instruction=trained.instructions[task], backbone_hash=trained.backbone, alpha=32.0, name=task
        )
        ids[task] = int(rec["id"] if isinstance(rec, dict) else rec.id)
    return token, ids


def _evaluations(reg: LiveRegistry, expert_id: int) -> list[dict[str, object]]:
    r = httpx.get(f"{reg.api}/experts/{expert_id}/evaluations", timeout=30)
    assert r.status_code == 200, r.text
    return list(r.json()["data"])


@pytest.fixture(scope="module")
def registry(tmp_path_factory: pytest.TempPathFactory, trained: Trained) -> tuple[LiveRegistry, str, dict[str, int]]:
    # Its own server: the catalog must hold exactly our experts for --all, and another test stops it.
    with LiveRegistry(tmp_path_factory.mktemp("sim-registry")) as reg:
        token, ids = _setup_registry(reg, trained)
        yield reg, token, ids


def _config(reg: LiveRegistry, token: str, trained: Trained, tmp_path: Path, **kw: object) -> EvalConfig:
    base = {
        "suite": "coral-tabletop",
        "backbone": trained.backbone,
        "base_model": trained.base,
        "episodes": EPISODES,
        "workers": 2,
        "registry": reg.url,
        "token": token,
        "results": tmp_path / "job.json",
        "outbox": tmp_path / "outbox.jsonl",
        "cache_dir": tmp_path / "cache",
        "post_backoff": 0.05,
    }
    base.update(kw)
    return EvalConfig(**base)  # type: ignore[arg-type]


def test_job_posts_exactly_the_episodes_it_ran(
    registry: tuple[LiveRegistry, str, dict[str, int]], trained: Trained, tmp_path: Path
) -> None:
    reg, token, ids = registry
    report = run_job(_config(reg, token, trained, tmp_path, all_experts=True))
    assert report.ok and sorted(e.task for e in report.experts) == sorted(TASKS)
    seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + EPISODES))
    successes = 0
    for task in TASKS:
        # Re-run the same episodes here, in this process, through the same merge path: the registry must hold these.
        local = evaluate_checkpoint(
            trained.base,
            tasks=[task],
            episodes=EPISODES,
            workers=0,
            expert=trained.experts[task],
            backbone_hash=trained.backbone,
        )[task]
        base_local = evaluate_checkpoint(trained.base, tasks=[task], episodes=EPISODES, workers=0)[task]
        (posted,) = _evaluations(reg, ids[task])
        assert posted["suite"] == "coral-tabletop" and posted["task"] == task
        assert posted["episodes"] == EPISODES and posted["seeds"] == seeds
        assert posted["successes"] == local.successes
        successes += local.successes
        assert posted["success_rate"] == pytest.approx(local.successes / EPISODES)
        details = posted["details"]
        assert isinstance(details, dict)
        assert details["outcomes"] == [int(o) for o in local.outcomes]
        assert details["episode_steps"] == local.steps
        assert details["base_successes"] == base_local.successes
        assert details["mujoco_version"] == mujoco_version()
        assert details["suite_version"] == posted["suite_version"] == get_suite("coral-tabletop").version
        assert posted["simulator_version"] == f"mujoco {mujoco_version()}"
        expert_sha = httpx.get(f"{reg.api}/experts/{ids[task]}", timeout=30).json()["sha256"]
        assert posted["job_id"] == job_id(expert_sha, "coral-tabletop", posted["suite_version"], seeds)  # type: ignore[arg-type]
    assert successes > 0, "no episode succeeded: the comparison above would not tell outcomes apart"
    saved = json.loads((tmp_path / "job.json").read_text())
    assert set(saved["base"]) == set(TASKS) and len(saved["experts"]) == len(TASKS)


def test_retried_job_does_not_duplicate(
    registry: tuple[LiveRegistry, str, dict[str, int]], trained: Trained, tmp_path: Path
) -> None:
    reg, token, ids = registry
    task = TASKS[0]
    before = _evaluations(reg, ids[task])
    for _ in range(2):
        report = run_job(_config(reg, token, trained, tmp_path, experts=[ids[task]], workers=1))
        assert report.ok and report.experts[0].status == "posted"
    after = _evaluations(reg, ids[task])
    assert len(after) == max(1, len(before))
    # The CLI runs the same job: still one record.
    rc = coral_eval(
        [
            "run",
            "--suite",
            "coral-tabletop",
            "--backbone",
            trained.backbone,
            "--expert",
            str(ids[task]),
            "--episodes",
            str(EPISODES),
            "--workers",
            "0",
            "--registry",
            reg.url,
            "--token",
            token,
            "--base-model",
            str(trained.base),
            "--outbox",
            str(tmp_path / "o.jsonl"),
            "--cache-dir",
            str(tmp_path / "c"),
        ]
    )
    assert rc == 0
    assert len(_evaluations(reg, ids[task])) == len(after)


def test_outbox_when_the_registry_is_down_then_flush(trained: Trained, tmp_path: Path) -> None:
    with LiveRegistry(tmp_path / "reg") as reg:
        token, ids = _setup_registry(reg, trained)
        task = TASKS[1]

        def log(msg: str) -> None:
            # The registry goes away after the expert was fetched and merged, while episodes run.
            if msg.startswith(f"expert {ids[task]}: rolling out"):
                reg.stop()

        report = run_job(_config(reg, token, trained, tmp_path, experts=[ids[task]], post_attempts=2, log=log))
        (outcome,) = report.experts
        assert outcome.status == "queued" and report.ok
        (entry,) = Outbox(tmp_path / "outbox.jsonl").entries()
        assert entry["expert_id"] == ids[task]
        payload = entry["payload"]
        assert payload["episodes"] == EPISODES and len(payload["seeds"]) == EPISODES  # only complete results wait
        assert payload["successes"] == outcome.result.successes  # type: ignore[union-attr]

        # Still down: flush keeps the entry and says so.
        assert coral_eval(["flush", "--outbox", str(tmp_path / "outbox.jsonl"), "--token", token]) == 1
        assert len(Outbox(tmp_path / "outbox.jsonl").entries()) == 1

        reg.start()
        assert _evaluations(reg, ids[task]) == []
        assert coral_eval(["flush", "--outbox", str(tmp_path / "outbox.jsonl"), "--token", token]) == 0
        (posted,) = _evaluations(reg, ids[task])
        assert posted["job_id"] == payload["job_id"] and posted["successes"] == payload["successes"]
        assert not (tmp_path / "outbox.jsonl").exists()
        # A second flush has nothing to do; a re-queued copy would still record once.
        Outbox(tmp_path / "outbox.jsonl").add(registry=reg.url, expert_id=ids[task], payload=payload, error="test")
        assert coral_eval(["flush", "--outbox", str(tmp_path / "outbox.jsonl"), "--token", token]) == 0
        assert len(_evaluations(reg, ids[task])) == 1


def test_bad_job_configs_are_clear_errors(trained: Trained, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--expert ID"):
        EvalConfig(base_model=trained.base).validate()
    with pytest.raises(ConfigError, match="demonstrations are recorded from"):
        EvalConfig(base_model=trained.base, all_experts=True, seed=3).validate()
    with pytest.raises(BackboneMismatchError, match="hashes to"):
        run_job(EvalConfig(base_model=trained.base, backbone="0" * 64, all_experts=True, registry="http://127.0.0.1:9"))


def test_failed_worker_means_no_result(tmp_path: Path) -> None:
    """A batch that cannot run raises: the pool never hands back a partial result to post."""
    with RolloutPool(1) as pool, pytest.raises(ConfigError, match="no policy checkpoint"):
        pool.evaluate(
            get_suite("coral-tabletop"), TASKS, [EVAL_SEED_BASE], ModelSpec(str(tmp_path / "missing.safetensors"))
        )
