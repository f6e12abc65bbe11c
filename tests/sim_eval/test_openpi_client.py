"""``coral-eval serve-policy`` driven by the official openpi client (``openpi-client`` 0.1.2 from PyPI).

The client runs in its own venv (``.venv-openpi``, built by ``scripts/setup_openpi.sh``), as an
openpi user runs it; this module skips, saying so, where that venv is missing. One client
script does everything in one process (its imports cost more than its requests): metadata,
the exact instruction, a paraphrase (routed by the server's router), an instruction no expert
covers (the base model), ``ActionChunkBroker``, every row of
:data:`tests.sim_eval.test_policy_server.MALFORMED` (the rows the official client can pack go
through ``WebsocketClientPolicy``; raw bytes and text frames through ``websockets``, which it
is built on), and a new client after all those errors. The replies must equal the same model
merged here.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from sim_eval.demonstrations import EVAL_SEED_BASE
from tests.sim_eval.conftest import Trained
from tests.sim_eval.test_policy_server import (
    INSTRUCTION,
    MALFORMED,
    PARAPHRASE,
    ROOT,
    TASKS,
    UNKNOWN,
    Malformed,
    ServeProcess,
    _local_actions,
    _sha256,
    _state,
    library_folder,
    tiny_library,
)

OPENPI_PYTHON = ROOT / ".venv-openpi" / "bin" / "python"
pytestmark = pytest.mark.skipif(
    not OPENPI_PYTHON.exists(),
    reason=f"{OPENPI_PYTHON} is missing: build it with `bash scripts/setup_openpi.sh` (openpi-client 0.1.2)",
)

# Adjacent string literals join into one, so the long line is split without changing the script.
CLIENT = (
    r"""
import json, sys

import msgpack
import numpy as np
import websockets.sync.client
from websockets.exceptions import ConnectionClosed
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

job = json.load(sys.stdin)
P, S = job["instruction"], np.asarray(job["state"], np.float32)
names = {"np": np, "msgpack": msgpack, "P": P, "S": S, "D": len(S)}


def plain(reply):
    return {"actions": reply["actions"].tolist(), "dtype": str(reply["actions"].dtype),
            **{k: reply.get(k) for k in ("expert_sha256", "route_method", "route_score", "route_reason")}}


def closed(exc):
    return {"close_code": exc.rcvd.code if exc.rcvd else None, "close_reason": exc.rcvd.reason if exc.rcvd else None}


out = {"cases": {}}
policy = WebsocketClientPolicy(host="127.0.0.1", port=job["port"])
out["metadata"] = policy.get_server_metadata()
for name, key, text in [("exact", "prompt", P), ("paraphrase", "prompt", job["paraphrase"]), """
    r"""("unknown", "prompt", job["unknown"]),
                        ("language_instruction", "language_instruction", P)]:
    out[name] = plain(policy.infer({key: text, "observation/state": S}))
horizon = out["metadata"]["action_horizon"]
broker = ActionChunkBroker(policy, action_horizon=horizon)
out["broker"] = [broker.infer({"prompt": P, "state": S})["actions"].tolist() for _ in range(horizon + 1)]

for case in job["cases"]:
    value = eval(case["build"], dict(names))
    rec = {}
    if case["kind"] == "packed":
        client = WebsocketClientPolicy(host="127.0.0.1", port=job["port"])
        try:
            client.infer(value)
            rec["error"] = None
        except RuntimeError as exc:  # what the client raises on a text frame
            rec["error"] = str(exc)
        try:
            client.infer({"prompt": P, "state": S})
            rec["served_after_error"] = True
        except ConnectionClosed as exc:
            rec.update(closed(exc))
    else:  # bytes the official client cannot produce, through the library it is built on
        with websockets.sync.client.connect(f"ws://127.0.0.1:{job['port']}", compression=None, max_size=None) as ws:
            ws.recv()
            ws.send(value)
            rec["error"] = ws.recv(timeout=30)
            try:
                ws.recv(timeout=30)
            except ConnectionClosed as exc:
                rec.update(closed(exc))
    out["cases"][case["id"]] = rec

