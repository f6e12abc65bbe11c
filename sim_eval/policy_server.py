"""The openpi-style policy-server protocol: a WebSocket server for our policies, and a client.

Why: VLA stacks (openpi, the reference CORAL code) run the policy in its own
process and the simulator elsewhere, often in another virtualenv (LIBERO needs
mujoco 3.x and robosuite 1.4; ours runs mujoco 4). Speaking their protocol lets
``coral-eval`` evaluate any such server, and lets those stacks drive ours.

The wire protocol (what openpi's ``WebsocketPolicyServer`` speaks)::

    client connects                      server sends  msgpack(metadata dict)
    client sends msgpack(observation)    server sends  msgpack({"actions": [H, A] array, ...})
    ...                                  on a failed request: a *text* frame with the
                                         error (one line), then close 1011 (internal error)

Observations are dicts with ``prompt`` (the instruction; ``language_instruction``, the
reference CORAL server's name, is read too) and arrays: ``state`` (or openpi's
``observation/state``), optional images. Arrays travel as openpi's ``msgpack_numpy``
dicts ``{"__ndarray__": True, "data", "dtype", "shape"}``; the decoder also takes
msgpack ext type :data:`NDARRAY_EXT` (payload = msgpack ``[dtype, shape, data]``) and
``msgpack-numpy``'s ``{"nd": True, ...}``.

Every request is checked before anything runs (:func:`observation_instruction`,
:func:`observation_state`): a message that does not decode, a field of the wrong type,
dtype or shape, a non-finite state, is an :class:`ObservationError` naming the field
and what was expected, sent as the text frame; the connection closes and the server
goes on serving the others and whoever reconnects.

Our server (:class:`CoralPolicy` + :class:`PolicyServer`) routes on the instruction:
``ExpertManager.activate(prompt)`` through a :class:`manager.resolver.RegistryResolver`
(or a folder of expert files, :class:`LocalLibraryResolver`, with the same router), merges
the expert when the prompt changes, and says in every reply which expert acted
(``expert_id``, ``expert_sha256``, ``route_method``, ``route_score``), so an
evaluation job posts its numbers for the expert that really ran.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlparse

import msgpack
import numpy as np

from manager.errors import ConfigError, CoralError, PolicyServerError
from manager.text import normalize_instruction
from manager.types import Resolution

PROTOCOL = "openpi-websocket-msgpack/1"
NDARRAY_EXT = 42  # our ext type code for arrays (decoded; we encode openpi's dict form)
STATE_KEYS = ("state", "observation/state")
INSTRUCTION_KEYS = ("prompt", "language_instruction")


# ============================================================================ errors
class ObservationError(CoralError, ValueError):
    """A request the server cannot act on: not one msgpack map, or a field of the wrong type, dtype, shape or value.

    ``field`` names the observation key at fault (``message`` when the bytes themselves are).
    """

    code = "invalid_observation"
    default_fix = ("Send one binary frame per request holding a msgpack map, as openpi_client.msgpack_numpy.packb writes it: "
                   "'prompt' (str) and 'state' (a float32 numpy array).")


# ============================================================================ msgpack + numpy
def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "OVU":  # object/void/unicode arrays have no portable byte layout
            raise ConfigError(f"cannot send an array of dtype {obj.dtype}", field="observation", fix="Send numeric or bool arrays.")
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot msgpack {type(obj).__name__}")


@dataclass(frozen=True)
class _Malformed:
    """An array layout that does not decode; kept in place so the error can name the key it sits under."""

    why: str


def _array(dtype: Any, shape: Any, data: Any) -> np.ndarray | _Malformed:
    try:
        dt = np.dtype(dtype.decode() if isinstance(dtype, bytes) else dtype)
    except (TypeError, ValueError, UnicodeDecodeError):
        return _Malformed(f"its dtype {dtype!r} is not a numpy dtype")
    if dt.kind in "OV":  # object arrays cannot come from bytes without pickle; void has no meaning here
        return _Malformed(f"its dtype {dt.str} (object/void) is refused")
    if not isinstance(shape, list | tuple) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        return _Malformed(f"its shape {shape!r} is not a list of non-negative ints")
    if not isinstance(data, bytes):
        return _Malformed(f"its data is {type(data).__name__}, not bytes")
    need = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if len(data) != need:
        return _Malformed(f"its data holds {len(data)} bytes, but dtype {dt.str} and shape {list(shape)} need {need}")
    return np.frombuffer(data, dtype=dt).reshape([int(s) for s in shape]).copy()


def _decode_map(obj: dict[Any, Any]) -> Any:
    def get(key: str) -> Any:
        return obj[key] if key in obj else obj.get(key.encode())

    if get("__ndarray__"):
        return _array(get("dtype"), get("shape"), get("data"))
    if get("__npgeneric__"):
        try:
            return np.dtype(_str(get("dtype"))).type(get("data"))
        except (TypeError, ValueError, UnicodeDecodeError):
            return _Malformed(f"a numpy scalar of dtype {get('dtype')!r} with data {get('data')!r} does not decode")
    if get("nd") is True and get("type") is not None:  # msgpack-numpy's layout
        return _array(get("type"), get("shape"), get("data"))
    return {(_str(k) if isinstance(k, bytes) else k): v for k, v in obj.items()}


def _str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _ext_hook(code: int, data: bytes) -> Any:
    if code == NDARRAY_EXT:
        try:
            dtype, shape, raw = msgpack.unpackb(data, raw=False)
        except (ValueError, TypeError, msgpack.UnpackException):
            return _Malformed(f"its ext type {NDARRAY_EXT} payload is not msgpack [dtype, shape, data]")
        return _array(dtype, shape, raw)
    return msgpack.ExtType(code, data)


def packb(obj: Any) -> bytes:
    """msgpack with numpy arrays in openpi's layout."""
    return bytes(msgpack.packb(obj, default=_encode, use_bin_type=True))


