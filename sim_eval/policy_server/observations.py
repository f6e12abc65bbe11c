"""What a request must hold, checked before anything runs: the instruction and the state.

A field of the wrong type, dtype or shape, or a non-finite state, is an
:class:`ObservationError` naming the field and what was expected.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from manager.errors import CoralError
from sim_eval.policy_server.codec import describe, plural

STATE_KEYS = ("state", "observation/state")
INSTRUCTION_KEYS = ("prompt", "language_instruction")


class ObservationError(CoralError, ValueError):
    """A request the server cannot act on: not one msgpack map, or a field of the wrong type, dtype, shape or value.

    ``field`` names the observation key at fault (``message`` when the bytes themselves are).
    """

    code = "invalid_observation"
    default_fix = (
        "Send one binary frame per request holding a msgpack map, as openpi_client.msgpack_numpy.packb writes it: "
        "'prompt' (str) and 'state' (a float32 numpy array)."
    )


#: Every dtype a state may have: float32, and those float32 holds every value of exactly (numpy's "safe" cast),
#: so no state is ever rounded or reinterpreted. bool is not a number the policy was trained on.
STATE_DTYPES = (
    "float32 (float16, int8, uint8, int16 and uint16 are taken too: float32 holds each of their values exactly)"
)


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
            fix = {
                bytes: f"Send it as a str (msgpack keeps bytes and str apart): {key}.decode('utf-8').",
                np.ndarray: "Send a plain str, not a numpy array (str(arr.item()) for a one-element array).",
            }
            raise ObservationError(
                f"{key!r} is {describe(value)}; expected a non-empty str (the task's instruction)",
                field=key,
                fix=fix.get(type(value), f"Send the task's language instruction as a str under {key!r}."),
            )
        if not value.strip():
            raise ObservationError(
                f"{key!r} is an empty str; expected the task's instruction",
                field=key,
                fix=f"Send the task's language instruction under {key!r}.",
            )
        found[key] = value
    if not found:
        raise ObservationError(
            f"the observation has no instruction; expected 'prompt' (a non-empty str) or 'language_instruction' "
            f"(keys present: {_keys(obs)})",
            field="prompt",
            fix="Send the task's language instruction as observation['prompt'].",
        )
    if len(set(found.values())) > 1:
        raise ObservationError(
            f"'prompt' ({_short(found['prompt'])}) and "
            f"'language_instruction' ({_short(found['language_instruction'])}) "
            "disagree; expected one instruction",
            field="prompt",
            fix="Send the instruction under one key, or the same str under both.",
        )
    return next(iter(found.values()))


def _expected_state(dim: int | None) -> str:
    d = "D" if dim is None else str(dim)
    return f"a float32 array of shape [{d}] (or [B, {d}] for B observations at once)"


def _checked_state(key: str, value: Any, dim: int | None) -> np.ndarray:
    d = "D" if dim is None else str(dim)
    if not isinstance(value, np.ndarray):
        fix = (
            "Send np.asarray(state, np.float32): a msgpack list carries no dtype, and the server does not guess one."
            if isinstance(value, list)
            else "Send the state as a numpy float32 array (openpi_client.msgpack_numpy encodes it)."
        )
        raise ObservationError(f"{key!r} is {describe(value)}; expected {_expected_state(dim)}", field=key, fix=fix)
    dt = value.dtype
    if dt.kind not in "fiu" or not np.can_cast(dt, np.float32, casting="safe"):
        raise ObservationError(
            f"{key!r} has dtype {dt}; expected {STATE_DTYPES}",
            field=key,
            fix="Cast it on the client, where you can tell whether that loses anything: state.astype(np.float32).",
        )
    if (
        value.ndim not in (1, 2)
        or value.shape[-1] < 1
        or (dim is not None and value.shape[-1] != dim)
        or (value.ndim == 2 and value.shape[0] < 1)
    ):
        raise ObservationError(
            f"{key!r} has shape {list(value.shape)}; expected [{d}] (or [B, {d}] with B >= 1)",
            field=key,
            fix="Send the state vector the served policy was trained on (state_dim in the server's metadata).",
        )
    state = value.astype(np.float32)  # exact for every dtype accepted above
    finite = np.isfinite(state)
    if not finite.all():
        bad = np.argwhere(~finite)
        where = ", ".join(f"{state[tuple(i)]} at {[int(x) for x in i]}" for i in bad[:3]) + (
            ", ..." if len(bad) > 3 else ""
        )
        raise ObservationError(
            f"{key!r} holds {plural(len(bad), 'non-finite value')} ({where}); expected finite numbers",
            field=key,
            fix="Check the robot's sensors and the state's preprocessing: the policy never acts on NaN or inf.",
        )
    return state


def observation_state(obs: Mapping[Any, Any], dim: int | None) -> np.ndarray:
    """The state of an observation as float32, ``[D]`` or ``[B, D]``; refused unless finite and of a lossless dtype.

    ``state`` and openpi's ``observation/state`` are the same field; when both are sent they must be equal.
    """
    present = [key for key in STATE_KEYS if key in obs]
    if not present:
        raise ObservationError(
            f"the observation has no state; expected 'state' (or 'observation/state'): {_expected_state(dim)} "
            f"(keys present: {_keys(obs)})",
            field="state",
            fix="Send the state vector as observation['state'].",
        )
    states = [_checked_state(key, obs[key], dim) for key in present]
    if len(states) == 2 and (states[0].shape != states[1].shape or not np.array_equal(states[0], states[1])):
        raise ObservationError(
            "'state' and 'observation/state' disagree; expected one state",
            field="state",
            fix="Send the state under one key, or the same array under both.",
        )
    return states[0]


def check_observation(obs: Mapping[Any, Any], state_dim: int | None) -> tuple[str, np.ndarray]:
    """The instruction and the float32 state of an observation, or the :class:`ObservationError` it gets."""
    prompt = observation_instruction(obs)
    if os.path.exists(prompt):  # ExpertManager.activate would load a file that a client names
        raise ObservationError(
            f"'prompt' ({_short(prompt)}) names a file or folder on the server; expected an instruction",
            field="prompt",
            fix="Send the task's language instruction; the server loads only the experts it routes to.",
        )
    return prompt, observation_state(obs, state_dim)
