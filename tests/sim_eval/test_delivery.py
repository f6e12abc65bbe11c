"""Evaluation posts run under one retry policy (the post settings'), then go to the outbox."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from manager.errors import RegistryUnavailableError
from sim_eval.delivery import deliver, post_with_retries, registry_client
from sim_eval.outbox import Outbox
from sim_eval.results import ExpertOutcome, TaskResult


@dataclass
class PostSettings:
    registry: str
    post_attempts: int
    post_backoff: float


class Unavailable:
    """A registry that answers every POST 503 with ``Retry-After: 0`` and counts them."""

    def __init__(self) -> None:
        self.posts = 0
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                owner.posts += 1
                self.rfile.read(int(self.headers.get("Content-Length", 0)))
                self.send_response(503)
                self.send_header("Retry-After", "0")
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)


@pytest.fixture
def unavailable() -> Iterator[Unavailable]:
    reg = Unavailable()
    reg.thread.start()
    try:
        yield reg
    finally:
        reg.server.shutdown()
        reg.server.server_close()


def test_a_post_is_tried_attempts_times_not_attempts_times_the_clients_retries(unavailable: Unavailable) -> None:
    client = registry_client(unavailable.url, "t", retries=2)  # the job's client: its own retries, for reads
    with pytest.raises(RegistryUnavailableError):
        post_with_retries(client, 1, {"job_id": "j"}, attempts=3, backoff=0.01)
    assert unavailable.posts == 3
    client.close()


def test_a_result_the_registry_cannot_take_waits_in_the_outbox(unavailable: Unavailable, tmp_path: Path) -> None:
    client = registry_client(unavailable.url, "t", retries=1)
    config = PostSettings(registry=unavailable.url, post_attempts=2, post_backoff=0.01)
    outbox = Outbox(tmp_path / "outbox.jsonl")
    outcome = ExpertOutcome(expert_id=7, instruction="open the drawer", task="open_drawer")
    outcome.payload = {"job_id": "job-7", "episodes": 1}
    outcome.result = TaskResult(task="open_drawer", episodes=1, successes=1, seeds=[0], outcomes=[True], steps=[9])
    logged: list[str] = []
    deliver(client, config, outbox, outcome, logged.append)
    client.close()
    assert outcome.status == "queued" and unavailable.posts == 2
    (entry,) = outbox.entries()
    assert entry["expert_id"] == 7 and entry["payload"]["job_id"] == "job-7" and entry["registry"] == unavailable.url
    assert "coral-eval flush" in logged[-1]