def pack_ext(arr: np.ndarray) -> msgpack.ExtType:
    """An array as our ext type (for clients that prefer ext over the dict layout)."""
    a = np.ascontiguousarray(arr)
    return msgpack.ExtType(NDARRAY_EXT, msgpack.packb([a.dtype.str, list(a.shape), a.tobytes()], use_bin_type=True))


def _not_msgpack(data: bytes, exc: Exception) -> str:
    """Why msgpack refused ``data``, in words (several of its exceptions carry no text)."""
    head = data[:16].hex(" ") + (" ..." if len(data) > 16 else "")
    if not data:
        return "the message is empty"
    if isinstance(exc, msgpack.ExtraData):
        why = f"{_count(len(exc.extra), 'byte')} {'follows' if len(exc.extra) == 1 else 'follow'} the first msgpack value"
    elif isinstance(exc, msgpack.FormatError):
        why = "it holds a byte that starts no msgpack value"
    elif isinstance(exc, msgpack.StackError):
        why = "it nests deeper than the decoder allows"
    elif "incomplete" in str(exc):
        why = "it ends inside a msgpack value (truncated)"
    elif isinstance(exc, TypeError):
        why = f"a map key is itself an array or a map ({exc})"
    else:
        why = f"{exc.__class__.__name__}: {exc}" if str(exc) else exc.__class__.__name__
    return f"the message ({len(data)} bytes: {head}) does not decode as msgpack: {why}"


def _first_malformed(obj: Any, path: tuple[Any, ...] = ()) -> tuple[tuple[Any, ...], str] | None:
    if isinstance(obj, _Malformed):
        return path, obj.why
    items: Any = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for key, value in items:
        found = _first_malformed(value, (*path, key))
        if found is not None:
            return found
    return None


def unpackb(data: bytes, *, error: type[CoralError] = PolicyServerError) -> Any:
    """Inverse of :func:`packb`; also decodes ext-type and msgpack-numpy arrays.

    Raises ``error`` (the server passes :class:`ObservationError`) naming what does not decode:
    the bytes, or the key of an array whose layout is inconsistent.
    """
    try:
        out = msgpack.unpackb(data, object_hook=_decode_map, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise error(_not_msgpack(data, exc), field="message",
                    fix="Send msgpack-encoded dicts (openpi_client.msgpack_numpy.packb).") from exc
    bad = _first_malformed(out)
    if bad is not None:
        keys, why = bad
        inner = "".join(f"[{k!r}]" for k in keys[1:])
        where, field = (f"{keys[0]!r}{inner}", f"{keys[0]}{inner}") if keys else ("the message", "message")
        raise error(f"{where} is not a valid array: {why}", field=field,
                    fix="Encode arrays with openpi_client.msgpack_numpy.packb (or sim_eval.policy_server.packb).")
    return out


# ============================================================================ served policies
class ServedPolicy(Protocol):
    """What the server serves: ``infer(observation) -> {"actions": array, ...}``."""

    metadata: dict[str, Any]

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]: ...


