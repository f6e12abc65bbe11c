"""The openpi-style policy server and client, end to end: a real server subprocess, a real registry, real MuJoCo.

The served policy is our tiny trained base plus two LoRA experts pushed to a live
registry; the server routes every request by its ``prompt`` through
``ExpertManager`` + ``RegistryResolver``. Its actions must equal the same model
merged locally, and ``coral-eval run --policy-server`` must post what it ran.

:data:`MALFORMED` is the table of bad requests and the error each gets; it runs here
in-process over raw WebSocket frames, and in ``test_openpi_client.py`` through the
official openpi client.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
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
from sim_eval.episodes import ModelSpec, load_model
from sim_eval.jobs import evaluate_checkpoint
from sim_eval.policy_server import (
    NDARRAY_EXT,
    CoralPolicy,
    LocalLibraryResolver,
    ObservationError,
    PolicyClient,
    PolicyServer,
    pack_ext,
    packb,
    unpackb,
)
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
    assert (
        plain["a"][b"__ndarray__"] is True
        and plain["a"][b"shape"] == [2, 3, 4]
        and plain["a"][b"dtype"] == arr.dtype.str
    )
    out = unpackb(raw)
    assert out["prompt"] == "x" and out["a"].dtype == arr.dtype and np.array_equal(out["a"], arr)
    assert out["s"] == np.float32(1.5)


def test_ext_and_msgpack_numpy_layouts_decode() -> None:
    arr = np.random.default_rng(0).normal(size=(3, 5)).astype(np.float32)
    ext = msgpack.packb({"state": pack_ext(arr)}, use_bin_type=True)
    assert msgpack.unpackb(ext, raw=False)["state"].code == NDARRAY_EXT
    assert np.array_equal(unpackb(ext)["state"], arr)
    mn = msgpack.packb(
        {b"state": {b"nd": True, b"type": arr.dtype.str, b"kind": b"", b"shape": arr.shape, b"data": arr.tobytes()}}
    )
    assert np.array_equal(unpackb(mn)["state"], arr)


def test_bad_bytes_are_a_clear_error() -> None:
    with pytest.raises(
        PolicyServerError, match=r"does not decode as msgpack: it holds a byte that starts no msgpack value"
    ):
        unpackb(b"\xc1\xc1garbage")
    with pytest.raises(
        ObservationError, match=r"\(7 bytes: 67 61 72 62 61 67 65\).*6 bytes follow the first msgpack value"
    ):
        unpackb(b"garbage", error=ObservationError)
    with pytest.raises(
        PolicyServerError, match=r"the message is not a valid array: its dtype \|O \(object/void\) is refused"
    ):
        unpackb(msgpack.packb({"__ndarray__": True, "data": b"", "dtype": "|O", "shape": [0]}))
    bad = {"__ndarray__": True, "data": b"\0" * 12, "dtype": "<f4", "shape": [8]}
    with pytest.raises(
        PolicyServerError,
        match=r"'images'\['wrist'\] is not a valid array: "
        r"its data holds 12 bytes, but dtype <f4 and shape \[8\] need 32",
    ) as err:
        unpackb(msgpack.packb({"prompt": "x", "images": {"wrist": bad}}))
    assert err.value.field == "images['wrist']"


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


class _BrokenPolicy:
    """A served policy with a bug: the client gets one line naming it, never the server's traceback."""

    metadata = {"protocol": "test"}

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        raise KeyError("head")


def test_a_bug_in_the_served_policy_is_one_line_and_close_1011(caplog: pytest.LogCaptureFixture) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with PolicyServer(_BrokenPolicy(), port=0) as server, connect(server.url, open_timeout=10) as ws:
        ws.recv(timeout=10)
        ws.send(packb({"prompt": "a", "state": np.zeros(3, np.float32)}))
        answer = ws.recv(timeout=10)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
    assert answer == "KeyError: 'head' (an internal error of the policy server; its log has the traceback)"
    assert closed.value.rcvd is not None and (closed.value.rcvd.code, closed.value.rcvd.reason) == (
        1011,
        "internal error; the message is in the previous frame",
    )
    logged = [r for r in caplog.records if r.name == "sim_eval.policy_server" and r.levelname == "ERROR"]
    assert (
        len(logged) == 1 and logged[0].exc_info is not None and logged[0].exc_info[0] is KeyError
    )  # the traceback stays in the log


