"""The WebSocket server: metadata on connect, one reply per observation, errors as a text frame
then close 1011.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
from collections.abc import Callable, Iterator
from typing import Any

from manager.errors import CoralError, PolicyServerError
from sim_eval.policy_server.codec import describe, packb, unpackb
from sim_eval.policy_server.observations import ObservationError
from sim_eval.policy_server.policy import ServedPolicy

log = logging.getLogger("sim_eval.policy_server")  # one logger for the package, as users configure it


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
        raise ObservationError(
            "a text frame is not a request; expected a binary frame holding one msgpack map", field="message"
        )
    obs = unpackb(message, error=ObservationError)
    if not isinstance(obs, dict):
        raise ObservationError(
            f"the message is {describe(obs)}, not a msgpack map; expected a map with 'prompt' (str) and "
            "'state' (a float32 array)",
            field="message",
        )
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
        async with serve(
            self._handler, self.host, self.port, compression=None, max_size=None, ping_interval=None
        ) as server:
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


@contextlib.contextmanager
def serving(policy: ServedPolicy, host: str = "127.0.0.1", port: int = 0) -> Iterator[PolicyServer]:
    """``with serving(policy) as server: PolicyClient(server.url)...``"""
    server = PolicyServer(policy, host, port).start()
    try:
        yield server
    finally:
        server.stop()