class LocalLibraryResolver:
    """A :class:`manager.types.Resolver` over a folder of expert files, routed as the registry path routes.

    For a robot (or a LIBERO node) without a registry: the instruction in each file's
    header names its task, and a request's instruction goes through the same
    :class:`manager.router.InstructionRouter` a :class:`manager.resolver.RegistryResolver`
    builds over its catalog (exact after normalization, then embedding with the
    word-level check). When the router abstains, the base model runs, with the
    router's reason, as on the registry path.
    """

    def __init__(self, folder: str | Path, *, backbone_hash: str | None = None, router_options: Mapping[str, Any] | None = None) -> None:
        import hashlib

        from manager.format import inspect_expert, parse_header
        from manager.router import InstructionRouter, RouteResult

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ConfigError(f"{self.folder} is not a folder of expert files", field="experts_dir")
        self.index: dict[str, tuple[Path, str]] = {}
        spelled: list[str] = []
        for path in sorted(self.folder.glob("*.safetensors")):
            meta = inspect_expert(parse_header(path)).metadata
            if backbone_hash and meta.backbone_hash and meta.backbone_hash != backbone_hash:
                continue
            key = normalize_instruction(meta.task_instruction or "")
            if not key:
                continue  # no instruction: nothing could route to it
            if key in self.index:
                raise ConfigError(f"{path.name} and {self.index[key][0].name} both claim {meta.task_instruction!r}",
                                  field="experts_dir", fix="Keep one expert per instruction in the folder.")
            self.index[key] = (path, hashlib.sha256(path.read_bytes()).hexdigest())
            spelled.append(str(meta.task_instruction))
        self.router = InstructionRouter.from_instructions(spelled, **dict(router_options or {}))
        self.last_route: RouteResult | None = None

    def resolve(self, instruction: str) -> Resolution:
        t0 = time.perf_counter()
        route = self.router.route(instruction.strip())
        self.last_route = route
        timings = {"route": time.perf_counter() - t0}
        if route.instruction is None:  # the registry path's abstention, word for word
            closest = f" (closest: {route.candidate!r})" if route.candidate and route.candidate not in route.reason else ""
            return Resolution(None, "none", None, route.score, route.runner_up, route.runner_up_score,
                              reason=f"{route.reason}{closest}", timings=timings)
        path, sha = self.index[normalize_instruction(route.instruction)]
        return Resolution(path, route.method, route.instruction, route.score, route.runner_up, route.runner_up_score,
                          sha256=sha, reason=f"{route.reason}; {path.name} in {self.folder}", timings=timings)


# ============================================================================ observations
#: Every dtype a state may have: float32, and those float32 holds every value of exactly (numpy's "safe" cast),
#: so no state is ever rounded or reinterpreted. bool is not a number the policy was trained on.
STATE_DTYPES = "float32 (float16, int8, uint8, int16 and uint16 are taken too: float32 holds each of their values exactly)"


def _what(value: Any) -> str:
    """What a decoded msgpack value is, in the words an error message uses."""
    if value is None:
        return "nil"
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {list(value.shape)}"
    if isinstance(value, np.generic):
        return f"a numpy {value.dtype} scalar"
    if isinstance(value, bytes):
        return f"bytes ({_count(len(value), 'byte')})"
    if isinstance(value, dict):
        return f"a map of {_count(len(value), 'key')}"
    if isinstance(value, list):
        return f"a list of {_count(len(value), 'item')}"
    names = {bool: "a bool", str: "a str", int: "an int", float: "a float", msgpack.ExtType: "a msgpack ext value"}
    return names.get(type(value), f"a {type(value).__name__}")


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _keys(obs: Mapping[Any, Any]) -> str:
    return ", ".join(sorted(repr(k) for k in obs)) or "none"


def _short(text: str, limit: int = 80) -> str:
    return repr(text if len(text) <= limit else text[:limit] + "...")


def observation_instruction(obs: Mapping[Any, Any]) -> str:
    """The instruction of an observation: ``prompt`` (openpi) or ``language_instruction`` (the reference CORAL server).

    Either key may carry it; when both do they must be the same str, since acting on one and
    ignoring the other could run the wrong expert without anyone noticing.
    """
    found: dict[str, str] = {}
    for key in INSTRUCTION_KEYS:
        if key not in obs:
            continue
        value = obs[key]
        if not isinstance(value, str):
            fix = {bytes: f"Send it as a str (msgpack keeps bytes and str apart): {key}.decode('utf-8').",
                   np.ndarray: "Send a plain str, not a numpy array (str(arr.item()) for a one-element array)."}
            raise ObservationError(f"{key!r} is {_what(value)}; expected a non-empty str (the task's instruction)", field=key,
                                   fix=fix.get(type(value), f"Send the task's language instruction as a str under {key!r}."))
        if not value.strip():
            raise ObservationError(f"{key!r} is an empty str; expected the task's instruction", field=key,
                                   fix=f"Send the task's language instruction under {key!r}.")
        found[key] = value
    if not found:
        raise ObservationError(f"the observation has no instruction; expected 'prompt' (a non-empty str) or 'language_instruction' "
                               f"(keys present: {_keys(obs)})", field="prompt",
                               fix="Send the task's language instruction as observation['prompt'].")
    if len(set(found.values())) > 1:
        raise ObservationError(f"'prompt' ({_short(found['prompt'])}) and 'language_instruction' ({_short(found['language_instruction'])}) "
                               "disagree; expected one instruction", field="prompt",
                               fix="Send the instruction under one key, or the same str under both.")
    return next(iter(found.values()))


def _expected_state(dim: int | None) -> str:
    d = "D" if dim is None else str(dim)
    return f"a float32 array of shape [{d}] (or [B, {d}] for B observations at once)"


