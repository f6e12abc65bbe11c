"""``coral serve`` as a subprocess on a free loopback port: starting it, waiting until it answers, stopping it.

The tests' live registry starts and stops its server with the same helpers.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

from manager.errors import ConfigError, RegistryUnavailableError


def free_port() -> int:
    """A loopback port free now (for a server started next)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until_healthy(
    proc: subprocess.Popen[bytes], health_url: str, timeout: float, *, poll: float = 0.2
) -> str | None:
    """Poll ``health_url`` until it answers 200, then None; else why not (``proc`` exited, or ``timeout`` passed).

    The caller says what failed to start and cleans up, as the error it raises is its own.
    """
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return f"coral serve exited with {proc.returncode}"
        try:
            if httpx.get(health_url, timeout=1.0).status_code == 200:
                return None
        except httpx.HTTPError:
            pass
        time.sleep(poll)
    return f"coral serve did not answer {health_url} within {timeout:g}s"


def stop_server(proc: subprocess.Popen[bytes] | None) -> None:
    """SIGTERM (a clean shutdown), SIGKILL if it has not exited within 15 s; nothing if it is not running."""
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


class LocalRegistry:
    """``coral serve`` as a subprocess on a free loopback port, with its data in ``data_dir``."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = data_dir / "server.log"

    def _env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CORAL_")}
        env["CORAL_DATA_DIR"] = str(self.data_dir)
        env.setdefault("OMP_NUM_THREADS", "1")
        return env

    def start(self, timeout: float = 90.0) -> LocalRegistry:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "registry.cli",
                    "serve",
                    "--host",
                    "127.0.0.1",
                    "--port",
                    str(self.port),
                    "--data-dir",
                    str(self.data_dir),
                ],
                env=self._env(),
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        why = wait_until_healthy(self.proc, self.url + "/healthz", timeout)
        if why is None:
            return self
        self.stop()
        raise RegistryUnavailableError(f"{why}; see {self.log_path}")

    def token(self, scope: str = "admin") -> str:
        res = subprocess.run(
            [
                sys.executable,
                "-m",
                "registry.cli",
                "token",
                "create",
                "--name",
                f"demo-{uuid.uuid4().hex[:8]}",
                "--scope",
                scope,
                "--data-dir",
                str(self.data_dir),
            ],
            env=self._env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        if res.returncode != 0:
            raise ConfigError(f"coral token create failed: {res.stderr.strip()[-500:]}", field="token")
        return res.stdout.strip().splitlines()[-1].strip()

    def stop(self) -> None:
        stop_server(self.proc)
        self.proc = None