# ============================================================================ the library every server here serves
_LIBRARY: list[Trained] = []


def tiny_library(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    """The tiny base and its two experts, trained once per test session (``test_openpi_client.py`` serves it too)."""
    if not _LIBRARY:
        _LIBRARY.append(
            train_tiny_library(tmp_path_factory.mktemp("ps-trained"), TASKS, base_steps=120, expert_steps=40, seed=7)
        )
    return _LIBRARY[0]


def library_folder(trained: Trained, folder: Path, tasks: list[str] = TASKS) -> Path:
    """A ``--experts-dir`` folder holding the experts of ``tasks``."""
    folder.mkdir(parents=True, exist_ok=True)
    for task in tasks:
        (folder / f"{task}.safetensors").write_bytes(trained.experts[task].read_bytes())
    return folder


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    return tiny_library(tmp_path_factory)


#: A paraphrase the router sends to TASKS[0]'s expert (its words agree: "shove" is a way to push; "left" rules
#: out the right-zone task; an "area" would not be the catalog's "zone") and an instruction no expert covers
#: (the router abstains: the base model runs).
PARAPHRASE = "shove the red block into the left zone"
UNKNOWN = "stack the blue block on the green one"
#: The experts' instructions (sim_eval.suites: coral-tabletop), so the table below needs no trained model.
INSTRUCTION = "push the red block to the left zone"
OTHER_INSTRUCTION = "push the blue block to the back zone"


@dataclass(frozen=True)
class Malformed:
    """One bad request and the error it must get.

    ``build`` is a Python expression evaluated with ``np``, ``msgpack``, ``P`` (a good prompt),
    ``S`` (a good float32 state) and ``D`` (its length), in this process and, for
    ``test_openpi_client.py``, in the openpi venv. ``kind``: ``packed`` (a dict the client
    packs as openpi does), ``raw`` (bytes sent as they are) or ``text`` (a text frame).
    ``expect`` is a fragment of the one-line answer (``{D}`` and ``{D4}``, 4 x D, are filled in).
    """

    id: str
    build: str
    expect: str
    kind: str = "packed"

    def text(self, dim: int) -> str:
        return self.expect.format(D=dim, D4=4 * dim)


MALFORMED = [
    Malformed(
        "text-frame",
        "'push the red block'",
        "a text frame is not a request; expected a binary frame holding one msgpack map",
        "text",
    ),
    Malformed(
        "garbage-bytes",
        "b'\\xc1\\xc1garbage'",
        "does not decode as msgpack: it holds a byte that starts no msgpack value",
        "raw",
    ),
    Malformed("empty-message", "b''", "ObservationError: the message is empty", "raw"),
    Malformed(
        "truncated",
        "msgpack.packb({'prompt': P})[:-4]",
        "does not decode as msgpack: it ends inside a msgpack value (truncated)",
        "raw",
    ),
    Malformed(
        "two-values",
        "msgpack.packb({'prompt': P}) + b'\\x01'",
        "the message (46 bytes: 81 a6 70 72 6f 6d 70 74 d9 23 70 75 73 68 20 74 ...) does not decode as msgpack: "
        "1 byte follows the first msgpack value",
        "raw",
    ),
    Malformed(
        "not-a-map",
        "[P, S]",
        "the message is a list of 2 items, not a msgpack map; expected a map with 'prompt' (str) and 'state'",
    ),
    Malformed(
        "bad-array-layout",
        "{'prompt': P, 'state': {b'__ndarray__': True, b'data': b'\\0' * 12, b'dtype': '<f4', b'shape': [D]}}",
        "'state' is not a valid array: its data holds 12 bytes, but dtype <f4 and shape [{D}] need {D4}",
    ),
    Malformed(
        "no-instruction",
        "{'state': S}",
        "the observation has no instruction; expected 'prompt' (a non-empty str) or 'language_instruction' "
        "(keys present: 'state')",
    ),
    Malformed(
        "prompt-bytes",
        "{'prompt': P.encode(), 'state': S}",
        "'prompt' is bytes (35 bytes); expected a non-empty str (the task's instruction)",
    ),
    Malformed(
        "prompt-array",
        "{'prompt': np.array([P]), 'state': S}",
        "'prompt' is a <U35 array of shape [1]; expected a non-empty str",
    ),
    Malformed("prompt-int", "{'prompt': 7, 'state': S}", "'prompt' is an int; expected a non-empty str"),
    Malformed("prompt-nil", "{'prompt': None, 'state': S}", "'prompt' is nil; expected a non-empty str"),
    Malformed(
        "prompt-empty", "{'prompt': '   ', 'state': S}", "'prompt' is an empty str; expected the task's instruction"
    ),
    Malformed(
        "language-instruction-bytes",
        "{'language_instruction': P.encode(), 'state': S}",
        "'language_instruction' is bytes",
    ),
    Malformed(
        "instructions-disagree",
        f"{{'prompt': P, 'language_instruction': {OTHER_INSTRUCTION!r}, 'state': S}}",
        f"'prompt' ({INSTRUCTION!r}) and 'language_instruction' ({OTHER_INSTRUCTION!r}) disagree; "
        "expected one instruction",
    ),
    Malformed(
        "prompt-names-a-server-path",
        "{'prompt': '/', 'state': S}",
        "'prompt' ('/') names a file or folder on the server",
    ),
    Malformed(
        "no-state",
        "{'prompt': P, 'image': np.zeros((4, 4, 3), np.uint8)}",
        "the observation has no state; expected 'state' (or 'observation/state'): "
        "a float32 array of shape [{D}] (or [B, {D}] for B observations at once) (keys present: 'image', 'prompt')",
    ),
    Malformed(
        "state-str", "{'prompt': P, 'state': '0.1 0.2'}", "'state' is a str; expected a float32 array of shape [{D}]"
    ),
    Malformed(
        "state-map",
        "{'prompt': P, 'state': {'x': 1.0}}",
        "'state' is a map of 1 key; expected a float32 array of shape [{D}]",
    ),
    Malformed(
        "state-list",
        "{'prompt': P, 'state': S.tolist()}",
        "'state' is a list of {D} items; expected a float32 array of shape [{D}]",
    ),
    Malformed(
        "state-float64",
        "{'prompt': P, 'state': S.astype(np.float64)}",
        "'state' has dtype float64; expected float32 (float16, int8",
    ),
    Malformed("state-int32", "{'prompt': P, 'state': S.astype(np.int32)}", "'state' has dtype int32; expected float32"),
    Malformed("state-bool", "{'prompt': P, 'state': S > 0}", "'state' has dtype bool; expected float32"),
    Malformed(
        "state-short",
        "{'prompt': P, 'state': S[:3]}",
        "'state' has shape [3]; expected [{D}] (or [B, {D}] with B >= 1)",
    ),
    Malformed("state-3d", "{'prompt': P, 'state': S[None, None]}", "'state' has shape [1, 1, {D}]; expected [{D}]"),
    Malformed(
        "state-empty-batch",
        "{'prompt': P, 'state': S[None][:0]}",
        "'state' has shape [0, {D}]; expected [{D}] (or [B, {D}] with B >= 1)",
    ),
    Malformed(
        "state-nan",
        "{'prompt': P, 'state': np.where(np.arange(D) == 2, np.nan, S).astype(np.float32)}",
        "'state' holds 1 non-finite value (nan at [2]); expected finite numbers",
    ),
    Malformed(
        "state-inf",
        "{'prompt': P, 'state': np.where(np.arange(2 * D).reshape(2, D) % D < 2, -np.inf, S).astype(np.float32)}",
        "'state' holds 4 non-finite values (-inf at [0, 0], -inf at [0, 1], -inf at [1, 0], ...); "
        "expected finite numbers",
    ),
    Malformed(
        "observation-state-float64",
        "{'prompt': P, 'observation/state': S.astype(np.float64)}",
        "'observation/state' has dtype float64",
    ),
    Malformed(
        "states-disagree",
        "{'prompt': P, 'state': S, 'observation/state': S + 1}",
        "'state' and 'observation/state' disagree; expected one state",
    ),
]


@pytest.fixture(scope="module")
def registry(
    tmp_path_factory: pytest.TempPathFactory, trained: Trained
) -> Iterator[tuple[LiveRegistry, str, dict[str, int]]]:
    from manager.client import RegistryClient

    with LiveRegistry(tmp_path_factory.mktemp("ps-registry")) as reg:
        token = reg.token("write")
        r = httpx.post(
            f"{reg.api}/backbones",
            json={"hash": trained.backbone, "name": "ps-test"},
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
        yield reg, token, ids


# ======================================================================== in process: validation, --experts-dir routing
def _pack_like_openpi(obj: Any) -> Any:
    """openpi_client.msgpack_numpy's encoder: unlike ours it also sends str arrays (the array-prompt row)."""
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot msgpack {type(obj).__name__}")


def build_frame(case: Malformed, prompt: str, state: np.ndarray) -> bytes | str:
    value = eval(case.build, {"np": np, "msgpack": msgpack, "P": prompt, "S": state, "D": len(state)})
    if case.kind == "packed":
        return bytes(msgpack.packb(value, default=_pack_like_openpi, use_bin_type=True))
    assert isinstance(value, bytes if case.kind == "raw" else str)
    return value  # type: ignore[no-any-return]


@pytest.fixture(scope="module")
def library_policy(trained: Trained, tmp_path_factory: pytest.TempPathFactory) -> CoralPolicy:
    """What ``serve-policy --experts-dir`` serves, built in this process."""
    from sim_eval.policy import load_policy

    assert trained.instructions[TASKS[0]] == INSTRUCTION
    folder = library_folder(trained, tmp_path_factory.mktemp("ps-lib"))
    resolver = LocalLibraryResolver(
        folder, backbone_hash=trained.backbone, router_options={"cache_dir": tmp_path_factory.mktemp("ps-emb")}
    )
    return CoralPolicy(load_policy(trained.base), backbone_hash=trained.backbone, resolver=resolver)


@pytest.fixture(scope="module")
def in_process(library_policy: CoralPolicy) -> Iterator[PolicyServer]:
    with PolicyServer(library_policy, port=0) as server:
        yield server


def _local_actions(trained: Trained, task: str | None, prompt: str, state: np.ndarray) -> np.ndarray:
    """What the same model merged here (or the base alone, ``task=None``) does for ``prompt``."""
    expert = str(trained.experts[task]) if task else None
    return np.asarray(load_model(ModelSpec(str(trained.base), expert, trained.backbone)).act([prompt], state[None])[0])


@pytest.mark.parametrize("case", MALFORMED, ids=lambda c: c.id)
def test_a_malformed_request_gets_one_line_naming_the_field_then_close_1011(
    case: Malformed, in_process: PolicyServer
) -> None:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    state = _state(EVAL_SEED_BASE)
    errors = in_process.errors
    with connect(in_process.url, compression=None, max_size=None, open_timeout=10) as ws:
        assert unpackb(ws.recv(timeout=10))["protocol"] == "openpi-websocket-msgpack/1"
        ws.send(build_frame(case, INSTRUCTION, state))
        answer = ws.recv(timeout=30)
        assert isinstance(answer, str), answer
        assert case.text(len(state)) in answer
        assert (
            answer.startswith("ObservationError: ")
            and " (how to fix: " in answer
            and "\n" not in answer
            and "Traceback" not in answer
        )
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1011
    assert closed.value.rcvd.reason == "invalid observation; the message is in the previous frame"
    assert in_process.errors == errors + 1


def test_the_docs_table_is_what_the_server_says() -> None:
    from sim_eval.policy_server import check_observation, decode_request

    rows = {}
    for line in (ROOT / "docs" / "sim_eval.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        if len(cells) == 4 and cells[0].startswith("`") and cells[2].startswith("`"):
            rows[cells[0].strip("`")] = (cells[2][1:-1], cells[3])
    assert list(rows) == [c.id for c in MALFORMED]
    state = np.linspace(-0.5, 0.5, 16).astype(np.float32)  # a coral-tabletop state, as the table says
    for case in MALFORMED:
        with pytest.raises(ObservationError) as err:
            check_observation(decode_request(build_frame(case, INSTRUCTION, state)), 16)
        assert (err.value.message, err.value.fix) == rows[case.id], case.id
        assert case.text(16) in f"ObservationError: {err.value.message}"


def test_a_refused_request_switches_no_expert_and_the_server_goes_on(
    in_process: PolicyServer, library_policy: CoralPolicy, trained: Trained
) -> None:
    state = _state(EVAL_SEED_BASE)
    with PolicyClient(in_process.url, timeout=60) as client:
        first = client.infer({"prompt": INSTRUCTION, "state": state})
    assert (
        library_policy.manager.active is not None
        and library_policy.manager.active.metadata.task_instruction == INSTRUCTION
    )
    other = trained.instructions[TASKS[1]]
    with PolicyClient(in_process.url, timeout=60) as client:
        with pytest.raises(PolicyServerError, match="'state' holds 1 non-finite value"):
            client.infer(
                {"prompt": other, "state": np.where(np.arange(len(state)) == 0, np.nan, state).astype(np.float32)}
            )
        assert library_policy.manager.active.metadata.task_instruction == INSTRUCTION  # checked before routing
        again = client.infer({"prompt": INSTRUCTION, "state": state})  # the client reconnects; the server serves it
    np.testing.assert_array_equal(again["actions"], first["actions"])
    assert again["expert_sha256"] == first["expert_sha256"]


def test_the_instruction_under_either_key_and_lossless_dtypes_give_the_float32_answer(
    in_process: PolicyServer, trained: Trained
) -> None:
    state = np.round(_state(EVAL_SEED_BASE) * 64) / 64  # values float16 and int16 (after scaling) hold exactly
    with PolicyClient(in_process.url, timeout=60) as client:
        want = client.infer({"prompt": INSTRUCTION, "state": state.astype(np.float32)})
        assert want["actions"].dtype == np.float32 and np.isfinite(want["actions"]).all()
        for obs in (
            {"language_instruction": INSTRUCTION, "state": state.astype(np.float32)},
            {
                "prompt": INSTRUCTION,
                "language_instruction": INSTRUCTION,
                "observation/state": state.astype(np.float32),
                "state": state.astype(np.float32),
            },
            {"prompt": INSTRUCTION, "state": state.astype(np.float16)},
            {"prompt": INSTRUCTION, "state": state.astype(">f4")},
        ):
            got = client.infer(obs)
            np.testing.assert_array_equal(got["actions"], want["actions"])
            assert got["expert_sha256"] == want["expert_sha256"]
        ints = np.arange(len(state), dtype=np.int16)
        np.testing.assert_array_equal(
            client.infer({"prompt": INSTRUCTION, "state": ints})["actions"],
            client.infer({"prompt": INSTRUCTION, "state": ints.astype(np.float32)})["actions"],
        )
    np.testing.assert_allclose(
        want["actions"], _local_actions(trained, TASKS[0], INSTRUCTION, state.astype(np.float32)), atol=1e-5
    )


def test_non_finite_actions_are_never_sent(in_process: PolicyServer) -> None:
    huge = np.full(len(_state(EVAL_SEED_BASE)), 3e38, np.float32)  # finite, but the forward pass overflows
    with (
        PolicyClient(in_process.url, timeout=60) as client,
        pytest.raises(
            PolicyServerError,
            match="PolicyServerError: the policy produced non-finite actions for this observation; none were sent",
        ),
    ):
        client.infer({"prompt": INSTRUCTION, "state": huge})


def test_experts_dir_routes_as_the_registry_path_does(
    trained: Trained, library_policy: CoralPolicy, registry: tuple[LiveRegistry, str, dict[str, int]], tmp_path: Path
) -> None:
    from manager.cache import ExpertCache
    from manager.client import RegistryClient
    from manager.resolver import RegistryResolver

    reg, token, _ = registry
    remote = RegistryResolver(
        RegistryClient(reg.url, token), ExpertCache(tmp_path / "cache"), backbone_hash=trained.backbone, progress=False
    )
    local = library_policy.manager.resolver
    assert isinstance(local, LocalLibraryResolver)
    methods = []
    for text in [
        INSTRUCTION,
        INSTRUCTION.upper() + "!",
        PARAPHRASE,
        trained.instructions[TASKS[1]],
        UNKNOWN,
        "push the red block to the back zone",
    ]:
        a, b = local.resolve(text), remote.resolve(text)
        methods.append(a.method)
        assert (a.method, a.instruction, a.sha256, a.runner_up) == (b.method, b.instruction, b.sha256, b.runner_up), (
            text
        )
        assert a.score == pytest.approx(b.score, abs=1e-6) and (a.path is None) == (b.path is None)
        if a.path is None:
            assert a.reason == b.reason  # the same abstention, word for word
    assert methods == ["exact", "exact", "embedding", "exact", "none", "none"]


def test_experts_dir_server_answers_a_paraphrase_with_the_merged_expert(
    in_process: PolicyServer, trained: Trained
) -> None:
    state = _state(EVAL_SEED_BASE + 1)
    with PolicyClient(in_process.url, timeout=60) as client:
        routed = client.infer({"prompt": PARAPHRASE, "state": state})
        unknown = client.infer({"prompt": UNKNOWN, "state": state})
    assert routed["route_method"] == "embedding" and routed["expert_sha256"] == _sha256(trained.experts[TASKS[0]])
    np.testing.assert_allclose(routed["actions"], _local_actions(trained, TASKS[0], PARAPHRASE, state), atol=1e-5)
    assert (
        unknown["route_method"] == "none"
        and unknown["expert_sha256"] is None
        # abstained by the cosine threshold or by its words ("blue", "green", "stack")
        and ("below the threshold" in unknown["route_reason"] or "the query says 'blue'" in unknown["route_reason"])
    )
    np.testing.assert_allclose(unknown["actions"], _local_actions(trained, None, UNKNOWN, state), atol=1e-5)


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


class ServeProcess:
    """``coral-eval serve-policy`` as a real subprocess."""

    def __init__(self, args: list[str], port: int = 0) -> None:
        self.args, self.port = args, port
        self.proc: subprocess.Popen[str] | None = None
        self.url = ""

    def start(self) -> ServeProcess:
        env = base_env(HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_eval.cli", "serve-policy", *self.args, "--port", str(self.port)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
            env={**os.environ, **env},
        )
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
def served(
    registry: tuple[LiveRegistry, str, dict[str, int]], trained: Trained, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[ServeProcess]:
    reg, token, _ = registry
    proc = ServeProcess(
        [
            "--base-model",
            str(trained.base),
            "--registry",
            reg.url,
            "--token",
            token,
            "--cache-dir",
            str(tmp_path_factory.mktemp("ps-cache")),
        ]
    ).start()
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
        rc = coral_eval(
            [
                "run",
                "--suite",
                "coral-tabletop",
                "--policy-server",
                proc.url,
                "--episodes",
                "2",
                "--registry",
                reg.url,
                "--token",
                token,
                "--expert",
                str(ids[TASKS[1]]),
                "--outbox",
                str(tmp_path / "outbox.jsonl"),
            ]
        )
        assert rc == 1 and len(_evaluations(reg, ids[TASKS[1]])) == before
    finally:
        proc.stop()


def _evaluations(reg: LiveRegistry, expert_id: int) -> list[dict[str, Any]]:
    r = httpx.get(f"{reg.api}/experts/{expert_id}/evaluations", timeout=30)
    assert r.status_code == 200, r.text
    return list(r.json()["data"])


def test_coral_eval_run_through_the_server_posts_what_it_ran(
    served: ServeProcess,
    registry: tuple[LiveRegistry, str, dict[str, int]],
    trained: Trained,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    reg, token, ids = registry
    episodes = 3
    common = [
        "--suite",
        "coral-tabletop",
        "--policy-server",
        served.url,
        "--episodes",
        str(episodes),
        "--registry",
        reg.url,
        "--token",
        token,
        "--outbox",
        str(tmp_path / "outbox.jsonl"),
    ]
    # 1. no expert named: the server reports which expert ran the task, and the result goes there
    assert coral_eval(["run", *common, "--tasks", TASKS[0], "--results", str(tmp_path / "a.json")]) == 0
    # 2. a named expert
    assert coral_eval(["run", *common, "--expert", str(ids[TASKS[1]])]) == 0
    out = capsys.readouterr().out
    assert out.count("posted") >= 2
    seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + episodes))
    for task in TASKS:
        local = evaluate_checkpoint(
            trained.base,
            tasks=[task],
            episodes=episodes,
            workers=0,
            expert=trained.experts[task],
            backbone_hash=trained.backbone,
        )[task]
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