def _checked_state(key: str, value: Any, dim: int | None) -> np.ndarray:
    d = "D" if dim is None else str(dim)
    if not isinstance(value, np.ndarray):
        fix = ("Send np.asarray(state, np.float32): a msgpack list carries no dtype, and the server does not guess one."
               if isinstance(value, list) else "Send the state as a numpy float32 array (openpi_client.msgpack_numpy encodes it).")
        raise ObservationError(f"{key!r} is {_what(value)}; expected {_expected_state(dim)}", field=key, fix=fix)
    dt = value.dtype
    if dt.kind not in "fiu" or not np.can_cast(dt, np.float32, casting="safe"):
        raise ObservationError(f"{key!r} has dtype {dt}; expected {STATE_DTYPES}", field=key,
                               fix="Cast it on the client, where you can tell whether that loses anything: state.astype(np.float32).")
    if value.ndim not in (1, 2) or value.shape[-1] < 1 or (dim is not None and value.shape[-1] != dim) or (value.ndim == 2 and value.shape[0] < 1):
        raise ObservationError(f"{key!r} has shape {list(value.shape)}; expected [{d}] (or [B, {d}] with B >= 1)", field=key,
                               fix="Send the state vector the served policy was trained on (state_dim in the server's metadata).")
    state = value.astype(np.float32)  # exact for every dtype accepted above
    finite = np.isfinite(state)
    if not finite.all():
        bad = np.argwhere(~finite)
        where = ", ".join(f"{state[tuple(i)]} at {[int(x) for x in i]}" for i in bad[:3]) + (", ..." if len(bad) > 3 else "")
        raise ObservationError(f"{key!r} holds {_count(len(bad), 'non-finite value')} ({where}); expected finite numbers",
                               field=key, fix="Check the robot's sensors and the state's preprocessing: the policy never acts on NaN or inf.")
    return state


def observation_state(obs: Mapping[Any, Any], dim: int | None) -> np.ndarray:
    """The state of an observation as float32, ``[D]`` or ``[B, D]``; refused unless finite and of a lossless dtype.

    ``state`` and openpi's ``observation/state`` are the same field; when both are sent they must be equal.
    """
    present = [key for key in STATE_KEYS if key in obs]
    if not present:
        raise ObservationError(f"the observation has no state; expected 'state' (or 'observation/state'): {_expected_state(dim)} "
                               f"(keys present: {_keys(obs)})", field="state", fix="Send the state vector as observation['state'].")
    states = [_checked_state(key, obs[key], dim) for key in present]
    if len(states) == 2 and (states[0].shape != states[1].shape or not np.array_equal(states[0], states[1])):
        raise ObservationError("'state' and 'observation/state' disagree; expected one state", field="state",
                               fix="Send the state under one key, or the same array under both.")
    return states[0]


def check_observation(obs: Mapping[Any, Any], state_dim: int | None) -> tuple[str, np.ndarray]:
    """The instruction and the float32 state of an observation, or the :class:`ObservationError` it gets."""
    prompt = observation_instruction(obs)
    if os.path.exists(prompt):  # ExpertManager.activate would load a file that a client names
        raise ObservationError(f"'prompt' ({_short(prompt)}) names a file or folder on the server; expected an instruction",
                               field="prompt", fix="Send the task's language instruction; the server loads only the experts it routes to.")
    return prompt, observation_state(obs, state_dim)