out["after_errors"] = plain(WebsocketClientPolicy(host="127.0.0.1", port=job["port"]).infer({"prompt": P, "state": S}))
json.dump(out, sys.stdout)
"""
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    return tiny_library(tmp_path_factory)


@pytest.fixture(scope="module")
def state() -> np.ndarray:
    return _state(EVAL_SEED_BASE)


@pytest.fixture(scope="module")
def run(trained: Trained, state: np.ndarray, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """One ``serve-policy --experts-dir`` subprocess and one client script against it; what the client saw."""
    root = tmp_path_factory.mktemp("openpi")
    folder = library_folder(trained, root / "lib")
    server = ServeProcess(
        ["--base-model", str(trained.base), "--experts-dir", str(folder), "--cache-dir", str(root / "cache")]
    ).start()
    try:
        job = {
            "port": server.port,
            "instruction": INSTRUCTION,
            "paraphrase": PARAPHRASE,
            "unknown": UNKNOWN,
            "state": state.tolist(),
            "cases": [{"id": c.id, "build": c.build, "kind": c.kind} for c in MALFORMED],
        }
        script = root / "client.py"
        script.write_text(CLIENT)
        done = subprocess.run(
            [str(OPENPI_PYTHON), str(script)],
            input=json.dumps(job),
            capture_output=True,
            text=True,
            timeout=120,
            cwd=root,
        )
        assert done.returncode == 0, done.stderr[-4000:]
        yield json.loads(done.stdout)
    finally:
        server.stop()


def test_metadata_and_routed_replies_equal_a_local_merge(
    run: dict[str, Any], trained: Trained, state: np.ndarray
) -> None:
    meta = run["metadata"]
    assert (
        meta["protocol"] == "openpi-websocket-msgpack/1"
        and meta["backbone_hash"] == trained.backbone
        and meta["routing"] is True
    )
    expert = _sha256(trained.experts[TASKS[0]])
    for name, prompt, method in [
        ("exact", INSTRUCTION, "exact"),
        ("language_instruction", INSTRUCTION, "exact"),
        ("paraphrase", PARAPHRASE, "embedding"),
    ]:
        reply = run[name]
        assert (reply["route_method"], reply["expert_sha256"], reply["dtype"]) == (method, expert, "float32"), name
        np.testing.assert_allclose(
            np.asarray(reply["actions"]), _local_actions(trained, TASKS[0], prompt, state), atol=1e-5, err_msg=name
        )
    unknown = run["unknown"]
    assert (
        unknown["route_method"] == "none"
        and unknown["expert_sha256"] is None
        # abstained by the cosine threshold or by its words ("blue", "green", "stack")
        and ("below the threshold" in unknown["route_reason"] or "the query says 'blue'" in unknown["route_reason"])
    )
    np.testing.assert_allclose(np.asarray(unknown["actions"]), _local_actions(trained, None, UNKNOWN, state), atol=1e-5)


def test_action_chunk_broker_steps_through_one_chunk_then_asks_again(run: dict[str, Any]) -> None:
    chunk = np.asarray(run["exact"]["actions"])
    steps = np.asarray(run["broker"])
    assert steps.shape == (chunk.shape[0] + 1, chunk.shape[1])
    np.testing.assert_array_equal(steps[:-1], chunk)
    np.testing.assert_array_equal(steps[-1], chunk[0])  # the next chunk, for the same observation


@pytest.mark.parametrize("case", MALFORMED, ids=lambda c: c.id)
def test_the_openpi_client_sees_the_one_line_error_then_close_1011(
    case: Malformed, run: dict[str, Any], state: np.ndarray
) -> None:
    seen = run["cases"][case.id]
    error = seen["error"]
    assert error is not None, "the server accepted it"
    if case.kind == "packed":
        assert error.startswith("Error in inference server:\nObservationError: "), (
            error
        )  # WebsocketClientPolicy's RuntimeError
        error = error.split("\n", 1)[1]
    assert case.text(len(state)) in error and "\n" not in error and "Traceback" not in error
    assert "served_after_error" not in seen  # the failed connection is closed ...
    assert (seen["close_code"], seen["close_reason"]) == (
        1011,
        "invalid observation; the message is in the previous frame",
    )


def test_a_new_client_is_served_after_every_error(run: dict[str, Any]) -> None:
    assert run["after_errors"]["actions"] == run["exact"]["actions"]  # ... and the server goes on serving
    assert run["after_errors"]["expert_sha256"] == run["exact"]["expert_sha256"]
