"""A real registry: `coral serve` in a subprocess on a free loopback port.

Tests talk to it over HTTP exactly as robots and training runs do. It can be
stopped, restarted on the same data (same port) and killed with SIGKILL.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path
from types import TracebackType
from typing import Self

from sim_eval.demo.local_registry import free_port as free_port
from sim_eval.demo.local_registry import stop_server, wait_until_healthy

REPO = Path(__file__).resolve().parents[2]
CORAL = [sys.executable, "-m", "registry.cli"]
POSTGRES_ADMIN_URL = os.environ.get("CORAL_TEST_DATABASE_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def read_until_closed(sock: socket.socket) -> bytes:
    """Everything the server sends on ``sock`` until it closes it (or resets it, or goes quiet past the timeout)."""
    chunks = []
    while True:
        try:
            data = sock.recv(65536)
        except (ConnectionResetError, TimeoutError):
            break
        if not data:
            break
        chunks.append(data)
    return b"".join(chunks)


def base_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CORAL_")}
    env.update({"PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"})
    env.update(extra)
    return env


def postgres_available() -> bool:
    try:
        import psycopg

        with psycopg.connect(_libpq_url(POSTGRES_ADMIN_URL), connect_timeout=2):
            return True
    except Exception:
        return False


def _libpq_url(url: str) -> str:
    return url.replace("postgresql+psycopg://", "postgresql://")


class TempPostgresDatabase:
    """A fresh database on the local server, dropped afterwards."""

    def __init__(self) -> None:
        self.name = f"coral_test_{uuid.uuid4().hex[:12]}"
        head, _, _ = POSTGRES_ADMIN_URL.rpartition("/")
        self.url = f"{head}/{self.name}"

    def __enter__(self) -> str:
        import psycopg

        with psycopg.connect(_libpq_url(POSTGRES_ADMIN_URL), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{self.name}"')
        return self.url

    def __exit__(self, *exc: object) -> None:
        import psycopg

        with psycopg.connect(_libpq_url(POSTGRES_ADMIN_URL), autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)')


class LiveRegistry:
    """``with LiveRegistry(tmp_path) as reg: httpx.get(reg.url + "/healthz")``."""

    def __init__(
        self,
        data_dir: Path,
        *,
        database_url: str | None = None,
        env: dict[str, str] | None = None,
        workers: int = 1,
    ) -> None:
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.api = f"{self.url}/api/v1"
        self.extra_env = dict(env or {})
        self.workers = workers
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = self.data_dir / f"server-{self.port}.log"

    # ------------------------------------------------------------------ lifecycle
    def env(self) -> dict[str, str]:
        extra = {"CORAL_DATA_DIR": str(self.data_dir), **self.extra_env}
        if self.database_url:
            extra["CORAL_DATABASE_URL"] = self.database_url
        return base_env(**extra)

    def command(self) -> list[str]:
        """The ``coral serve`` command line (subclasses put a wrapper in front of it)."""
        cmd = [*CORAL, "serve", "--host", "127.0.0.1", "--port", str(self.port), "--data-dir", str(self.data_dir)]
        if self.workers != 1:
            cmd += ["--workers", str(self.workers)]
        return cmd

    def start(self, timeout: float = 60.0) -> Self:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(self.command(), env=self.env(), stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        why = wait_until_healthy(self.proc, f"{self.url}/healthz", timeout, poll=0.1)
        if why is None:
            return self
        self.kill()
        raise RuntimeError(f"{why}:\n{self.log()}")

    def stop(self) -> None:
        stop_server(self.proc)
        self.proc = None

    def kill(self) -> None:
        """SIGKILL: no shutdown hooks, as in a power cut."""
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.proc = None

    def restart(self) -> Self:
        self.stop()
        return self.start()

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-8000:]
        except OSError:
            return ""

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    # ------------------------------------------------------------------ helpers
    def cli(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        """Run `coral ARGS --data-dir DIR` against this registry's data (the server's machine)."""
        res = subprocess.run(
            [*CORAL, *args, "--data-dir", str(self.data_dir)],
            env=self.env(),
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=120,
        )
        if check and res.returncode != 0:
            raise RuntimeError(f"coral {' '.join(args)} failed ({res.returncode}):\n{res.stdout}\n{res.stderr}")
        return res

    def token(self, scope: str = "write", name: str | None = None) -> str:
        name = name or f"{scope}-{uuid.uuid4().hex[:8]}"
        out = self.cli("token", "create", "--name", name, "--scope", scope).stdout
        return out.strip().splitlines()[-1].strip()

    def headers(self, token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}