class CoralPolicy:
    """Base model + :class:`manager.merge.ExpertManager`, routing each request by its ``prompt``.

    The merge happens only when the prompt changes (an episode keeps its
    instruction), so steady-state requests cost one forward pass.
    """

    def __init__(self, model: Any, *, backbone_hash: str, resolver: Any = None, name: str = "coral") -> None:
        from sim_eval.compat import expert_manager

        self.model = model
        self.backbone = backbone_hash
        self.manager = expert_manager(model, backbone_hash, resolver)
        self._prompt: str | None = None
        self._route: dict[str, Any] = {"expert_id": None, "expert_sha256": None, "route_method": "none"}
        cfg = getattr(model, "cfg", None)
        self.state_dim: int | None = getattr(cfg, "state_dim", None)
        self.metadata = {
            "protocol": PROTOCOL, "policy": name, "backbone_hash": backbone_hash, "routing": resolver is not None,
            "action_dim": getattr(cfg, "action_dim", None), "action_horizon": getattr(cfg, "chunk", None),
            "state_dim": self.state_dim,
        }

    @classmethod
    def from_files(
        cls, base_model: str | Path, *, registry: str | None = None, token: str | None = None,
        experts_dir: str | Path | None = None, cache_dir: str | Path | None = None,
    ) -> CoralPolicy:
        """The base checkpoint with a registry resolver (``registry``) or a local library (``experts_dir``).

        Both route with :class:`manager.router.InstructionRouter`; ``cache_dir`` holds downloaded
        experts and the router's catalog embeddings.
        """
        from sim_eval.compat import backbone_hash
        from sim_eval.policy import load_policy

        model = load_policy(base_model)
        h = backbone_hash(model)
        resolver: Any = None
        if experts_dir is not None:
            # Catalog embeddings persist where the registry path keeps them (<cache>/embeddings), so a restart embeds nothing.
            options = {"cache_dir": Path(cache_dir) / "embeddings"} if cache_dir else {}
            resolver = LocalLibraryResolver(experts_dir, backbone_hash=h, router_options=options)
        elif registry:
            from manager.cache import ExpertCache
            from manager.client import RegistryClient
            from manager.resolver import RegistryResolver

            resolver = RegistryResolver(RegistryClient(registry, token), ExpertCache(Path(cache_dir) if cache_dir else None),
                                        backbone_hash=h, progress=False, mark_active=False)
        return cls(model, backbone_hash=h, resolver=resolver, name=Path(base_model).name)

    def _activate(self, prompt: str) -> None:
        if prompt == self._prompt:
            return
        if self.manager.resolver is None:
            self._prompt = prompt
            return
        report = self.manager.activate(prompt)  # route, fetch, verify, restore the previous expert, merge
        res = report.resolution
        sha = report.sha256 or (res.sha256 if res is not None else None)
        if sha is None and report.path is not None and Path(report.path).is_file():
            import hashlib  # the identity we report must be the bytes that were merged

            sha = hashlib.sha256(Path(report.path).read_bytes()).hexdigest()
        self._route = {
            "expert_id": res.expert_id if res is not None else None,
            "expert_sha256": sha,
            "expert_name": report.expert,
            "route_method": report.method,
            "route_score": report.score,
            "route_reason": report.reason[:300],
        }
        self._prompt = prompt

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        # The whole observation is checked before routing, so a refused request never switches the merged expert.
        prompt, state = check_observation(observation, self.state_dim)
        t0 = time.perf_counter()
        self._activate(prompt)
        t1 = time.perf_counter()
        batched = state.ndim == 2  # our extension: [B, D] states -> [B, H, A] actions for lockstep rollouts
        with self.manager.inference():
            actions = np.asarray(self.model.act([prompt] * (len(state) if batched else 1), state if batched else state[None]))
        t2 = time.perf_counter()
        if not np.isfinite(actions).all():  # a robot must never receive NaN or inf, whatever produced them
            raise PolicyServerError("the policy produced non-finite actions for this observation; none were sent", field="actions",
                                    fix="The state is finite but far outside what the policy was trained on, or the checkpoint is broken: "
                                        "check the state's units and the model.")
        return {
            "actions": (actions if batched else actions[0]).astype(np.float32),
            **self._route,
            "policy_timing": {"route_ms": (t1 - t0) * 1e3, "infer_ms": (t2 - t1) * 1e3},
        }


# ============================================================================ server
log = logging.getLogger(__name__)


def error_frame(exc: BaseException) -> tuple[str, str]:
    """The text frame and the close reason a failed request gets: one line, never a traceback.

    A :class:`CoralError` says what was wrong and how to fix it; anything else is a bug of the
    served policy, named by its class and message (the server's log has the traceback).
    """
    if isinstance(exc, CoralError):
        text = f"{exc.__class__.__name__}: {exc.message}" + (f" (how to fix: {exc.fix})" if exc.fix else "")
        kind = "invalid observation" if isinstance(exc, ObservationError) else "policy error"
    else:
        text = f"{exc.__class__.__name__}: {exc} (an internal error of the policy server; its log has the traceback)"
        kind = "internal error"
    return " ".join(text.split()), f"{kind}; the message is in the previous frame"


def decode_request(message: bytes | str) -> dict[Any, Any]:
    """One WebSocket message as an observation dict, or the :class:`ObservationError` it gets."""
    if isinstance(message, str):
        raise ObservationError("a text frame is not a request; expected a binary frame holding one msgpack map", field="message")
    obs = unpackb(message, error=ObservationError)
    if not isinstance(obs, dict):
        raise ObservationError(f"the message is {_what(obs)}, not a msgpack map; expected a map with 'prompt' (str) and "
                               "'state' (a float32 array)", field="message")
    return obs


def _peer(ws: Any) -> str:
    addr = getattr(ws, "remote_address", None)
    return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else "a client"


