"""LIBERO smoke test: one LIBERO-Spatial task, its official initial state, a few dozen state-only steps
through the policy-server protocol against our own server, the result posted to a real registry.

LIBERO runs in ``.venv-libero`` (mujoco 3.x, robosuite 1.4; ours is mujoco 4), built by
``bash scripts/setup_libero.sh``; without it this module is skipped, saying so.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from sim_eval.libero import MAX_STEPS, available

OK, WHY = available()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(not OK, reason=f"LIBERO is not installed here: {WHY}")]
torch.set_num_threads(1)
STEPS = 30


@pytest.fixture(scope="module")
def spatial() -> Iterator[object]:
    from sim_eval.suites import get_suite

    suite = get_suite("libero_spatial")  # through the suite registry, as coral-eval resolves it
    yield suite
    suite.close()  # type: ignore[attr-defined]


def test_spatial_tasks_and_official_initial_state(spatial: object) -> None:
    from sim_eval.libero import LiberoSuite

    assert isinstance(spatial, LiberoSuite)
    tasks = spatial.tasks()
    assert len(tasks) == 10 and all(t.max_steps == MAX_STEPS["libero_spatial"] for t in tasks)
    assert tasks[0].instruction == "pick up the black bowl between the plate and the ramekin and place it on the plate"
    env = spatial.make_env(tasks[0].name, 3)
    try:
        a = env.reset()
        assert env.init_index == 3 and set(a) >= {"state", "object_state"} and a["state"].shape == (8,)
        assert np.all(np.isfinite(a["state"])) and not env.success
        b = env.reset()  # the same official state again: the same observation
        np.testing.assert_allclose(a["object_state"], b["object_state"], atol=1e-6)
    finally:
        env.close()


def test_a_spatial_task_through_our_policy_server_posts_to_the_registry(spatial: object, tmp_path: Path) -> None:
    from manager.cache import ExpertCache
    from manager.client import RegistryClient
    from manager.resolver import RegistryResolver
    from sim_eval.compat import backbone_hash
    from sim_eval.libero import LiberoSuite
    from sim_eval.lora import write_lora_expert
    from sim_eval.policy import build_policy
    from sim_eval.policy_server import CoralPolicy, PolicyServer, ServerEvalConfig, run_server_job
    from tests.support.server import LiveRegistry

    assert isinstance(spatial, LiberoSuite)
    task = spatial.tasks()[0]
    # a tiny VLA-shaped policy for LIBERO's 8-number state and 7-number actions, and one expert for the task
    model = build_policy(
        [t.instruction for t in spatial.tasks()],
        obs_tokens=2,
        obs_token_dim=4,
        action_dim=7,
        chunk=4,
        d_model=32,
        n_heads=2,
        encoder_layers=1,
        head_layers=1,
    )
    h = backbone_hash(model)
    rng = np.random.default_rng(0)
    modules = dict(model.named_modules())
    tensors = {}
    for path in model.lora_target_paths():
        w = modules[path].weight
        tensors[f"{path}.lora_A"] = rng.normal(0, 0.02, (16, w.shape[1])).astype(np.float32)
        tensors[f"{path}.lora_B"] = rng.normal(0, 0.02, (w.shape[0], 16)).astype(np.float32)
    expert_file = write_lora_expert(
        tmp_path / "e.safetensors",
        tensors,
        task_instruction=task.instruction,
        backbone_hash=h,
        rank=16,
        alpha=32,
        targets=model.lora_target_paths(),
        name="libero-spatial-0",
    )
    with LiveRegistry(tmp_path / "registry") as reg:
        token = reg.token("write")
        r = httpx.post(
            f"{reg.api}/backbones", json={"hash": h, "name": "libero-smoke"}, headers=reg.headers(token), timeout=30
        )
        assert r.status_code in (200, 201, 409), r.text
        client = RegistryClient(reg.url, token=token)
        rec = client.push_expert(
            expert_file, task_instruction=task.instruction, backbone_hash=h, alpha=32.0, name="libero-spatial-0"
        )
        expert_id = int(rec["id"])
        resolver = RegistryResolver(
            client, ExpertCache(tmp_path / "cache"), backbone_hash=h, progress=False, mark_active=False
        )
        with PolicyServer(CoralPolicy(model, backbone_hash=h, resolver=resolver), port=0) as server:
            report = run_server_job(
                ServerEvalConfig(
                    suite="libero_spatial",
                    server=server.url,
                    tasks=[task.name],
                    episodes=1,
                    seed=0,
                    execute=4,
                    registry=reg.url,
                    token=token,
                    outbox=tmp_path / "outbox.jsonl",
                    lockstep=1,
                    env_options={"max_steps": STEPS},
                )
            )
            assert server.requests == -(-STEPS // 4)  # one request per executed chunk of 4 steps
        (outcome,) = report.experts
        assert outcome.status == "posted", outcome.message
        assert outcome.expert_id == expert_id and outcome.result.episodes == 1
        posted = httpx.get(f"{reg.api}/experts/{expert_id}/evaluations", timeout=30).json()["data"]
        assert len(posted) == 1 and posted[0]["suite"] == "libero_spatial" and posted[0]["task"] == task.name
        assert posted[0]["seeds"] == [0] and posted[0]["details"]["episode_steps"] == [STEPS]
        assert "robosuite 1.4.0" in posted[0]["simulator_version"] and posted[0]["simulator_version"].startswith(
            "mujoco 3."
        )
