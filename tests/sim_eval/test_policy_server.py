"""The openpi-style policy server and client, end to end: a real server subprocess, a real registry, real MuJoCo.

The served policy is our tiny trained base plus two LoRA experts pushed to a live
registry; the server routes every request by its ``prompt`` through
``ExpertManager`` + ``RegistryResolver``. Its actions must equal the same model
merged locally, and ``coral-eval run --policy-server`` must post what it ran.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
import torch

pytest.importorskip("websockets", reason="the policy-server extra is not installed (pip install -e '.[policy-server]')")
pytest.importorskip("msgpack", reason="the policy-server extra is not installed (pip install -e '.[policy-server]')")

from manager.errors import PolicyServerError
from sim_eval.cli import main as coral_eval
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.jobs import ModelSpec, evaluate_checkpoint, load_model
from sim_eval.policy_server import NDARRAY_EXT, PolicyClient, PolicyServer, pack_ext, packb, unpackb
from tests.sim_eval.conftest import Trained, train_tiny_library
from tests.support.server import LiveRegistry, base_env, free_port

torch.set_num_threads(1)
TASKS = ["push-red-left", "push-red-right"]  # same object, other goal: routing must tell them apart
ROOT = Path(__file__).resolve().parents[2]


# ============================================================================ codec
@pytest.mark.parametrize("dtype", ["float32", "float64", "uint8", "int64", "bool"])
def test_arrays_round_trip_in_openpi_layout(dtype: str) -> None:
    arr = (np.arange(24).reshape(2, 3, 4) % 7).astype(dtype)
    raw = packb({"prompt": "x", "a": arr, "s": np.float32(1.5)})
    # openpi's layout on the wire (bytes keys, as openpi_client.msgpack_numpy writes and reads them)
    plain = msgpack.unpackb(raw, raw=False)
    assert plain["a"][b"__ndarray__"] is True and plain["a"][b"shape"] == [2, 3, 4] and plain["a"][b"dtype"] == arr.dtype.str
    out = unpackb(raw)
    assert out["prompt"] == "x" and out["a"].dtype == arr.dtype and np.array_equal(out["a"], arr)
    assert out["s"] == np.float32(1.5)


def test_ext_and_msgpack_numpy_layouts_decode() -> None:
    arr = np.random.default_rng(0).normal(size=(3, 5)).astype(np.float32)
    ext = msgpack.packb({"state": pack_ext(arr)}, use_bin_type=True)
    assert msgpack.unpackb(ext, raw=False)["state"].code == NDARRAY_EXT
    assert np.array_equal(unpackb(ext)["state"], arr)
    mn = msgpack.packb({b"state": {b"nd": True, b"type": arr.dtype.str, b"kind": b"", b"shape": arr.shape, b"data": arr.tobytes()}})
    assert np.array_equal(unpackb(mn)["state"], arr)


def test_bad_bytes_are_a_clear_error() -> None:
    with pytest.raises(PolicyServerError, match="not a msgpack message"):
        unpackb(b"\xc1\xc1garbage")
    with pytest.raises(PolicyServerError, match="object-dtype"):
        unpackb(msgpack.packb({"__ndarray__": True, "data": b"", "dtype": "|O", "shape": [0]}))


def test_unreachable_server_fails_fast_naming_the_address() -> None:
    port = free_port()
    t = time.perf_counter()
    with pytest.raises(PolicyServerError, match=f"ws://127.0.0.1:{port}.*2 tries"):
        PolicyClient(f"ws://127.0.0.1:{port}", retries=1, backoff=0.05, connect_timeout=2).connect()
    assert time.perf_counter() - t < 30
    with pytest.raises(Exception, match="ws://HOST:PORT"):
        PolicyClient("http://127.0.0.1:80")


class _SlowPolicy:
    """A user policy that takes longer than the client waits (the client must not hang)."""

    metadata = {"protocol": "test"}

    def __init__(self) -> None:
        self.release = threading.Event()

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        self.release.wait(5)
        return {"actions": np.zeros((2, 2), np.float32)}


def test_reply_timeout_is_an_error_and_the_next_request_gets_its_own_reply() -> None:
    policy = _SlowPolicy()
    with PolicyServer(policy, port=0) as server:
        client = PolicyClient(server.url, timeout=0.3)
        client.connect()
        with pytest.raises(PolicyServerError, match=r"no reply within 0\.3 s"):
            client.infer({"prompt": "a", "state": np.zeros(3)})
        policy.release.set()
        client.timeout = 10
        out = client.infer({"prompt": "a", "state": np.zeros(3)})  # reconnects; never reads the stale reply
        assert out["actions"].shape == (2, 2)
        client.close()


# ============================================================================ end to end
@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    return train_tiny_library(tmp_path_factory.mktemp("ps-trained"), TASKS, base_steps=120, expert_steps=40, seed=7)


@pytest.fixture(scope="module")
def registry(tmp_path_factory: pytest.TempPathFactory, trained: Trained) -> Iterator[tuple[LiveRegistry, str, dict[str, int]]]:
    from manager.client import RegistryClient

    with LiveRegistry(tmp_path_factory.mktemp("ps-registry")) as reg:
        token = reg.token("write")
        r = httpx.post(f"{reg.api}/backbones", json={"hash": trained.backbone, "name": "ps-test"}, headers=reg.headers(token), timeout=30)
        assert r.status_code in (200, 201, 409), r.text
        client = RegistryClient(reg.url, token=token)
        ids = {}
        for task, path in trained.experts.items():
            rec = client.push_expert(path, task_instruction=trained.instructions[task], backbone_hash=trained.backbone, alpha=32.0, name=task)
            ids[task] = int(rec["id"] if isinstance(rec, dict) else rec.id)
        yield reg, token, ids


class ServeProcess:
    """``coral-eval serve-policy`` as a real subprocess."""

    def __init__(self, args: list[str], port: int = 0) -> None:
        self.args, self.port = args, port
        self.proc: subprocess.Popen[str] | None = None
        self.url = ""

    def start(self) -> ServeProcess:
        env = base_env(HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, "-m", "sim_eval.cli", "serve-policy", *self.args, "--port", str(self.port)],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env={**os.environ, **env})
        assert self.proc.stdout is not None
        deadline = time.monotonic() + 120
        lines = []
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            lines.append(line)
            if line.startswith("serving "):
                self.url = line.split(" on ")[-1].strip()
                self.port = int(self.url.rsplit(":", 1)[1])
                threading.Thread(target=self.proc.stdout.read, daemon=True).start()  # keep draining
                return self
            if not line and self.proc.poll() is not None:
                break
        raise AssertionError("serve-policy did not start:\n" + "".join(lines))

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(20)


@pytest.fixture(scope="module")
def served(registry: tuple[LiveRegistry, str, dict[str, int]], trained: Trained, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    reg, token, _ = registry
    proc = ServeProcess(["--base-model", str(trained.base), "--registry", reg.url, "--token", token,
                         "--cache-dir", str(tmp_path_factory.mktemp("ps-cache"))]).start()
    yield proc
    proc.stop()


def _state(seed: int) -> np.ndarray:
    from sim_eval.suites import get_suite

    env = get_suite("coral-tabletop").make_env(TASKS[0], seed)
    try:
        return np.asarray(env.reset()["state"], dtype=np.float32)
    finally:
        env.close()


def test_server_routes_by_prompt_and_acts_as_the_locally_merged_expert(
    served: ServeProcess, registry: tuple[LiveRegistry, str, dict[str, int]], trained: Trained
) -> None:
    _, _, ids = registry
    state = _state(EVAL_SEED_BASE)
    with PolicyClient(served.url, timeout=60) as client:
        assert client.metadata["backbone_hash"] == trained.backbone and client.metadata["routing"] is True
        for task in [*TASKS, TASKS[0]]:  # switch there and back: the previous expert is restored each time
            reply = client.infer({"prompt": trained.instructions[task], "observation/state": state})
            assert reply["expert_id"] == ids[task] and reply["route_method"] in ("exact", "embedding")
            local = load_model(ModelSpec(str(trained.base), str(trained.experts[task]), trained.backbone))
            expected = local.act([trained.instructions[task]], state[None])[0]
            assert reply["actions"].shape == expected.shape
            np.testing.assert_allclose(reply["actions"], expected, atol=1e-5)
        # bad input: a clear error from the server, and the client goes on on a fresh connection
        with pytest.raises(PolicyServerError, match="prompt"):
            client.infer({"state": state})
        with pytest.raises(PolicyServerError, match="shape"):
            client.infer({"prompt": trained.instructions[TASKS[0]], "state": np.zeros(3, np.float32)})
        assert client.infer({"prompt": trained.instructions[TASKS[1]], "state": state})["expert_id"] == ids[TASKS[1]]


def test_client_reconnects_after_a_server_restart(
    trained: Trained, registry: tuple[LiveRegistry, str, dict[str, int]], tmp_path: Path
) -> None:
    experts = tmp_path / "lib"
    experts.mkdir()
    (experts / "a.safetensors").write_bytes(trained.experts[TASKS[0]].read_bytes())
    proc = ServeProcess(["--base-model", str(trained.base), "--experts-dir", str(experts)]).start()
    try:
        client = PolicyClient(proc.url, timeout=60, retries=8, backoff=0.2)
        obs = {"prompt": trained.instructions[TASKS[0]], "state": _state(EVAL_SEED_BASE)}
        first = client.infer(obs)
        assert first["route_method"] == "exact" and first["expert_id"] is None and first["expert_sha256"]
        other = client.infer({**obs, "prompt": trained.instructions[TASKS[1]]})
        assert other["expert_sha256"] is None and other["route_method"] == "none"  # not in the library: the base runs
        proc.stop()
        proc = ServeProcess(["--base-model", str(trained.base), "--experts-dir", str(experts)], port=proc.port).start()
        again = client.infer(obs)
        assert client.reconnects >= 1
        np.testing.assert_allclose(again["actions"], first["actions"], atol=1e-6)
        client.close()
        # this server runs the base model for the other task: a job naming that task's expert posts nothing
        reg, token, ids = registry
        before = len(_evaluations(reg, ids[TASKS[1]]))
        rc = coral_eval(["run", "--suite", "coral-tabletop", "--policy-server", proc.url, "--episodes", "2", "--registry", reg.url,
                         "--token", token, "--expert", str(ids[TASKS[1]]), "--outbox", str(tmp_path / "outbox.jsonl")])
        assert rc == 1 and len(_evaluations(reg, ids[TASKS[1]])) == before
    finally:
        proc.stop()


def _evaluations(reg: LiveRegistry, expert_id: int) -> list[dict[str, Any]]:
    r = httpx.get(f"{reg.api}/experts/{expert_id}/evaluations", timeout=30)
    assert r.status_code == 200, r.text
    return list(r.json()["data"])


def test_coral_eval_run_through_the_server_posts_what_it_ran(
    served: ServeProcess, registry: tuple[LiveRegistry, str, dict[str, int]], trained: Trained, tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    reg, token, ids = registry
    episodes = 3
    common = ["--suite", "coral-tabletop", "--policy-server", served.url, "--episodes", str(episodes), "--registry", reg.url,
              "--token", token, "--outbox", str(tmp_path / "outbox.jsonl")]
    # 1. no expert named: the server reports which expert ran the task, and the result goes there
    assert coral_eval(["run", *common, "--tasks", TASKS[0], "--results", str(tmp_path / "a.json")]) == 0
    # 2. a named expert
    assert coral_eval(["run", *common, "--expert", str(ids[TASKS[1]])]) == 0
    out = capsys.readouterr().out
    assert out.count("posted") >= 2
    seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + episodes))
    for task in TASKS:
        local = evaluate_checkpoint(trained.base, tasks=[task], episodes=episodes, workers=0, expert=trained.experts[task],
                                    backbone_hash=trained.backbone)[task]
        (posted,) = _evaluations(reg, ids[task])
        assert posted["task"] == task and posted["episodes"] == episodes and posted["seeds"] == seeds
        assert posted["successes"] == local.successes
        assert posted["details"]["outcomes"] == [int(o) for o in local.outcomes]
        assert posted["details"]["episode_steps"] == local.steps
        assert posted["details"]["policy_server"]["url"] == served.url
        assert posted["details"]["routing"]["reported"][0]["expert_id"] == ids[task]
    # 3. the same run again records nothing new (same job id)
    assert coral_eval(["run", *common, "--expert", str(ids[TASKS[1]])]) == 0
    assert len(_evaluations(reg, ids[TASKS[1]])) == 1
