"""The client side: :class:`PolicyClient` (one connection, reconnects) and
:class:`ServerChunkPolicy` (a rollout policy whose actions come from a server).
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any
from urllib.parse import urlparse

import numpy as np

from manager.errors import ConfigError, PolicyServerError
from manager.retry import RetryPolicy, TryAgain
from sim_eval.policy_server.codec import packb, unpackb


def check_url(url: str) -> str:
    parsed = urlparse(url)
    if parsed.scheme not in ("ws", "wss") or not parsed.hostname or parsed.port is None:
        raise ConfigError(
            f"{url!r} is not a policy-server address", field="policy_server", fix="Write it as ws://HOST:PORT."
        )
    return url


class PolicyClient:
    """openpi-compatible client: ``infer(obs) -> reply``; reconnects with backoff, every wait bounded.

    ``timeout``: seconds a reply may take; ``connect_timeout``: per connection try;
    ``retries``: reconnect tries after a dropped connection or refused connect
    (``backoff * 2**k`` s apart). A request is re-sent after a reconnect (inference
    has no side effect beyond routing, which the prompt repeats); an error the
    server reports is raised at once, never retried.
    """

    def __init__(
        self, url: str, *, timeout: float = 30.0, connect_timeout: float = 10.0, retries: int = 4, backoff: float = 0.25
    ) -> None:
        self.url = check_url(url)
        self.timeout = timeout
        self.connect_timeout = connect_timeout
        self.retries = retries
        self.backoff = backoff
        self._ws: Any = None
        self.metadata: dict[str, Any] = {}
        self.reconnects = 0

    def connect(self) -> dict[str, Any]:
        """(Re)connect under the one retry policy (backoff with jitter); returns the server's metadata."""
        policy = RetryPolicy(retries=self.retries, backoff=self.backoff, max_attempts=self.retries + 1)
        return policy.call(self._connect_once)

    def _connect_once(self, attempt: int) -> dict[str, Any]:
        from websockets.sync.client import connect

        try:
            ws = connect(
                self.url, open_timeout=self.connect_timeout, compression=None, max_size=None, ping_interval=None
            )
            first = ws.recv(timeout=self.timeout)
            if isinstance(first, str):
                raise PolicyServerError(f"the policy server sent text instead of its metadata: {first[:200]}")
            meta = unpackb(first)
        except PolicyServerError:
            raise
        except Exception as exc:  # OSError, TimeoutError, websockets' InvalidHandshake / ConnectionClosed
            raise TryAgain(str(exc), final=functools.partial(self._unreachable, exc)) from exc
        self._ws, self.metadata = ws, dict(meta) if isinstance(meta, dict) else {"metadata": meta}
        return self.metadata

    def _unreachable(self, exc: Exception) -> PolicyServerError:
        return PolicyServerError(
            f"cannot reach the policy server at {self.url} after {self.retries + 1} tries "
            f"({exc.__class__.__name__}: {exc})",
            field="policy_server",
        )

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
                raise PolicyServerError(
                    f"the policy server at {self.url} sent no reply within {self.timeout} s",
                    field="policy_server",
                    fix="Raise --policy-timeout, or check the server's load.",
                ) from exc
            except (ConnectionClosed, ConnectionClosedError, OSError) as exc:
                self.close()
                if attempt == self.retries:
                    raise PolicyServerError(
                        f"the policy server at {self.url} dropped the connection ({exc})", field="policy_server"
                    ) from exc
                self.reconnects += 1
                continue
            if isinstance(reply, str):  # the server's error (one line for ours; a traceback from openpi's)
                self.close()
                lines = reply.strip().splitlines() or [""]
                raise PolicyServerError(
                    f"the policy server failed on this request: {lines[0] if len(lines) == 1 else lines[-1]}",
                    field="observation",
                    fix="Fix the observation as the server says, or read the server's log.",
                )
            out = unpackb(reply)
            if not isinstance(out, dict) or "actions" not in out:
                raise PolicyServerError(
                    "the policy server replied without 'actions' "
                    f"(keys: {sorted(out) if isinstance(out, dict) else type(out).__name__})",
                    field="actions",
                    fix="Serve an openpi-style policy that returns {'actions': array}.",
                )
            return out
        raise AssertionError("unreachable")


class ServerChunkPolicy:
    """:class:`sim_eval.rollout.ChunkPolicy` behind a policy server; remembers who acted.

    ``batch``: send lockstep episodes as one ``[B, D]`` state (our server's
    extension); off, one openpi request per observation (any server).
    ``extra``: constant keys added to every observation (openpi LIBERO servers
    want e.g. ``observation/image``).
    """

    def __init__(
        self,
        client: PolicyClient,
        *,
        batch: bool = False,
        state_key: str = "state",
        adapt: Callable[[dict[str, np.ndarray]], dict[str, Any]] | None = None,
    ) -> None:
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
            reply = self.client.infer(
                {
                    "prompt": instructions[0],
                    self.state_key: np.stack([o["state"] for o in observations]).astype(np.float32),
                }
            )
            self._note(reply)
            return np.asarray(reply["actions"])
        chunks = []
        for prompt, obs in zip(instructions, observations, strict=True):
            reply = self.client.infer(self._obs(prompt, obs))
            self._note(reply)
            chunks.append(np.asarray(reply["actions"]))
        return np.stack(chunks)