class PolicyServer:
    """Serves a :class:`ServedPolicy` over WebSocket; one inference at a time (the merge is not re-entrant)."""

    def __init__(self, policy: ServedPolicy, host: str = "127.0.0.1", port: int = 8000) -> None:
        self.policy = policy
        self.host = host
        self.port = port
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future[None] | None = None
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self.requests = 0
        self.errors = 0

    async def _handler(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        await ws.send(packb(self.policy.metadata))
        loop = asyncio.get_running_loop()
        while True:
            try:
                message = await ws.recv()
            except ConnectionClosed:
                return
            try:
                obs = decode_request(message)
                reply = await loop.run_in_executor(self._executor, self.policy.infer, obs)
                self.requests += 1
                await ws.send(packb(reply))
            except ConnectionClosed:
                return
            except Exception as exc:  # openpi's convention: the error as a text frame, then close 1011
                self.errors += 1
                text, reason = error_frame(exc)
                if isinstance(exc, CoralError):
                    log.warning("refused a request from %s: %s", _peer(ws), text)
                else:
                    log.error("failed on a request from %s", _peer(ws), exc_info=exc)
                with contextlib.suppress(ConnectionClosed):
                    await ws.send(text)
                    await ws.close(code=1011, reason=reason)
                return

    async def serve(self, on_ready: Callable[[int], None] | None = None) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(self._handler, self.host, self.port, compression=None, max_size=None, ping_interval=None) as server:
            self.port = int(next(iter(server.sockets)).getsockname()[1])
            self._ready.set()
            if on_ready:
                on_ready(self.port)
            await self._stop

    def serve_forever(self, on_ready: Callable[[int], None] | None = None) -> None:
        asyncio.run(self.serve(on_ready))

    def start(self) -> PolicyServer:
        """Serve in a background thread (tests, notebooks); returns once the port is bound."""
        self._thread = threading.Thread(target=self.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(30):
            raise PolicyServerError(f"the policy server did not bind {self.host}:{self.port} within 30 s")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and not self._stop.done():
            self._loop.call_soon_threadsafe(self._stop.set_result, None)
        if self._thread is not None:
            self._thread.join(10)
        self._executor.shutdown(wait=False, cancel_futures=True)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ============================================================================ client
def check_url(url: str) -> str:
    parsed = urlparse(url)
    if parsed.scheme not in ("ws", "wss") or not parsed.hostname or parsed.port is None:
        raise ConfigError(f"{url!r} is not a policy-server address", field="policy_server", fix="Write it as ws://HOST:PORT.")
    return url


class PolicyClient:
    """openpi-compatible client: ``infer(obs) -> reply``; reconnects with backoff, every wait bounded.

    ``timeout``: seconds a reply may take; ``connect_timeout``: per connection try;
    ``retries``: reconnect tries after a dropped connection or refused connect
    (``backoff * 2**k`` s apart). A request is re-sent after a reconnect (inference
    has no side effect beyond routing, which the prompt repeats); an error the
    server reports is raised at once, never retried.
    """

    def __init__(self, url: str, *, timeout: float = 30.0, connect_timeout: float = 10.0, retries: int = 4, backoff: float = 0.25) -> None:
        self.url = check_url(url)
        self.timeout = timeout
        self.connect_timeout = connect_timeout
        self.retries = retries
        self.backoff = backoff
        self._ws: Any = None
        self.metadata: dict[str, Any] = {}
        self.reconnects = 0

    def connect(self) -> dict[str, Any]:
        """(Re)connect, with backoff; returns the server's metadata."""
        from websockets.sync.client import connect

        delay = self.backoff
        last_exc: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                ws = connect(self.url, open_timeout=self.connect_timeout, compression=None, max_size=None, ping_interval=None)
                first = ws.recv(timeout=self.timeout)
                if isinstance(first, str):
                    raise PolicyServerError(f"the policy server sent text instead of its metadata: {first[:200]}")
                meta = unpackb(first)
                self._ws, self.metadata = ws, dict(meta) if isinstance(meta, dict) else {"metadata": meta}
                return self.metadata
            except PolicyServerError:
                raise
            except Exception as exc:  # OSError, TimeoutError, websockets' InvalidHandshake / ConnectionClosed
                last_exc = exc
            if attempt < self.retries:
                time.sleep(delay)
                delay *= 2
        raise PolicyServerError(f"cannot reach the policy server at {self.url} after {self.retries + 1} tries ({last_exc.__class__.__name__}: {last_exc})",
                                field="policy_server")

    def close(self) -> None:
        if self._ws is not None:
            with contextlib.suppress(Exception):
                self._ws.close()
            self._ws = None

    def __enter__(self) -> PolicyClient:
        if self._ws is None:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def infer(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed, ConnectionClosedError

        data = packb(dict(observation))
        for attempt in range(self.retries + 1):
            if self._ws is None:
                self.connect()
            try:
                self._ws.send(data)
                reply = self._ws.recv(timeout=self.timeout)
            except TimeoutError as exc:
                self.close()  # a late reply must not be read as the next request's
                raise PolicyServerError(f"the policy server at {self.url} sent no reply within {self.timeout} s", field="policy_server",
                                        fix="Raise --policy-timeout, or check the server's load.") from exc
            except (ConnectionClosed, ConnectionClosedError, OSError) as exc:
                self.close()
                if attempt == self.retries:
                    raise PolicyServerError(f"the policy server at {self.url} dropped the connection ({exc})", field="policy_server") from exc
                self.reconnects += 1
                continue
            if isinstance(reply, str):  # the server's error (one line for ours; a traceback from openpi's)
                self.close()
                lines = reply.strip().splitlines() or [""]
                raise PolicyServerError(f"the policy server failed on this request: {lines[0] if len(lines) == 1 else lines[-1]}",
                                        field="observation", fix="Fix the observation as the server says, or read the server's log.")
            out = unpackb(reply)
            if not isinstance(out, dict) or "actions" not in out:
                raise PolicyServerError(f"the policy server replied without 'actions' (keys: {sorted(out) if isinstance(out, dict) else type(out).__name__})",
                                        field="actions", fix="Serve an openpi-style policy that returns {'actions': array}.")
            return out
        raise AssertionError("unreachable")


class ServerChunkPolicy:
    """:class:`sim_eval.rollout.ChunkPolicy` behind a policy server; remembers who acted.

    ``batch``: send lockstep episodes as one ``[B, D]`` state (our server's
    extension); off, one openpi request per observation (any server).
    ``extra``: constant keys added to every observation (openpi LIBERO servers
    want e.g. ``observation/image``).
    """

    def __init__(self, client: PolicyClient, *, batch: bool = False, state_key: str = "state",
                 adapt: Callable[[dict[str, np.ndarray]], dict[str, Any]] | None = None) -> None:
        self.client = client
        self.batch = batch
        self.state_key = state_key
        self.adapt = adapt
        self.experts: list[dict[str, Any]] = []  # the distinct (expert_id, sha256, method) the server reported

    def _note(self, reply: Mapping[str, Any]) -> None:
        who = {k: reply.get(k) for k in ("expert_id", "expert_sha256", "route_method", "route_score", "route_reason")}
        who["reports_identity"] = "expert_sha256" in reply
        if who not in self.experts:
            self.experts.append(who)

    def _obs(self, prompt: str, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        if self.adapt is not None:
            return {"prompt": prompt, **self.adapt(obs)}
        return {"prompt": prompt, self.state_key: np.asarray(obs["state"], dtype=np.float32)}

    def predict(self, instructions: Sequence[str], observations: Sequence[dict[str, np.ndarray]]) -> np.ndarray:
        if self.batch and len(set(instructions)) == 1 and self.adapt is None:
            reply = self.client.infer({"prompt": instructions[0], self.state_key: np.stack([o["state"] for o in observations]).astype(np.float32)})
            self._note(reply)
            return np.asarray(reply["actions"])
        chunks = []
        for prompt, obs in zip(instructions, observations, strict=True):
            reply = self.client.infer(self._obs(prompt, obs))
            self._note(reply)
            chunks.append(np.asarray(reply["actions"]))
        return np.stack(chunks)


@contextlib.contextmanager
def serving(policy: ServedPolicy, host: str = "127.0.0.1", port: int = 0) -> Iterator[PolicyServer]:
    """``with serving(policy) as server: PolicyClient(server.url)...``"""
    server = PolicyServer(policy, host, port).start()
    try:
        yield server
    finally:
        server.stop()


# ============================================================================ evaluation through a server
@dataclass
class ServerEvalConfig:
    """``coral-eval run --policy-server ws://HOST:PORT``: the server's policy, this process's simulator.

    ``experts``: registry ids to post for (each must be what the server runs for
    its instruction, when the server says); ``None``: every task of ``tasks`` (all
    of the suite's by default), posted for the expert the server reports.
    ``lockstep``: episodes rolled out together (one env each, alive at once).
    """

    suite: str
    server: str
    experts: list[int] | None = None
    tasks: list[str] | None = None
    episodes: int = 20
    seed: int = 0
    execute: int = 4
    registry: str = "http://127.0.0.1:8000"
    token: str | None = None
    results: Path | None = None
    outbox: Path | None = None
    timeout: float = 60.0
    lockstep: int = 8
    env_options: dict[str, Any] | None = None  # passed to suite.make_env (LIBERO: cameras, max_steps)
    post_attempts: int = 5
    post_backoff: float = 1.0
    client_retries: int = 1
    log: Callable[[str], None] | None = None

    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.episodes)]


def _identity(policy: ServerChunkPolicy) -> dict[str, Any] | None:
    if len(policy.experts) != 1:
        return None
    return policy.experts[0]


def run_server_job(config: ServerEvalConfig) -> Any:
    """Roll out the suite's tasks against a policy server and post each complete result; returns a ``JobReport``."""
    from sim_eval.delivery import deliver, registry_client
    from sim_eval.jobs import EvalConfig
    from sim_eval.outbox import Outbox
    from sim_eval.results import ExpertOutcome, JobReport, TaskResult, build_payload
    from sim_eval.rollout import rollout
    from sim_eval.suites import find_task, get_suite

    if config.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {config.episodes}", field="episodes")
    log = config.log or (lambda msg: print(msg, flush=True))
    started = time.perf_counter()
    suite = get_suite(config.suite)
    client = PolicyClient(config.server, timeout=config.timeout)
    meta = client.connect()
    registry = registry_client(config.registry, config.token, retries=config.client_retries)
    plan: list[tuple[dict[str, Any] | None, Any]] = []
    if config.experts:
        for expert_id in config.experts:
            named = dict(registry.get_expert(expert_id))
            plan.append((named, find_task(suite, named["task_instruction"])))
    else:
        plan = [(None, find_task(suite, t)) for t in (config.tasks or [t.name for t in suite.tasks()])]
    seeds = config.seeds()
    sim_version = str(getattr(suite, "simulator_version", "") or "")
    report = JobReport(config={
        "suite": suite.name, "suite_version": suite.version, "policy_server": config.server, "server_metadata": _plain(meta),
        "episodes": config.episodes, "seeds": seeds, "registry": config.registry, "execute": config.execute,
    })
    post_cfg = EvalConfig(registry=config.registry, post_attempts=config.post_attempts, post_backoff=config.post_backoff)
    outbox = Outbox(config.outbox)
    batch = meta.get("protocol") == PROTOCOL and not getattr(suite, "needs_images", False)
    try:
        for expert, info in plan:
            outcome = ExpertOutcome(expert_id=int(expert["id"]) if expert else -1, instruction=info.instruction, task=info.name)
            report.experts.append(outcome)
            policy = ServerChunkPolicy(client, batch=batch, adapt=getattr(suite, "server_observation", None))
            try:
                log(f"{info.name}: {config.episodes} episodes through {config.server} ...")
                episodes = []
                for i in range(0, len(seeds), max(1, config.lockstep)):
                    episodes.extend(rollout(suite, info.name, seeds[i : i + config.lockstep], policy, execute=config.execute,
                                            env_options=config.env_options))
                outcome.result = TaskResult.from_episodes(info.name, episodes)
            except (CoralError, RuntimeError) as exc:
                outcome.status, outcome.message = "failed", f"{exc.__class__.__name__}: {exc}"
                log(f"{info.name}: {outcome.message}")
                continue
            who = _identity(policy)
            outcome.routing = {"method": "policy-server", "server": config.server, "reported": policy.experts[:4]}
            if who is None:
                outcome.status, outcome.message = "failed", f"the server switched experts within the task: {policy.experts[:4]}"
                continue
            reported_sha = who.get("expert_sha256")
            if expert is None:
                if reported_sha is None:
                    outcome.status = "skipped"
                    outcome.message = "the server reports no expert for this instruction (base model, or it does not say); name --expert ID to post"
                    log(f"{info.name}: {outcome.result.successes}/{outcome.result.episodes}, {outcome.message}")
                    continue
                if who.get("expert_id") is not None:
                    found = [dict(registry.get_expert(int(who["expert_id"])))]
                else:
                    found = [dict(e) for e in registry.find_by_sha256(str(reported_sha))]
                expert = found[0] if found else None
                if expert is None or expert.get("sha256") != reported_sha:
                    outcome.status, outcome.message = "failed", f"the registry holds no expert with the reported sha256 {reported_sha}"
                    continue
                outcome.expert_id = int(expert["id"])
            elif reported_sha is not None and reported_sha != expert["sha256"]:
                outcome.status = "failed"
                outcome.message = f"the server ran expert {reported_sha[:12]} for this instruction, not expert {expert['id']} ({expert['sha256'][:12]}); nothing posted"
                log(f"{info.name}: {outcome.message}")
                continue
            elif reported_sha is None and who.get("reports_identity"):
                outcome.status = "failed"
                outcome.message = (f"the server ran no expert (the base model) for this instruction, not expert {expert['id']}"
                                   f" (its router: {who.get('route_reason') or who.get('route_method')}); nothing posted")
                log(f"{info.name}: {outcome.message}")
                continue
            elif reported_sha is None:
                outcome.routing["note"] = "the server did not report its expert; posted for the named one"
            payload = build_payload(suite=suite, task=info, result=outcome.result, expert=expert, base=None,
                                    routing=outcome.routing, execute=config.execute, backbone=str(meta.get("backbone_hash") or expert.get("backbone_hash") or ""))
            if sim_version:
                payload["simulator_version"] = sim_version
                payload["details"].pop("mujoco_version", None)
                payload["details"]["simulator_version"] = sim_version
            payload["details"]["policy_server"] = {"url": config.server, "protocol": meta.get("protocol"), "policy": meta.get("policy")}
            outcome.payload = payload
            deliver(registry, post_cfg, outbox, outcome, log)
    finally:
        client.close()
    report.seconds = time.perf_counter() - started
    if config.results:
        import json

        from manager.format import atomic_write

        atomic_write(config.results, json.dumps(report.to_dict(), indent=2, default=str).encode())
    return report


def _plain(meta: Mapping[str, Any]) -> dict[str, Any]:
    return {str(k): (v if isinstance(v, str | int | float | bool) or v is None else str(v)) for k, v in meta.items()}
