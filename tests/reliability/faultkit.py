"""Fault injection for the fault suite and ``benchmarks/faults.py``: real faults, on loopback only.

* :class:`Tmpfs`: a small tmpfs mounted where the registry (or a robot's cache) keeps its data, and
  :meth:`Tmpfs.fill` to make it really full (root only; ``mount -t tmpfs``).
* :class:`FiuRegistry`: ``coral serve`` under Debian's ``fiu-run -x`` (libfiu's POSIX preload), so
  ``fiu-ctrl`` can make the server's own ``fsync``/``fdatasync`` fail with EIO, or SQLite's
  ``pwrite`` with ENOSPC/EROFS, while it runs (``apt-get install fiu-utils``). Write(2) itself is
  left alone: the event loop writes sockets with it.
* :class:`PgCluster`: a throwaway PostgreSQL cluster (``initdb`` + ``pg_ctl`` as the ``postgres``
  user, on its own port and socket folder) that can be stopped and restarted at will; the shared
  local server other tests use is never touched.
* :class:`TcpFaultProxy`: a loopback TCP proxy (asyncio) that resets, stalls or truncates a
  connection after a number of bytes in either direction.
* :class:`S3FaultProxy`: a loopback HTTP proxy in front of moto's S3 server that answers chosen
  requests with a 5xx, delays them, cuts them, or acknowledges an ``UploadPart`` without
  forwarding it (a part the store lost).
* :func:`audit`: what a registry's data holds once it is quiet: rows, missing or damaged blobs,
  orphan blobs, temp files, upload intents, unfinished S3 multipart uploads.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.support.server import LiveRegistry, free_port

# --------------------------------------------------------------------------- capabilities


def is_root() -> bool:
    return os.geteuid() == 0


def can_mount_tmpfs() -> bool:
    if not is_root() or shutil.which("mount") is None:
        return False
    probe = Path(tempfile.mkdtemp(prefix="coral-tmpfs-probe-"))
    try:
        ok = (
            subprocess.run(
                ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(probe)], capture_output=True
            ).returncode
            == 0
        )
        if ok:
            subprocess.run(["umount", str(probe)], capture_output=True)
        return ok
    finally:
        with contextlib.suppress(OSError):
            probe.rmdir()


def fiu_available() -> bool:
    return (
        shutil.which("fiu-run") is not None
        and shutil.which("fiu-ctrl") is not None
        and Path("/usr/lib/fiu/fiu_posix_preload.so").exists()
    )


def pg_bin() -> Path | None:
    for candidate in sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True):
        if (candidate / "pg_ctl").exists() and (candidate / "initdb").exists():
            return candidate
    return None


def pg_cluster_available() -> bool:
    return pg_bin() is not None and is_root() and shutil.which("runuser") is not None


# --------------------------------------------------------------------------- tmpfs


class Tmpfs:
    """``with Tmpfs(path, "40m") as fs: ...``: a tmpfs of that size at ``path`` (created), unmounted after."""

    def __init__(self, path: Path, size: str) -> None:
        self.path = Path(path)
        self.size = size
        self.fillers: list[Path] = []

    def __enter__(self) -> Tmpfs:
        self.path.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={self.size},mode=0755", "tmpfs", str(self.path)], check=True
        )
        return self

    def __exit__(self, *exc: object) -> None:
        for _ in range(20):
            if subprocess.run(["umount", str(self.path)], capture_output=True).returncode == 0:
                return
            time.sleep(0.25)
        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)

    def free(self) -> int:
        return shutil.disk_usage(self.path).free

    def fill(self, leave: int = 0) -> int:
        """Write a filler file until at most ``leave`` bytes are free; returns the bytes written."""
        filler = self.path / f".filler-{uuid.uuid4().hex[:8]}"
        self.fillers.append(filler)
        written = 0
        block = b"\0" * (1 << 20)
        with open(filler, "wb", buffering=0) as fh:
            while True:
                room = self.free() - leave
                if room <= 0:
                    break
                try:
                    written += fh.write(block[: min(len(block), room)])
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
        return written

    def release(self) -> None:
        for f in self.fillers:
            with contextlib.suppress(FileNotFoundError):
                f.unlink()
        self.fillers.clear()


# --------------------------------------------------------------------------- registries


class FaultyRegistry(LiveRegistry):
    """:class:`LiveRegistry` with a command in front of ``coral serve`` (``fiu-run -x``) and ``CORAL_*`` extras."""

    def __init__(
        self, data_dir: Path, *, prefix: list[str] | None = None, log_dir: Path | None = None, **kwargs: Any
    ) -> None:
        super().__init__(data_dir, **kwargs)
        self.prefix = list(prefix or [])
        # Off the data dir: a test may fill that disk, and the log must still be written.
        folder = Path(log_dir) if log_dir is not None else self.data_dir.parent
        folder.mkdir(parents=True, exist_ok=True)
        self.log_path = folder / f"server-{self.port}.log"

    def command(self) -> list[str]:
        return [*self.prefix, *super().command()]


class FiuRegistry(FaultyRegistry):
    """``coral serve`` under ``fiu-run -x``; :meth:`fail` / :meth:`heal` switch libfiu failure points."""

    #: SQLite writes pages with pwrite(2) and syncs with fdatasync(2); blobs are fsynced with fsync(2).
    POINTS = {
        "fsync": "posix/io/sync/fsync",
        "fdatasync": "posix/io/sync/fdatasync",
        "pwrite": "posix/io/rw/pwrite",
    }

    def __init__(self, data_dir: Path, **kwargs: Any) -> None:
        self.ctrl_base = str(Path(tempfile.mkdtemp(prefix="coral-fiu-")) / "ctrl")
        super().__init__(data_dir, prefix=["fiu-run", "-x", "-f", self.ctrl_base], **kwargs)
        self.enabled: set[str] = set()

    def _ctrl(self, command: str) -> None:
        assert self.proc is not None
        res = subprocess.run(
            ["fiu-ctrl", "-f", self.ctrl_base, "-c", command, str(self.proc.pid)],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if res.returncode != 0 or "Error" in res.stderr:
            raise RuntimeError(f"fiu-ctrl {command!r} failed: {res.stdout}{res.stderr}")

    def fail(self, point: str, err: int) -> None:
        """Make every call of ``point`` (a key of POINTS) fail with errno ``err`` until :meth:`heal`."""
        name = self.POINTS[point]
        self._ctrl(f"enable name={name},failnum=1,failinfo={err}")
        self.enabled.add(name)

    def heal(self) -> None:
        for name in sorted(self.enabled):
            self._ctrl(f"disable name={name}")
        self.enabled.clear()


# --------------------------------------------------------------------------- PostgreSQL


class PgCluster:
    """A throwaway PostgreSQL cluster on 127.0.0.1 (see module docstring). ``with PgCluster() as pg:``."""

    def __init__(self) -> None:
        binary = pg_bin()
        assert binary is not None, "no PostgreSQL binaries under /usr/lib/postgresql"
        self.bin = binary
        # Under /tmp with 0755 parents: the postgres user must reach it (pytest's tmp_path is 0700).
        self.root = Path(tempfile.mkdtemp(prefix="coral-pg-"))
        self.root.chmod(0o755)
        self.data = self.root / "data"
        self.sock = self.root / "sock"
        self.port = free_port()
        self.log = self.root / "pg.log"

    def _as_postgres(self, *args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["runuser", "-u", "postgres", "--", *args],
            capture_output=True,
            text=True,
            check=check,
            timeout=timeout,
            cwd=self.root,
        )

    def __enter__(self) -> PgCluster:
        self.sock.mkdir()
        shutil.chown(self.root, "postgres", "postgres")
        shutil.chown(self.sock, "postgres", "postgres")
        self._as_postgres(
            str(self.bin / "initdb"), "-D", str(self.data), "-A", "trust", "-U", "postgres", "--no-sync", "-E", "UTF8"
        )
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop("immediate", check=False)
        shutil.rmtree(self.root, ignore_errors=True)

    def start(self) -> None:
        opts = f"-p {self.port} -k {self.sock} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=60"
        self._as_postgres(
            str(self.bin / "pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-o", opts, "-w", "-t", "60", "start"
        )

    def stop(self, mode: str = "fast", *, check: bool = True) -> None:
        self._as_postgres(
            str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop", check=check
        )

    def restart(self, mode: str = "fast") -> None:
        self.stop(mode)
        self.start()

    def createdb(self, name: str | None = None) -> str:
        """A new database; returns its SQLAlchemy URL."""
        name = name or f"coral_{uuid.uuid4().hex[:10]}"
        self._as_postgres(str(self.bin / "createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres", name)
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{name}"


# --------------------------------------------------------------------------- TCP proxy


@dataclass(frozen=True)
class Cut:
    """What to do to one proxied connection: after ``after`` bytes went ``direction`` ("down": server to
    client, "up": client to server), ``reset`` it (RST), ``truncate`` it (FIN, no more bytes), or
    ``stall`` it for ``seconds`` and then go on."""

    action: str
    after: int
    direction: str = "down"
    seconds: float = 0.0


class _LoopThread:
    """An asyncio loop in a daemon thread, for the proxies."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def run(self, coro: Any, timeout: float = 30) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def close(self, server: asyncio.Server) -> None:
        """Stop listening, cancel the connections still open, stop the loop."""

        async def _close() -> None:
            server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        with contextlib.suppress(Exception):
            self.run(_close(), timeout=10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        with contextlib.suppress(Exception):
            self.loop.close()


def _reset(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort() if sock is None else writer.close()


class TcpFaultProxy:
    """``127.0.0.1:port`` -> ``target``; ``plan(n)`` gives the :class:`Cut` (or None) of the n-th connection."""

    def __init__(self, target_port: int, plan: Callable[[int], Cut | None] | None = None) -> None:
        self.target_port = target_port
        self.plan = plan or (lambda n: None)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.connections = 0
        self.cuts: list[Cut] = []
        self._lt = _LoopThread()
        self._server = self._lt.run(asyncio.start_server(self._handle, "127.0.0.1", self.port))

    def close(self) -> None:
        self._lt.close(self._server)

    def __enter__(self) -> TcpFaultProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    async def _handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        # Ends normally when close() cancels it: asyncio 3.11's stream callback asks a cancelled
        # handler task for its exception and logs the CancelledError as an error.
        with contextlib.suppress(asyncio.CancelledError):
            await self._proxy(c_reader, c_writer)

    async def _proxy(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        cut = self.plan(self.connections)
        if cut is not None:
            self.cuts.append(cut)
        try:
            u_reader, u_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            _reset(c_writer)
            return
        done = asyncio.Event()

        async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter, direction: str) -> None:
            moved = 0
            active = cut if cut is not None and cut.direction == direction else None
            try:
                while not done.is_set():
                    data = await src.read(65536)
                    if not data:
                        break
                    if active is not None and moved + len(data) > active.after:
                        head = data[: max(0, active.after - moved)]
                        if head:
                            dst.write(head)
                            await dst.drain()
                        moved += len(head)
                        data = data[len(head) :]
                        if active.action == "stall":
                            await asyncio.sleep(active.seconds)
                            active = None
                        else:
                            done.set()
                            if active.action == "reset":
                                _reset(c_writer)
                            else:  # truncate: a clean close, the rest never sent
                                c_writer.close()
                            u_writer.close()
                            return
                    dst.write(data)
                    await dst.drain()
                    moved += len(data)
            except (ConnectionError, OSError):
                pass
            finally:
                done.set()
                with contextlib.suppress(Exception):
                    dst.close()

        await asyncio.gather(pump(c_reader, u_writer, "up"), pump(u_reader, c_writer, "down"), return_exceptions=True)
        for w in (c_writer, u_writer):
            with contextlib.suppress(Exception):
                w.close()


# --------------------------------------------------------------------------- S3 proxy


@dataclass
class S3Rule:
    """Applies to requests for which ``match(method, path_and_query)`` is true, ``times`` times (None: always).

    ``action``: ``"status"`` answers ``status`` with an S3 XML error (after reading the body), ``"delay"``
    forwards after ``seconds``, ``"reset"`` closes the connection with RST before answering,
    ``"drop_part"`` answers an UploadPart 200 with a made-up ETag and does not forward it.
    """

    match: Callable[[str, str], bool]
    action: str
    status: int = 503
    seconds: float = 0.0
    times: int | None = None
    hits: int = 0


def is_upload_part(method: str, target: str) -> bool:
    return method == "PUT" and "partNumber=" in target and "uploadId=" in target


class S3FaultProxy:
    """An HTTP/1.1 proxy for one S3 endpoint (moto) applying :class:`S3Rule` s; see module docstring."""

    def __init__(self, upstream: str) -> None:
        m = re.match(r"^http://([^:/]+):(\d+)$", upstream.rstrip("/"))
        assert m, upstream
        self.up_host, self.up_port = m.group(1), int(m.group(2))
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.rules: list[S3Rule] = []
        self.requests = 0
        self.applied: dict[str, int] = {}
        self._lock = threading.Lock()
        self._lt = _LoopThread()
        self._server = self._lt.run(asyncio.start_server(self._handle, "127.0.0.1", self.port))

    def set_rules(self, *rules: S3Rule) -> None:
        with self._lock:
            self.rules = list(rules)

    def clear(self) -> None:
        self.set_rules()

    def close(self) -> None:
        self._lt.close(self._server)

    def _rule_for(self, method: str, target: str) -> S3Rule | None:
        with self._lock:
            for rule in self.rules:
                if (rule.times is None or rule.hits < rule.times) and rule.match(method, target):
                    rule.hits += 1
                    self.applied[rule.action] = self.applied.get(rule.action, 0) + 1
                    return rule
        return None

    @staticmethod
    async def _read_response(reader: asyncio.StreamReader, *, method: str) -> tuple[bytes, dict[str, str], bytes]:
        head = await reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            if ":" in line:
                k, v = line.split(":", 1)
                headers[k.strip().lower()] = v.strip()
        body = b""
        status = int(lines[0].split()[1])
        if method == "HEAD" or status in (204, 304) or 100 <= status < 200:
            return head, headers, body
        if headers.get("transfer-encoding", "").lower() == "chunked":
            chunks = []
            while True:
                size_line = await reader.readuntil(b"\r\n")
                size = int(size_line.split(b";")[0].strip(), 16)
                data = await reader.readexactly(size + 2)
                chunks.append(size_line + data)
                if size == 0:
                    # trailers (if any) end with an empty line
                    while data != b"\r\n":
                        data = await reader.readuntil(b"\r\n")
                        chunks.append(data)
                        if data == b"\r\n":
                            break
                    break
            body = b"".join(chunks)
        elif "content-length" in headers:
            body = await reader.readexactly(int(headers["content-length"]))
        else:
            body = await reader.read()
        return head, headers, body

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        with contextlib.suppress(asyncio.CancelledError):  # see TcpFaultProxy._handle
            await self._serve(reader, writer)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    head = await reader.readuntil(b"\r\n\r\n")
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                request_line = head.split(b"\r\n", 1)[0].decode("latin-1")
                method, target = request_line.split(" ")[0], request_line.split(" ")[1]
                self.requests += 1
                headers = {
                    k.strip().lower(): v.strip()
                    for k, _, v in (
                        line.partition(":") for line in head.decode("latin-1").split("\r\n")[1:] if ":" in line
                    )
                }
                rule = self._rule_for(method, target)
                if rule is not None and rule.action == "reset":
                    _reset(writer)
                    return
                if headers.get("expect", "").lower() == "100-continue":
                    writer.write(b"HTTP/1.1 100 Continue\r\n\r\n")
                    await writer.drain()
                    head = re.sub(rb"(?im)^expect:[^\r\n]*\r\n", b"", head)
                hdrs, body = await self._read_body(reader, head)
                if rule is not None and rule.action == "status":
                    payload = (
                        b'<?xml version="1.0" encoding="UTF-8"?><Error><Code>ServiceUnavailable</Code>'
                        b"<Message>injected fault</Message></Error>"
                    )
                    writer.write(
                        f"HTTP/1.1 {rule.status} Injected\r\nContent-Type: application/xml\r\n"
                        f"Content-Length: {len(payload)}\r\n\r\n".encode()
                        + payload
                    )
                    await writer.drain()
                    continue
                if rule is not None and rule.action == "drop_part" and is_upload_part(method, target):
                    writer.write(
                        b'HTTP/1.1 200 OK\r\nETag: "00000000000000000000000000000000"\r\nContent-Length: 0\r\n\r\n'
                    )
                    await writer.drain()
                    continue
                if rule is not None and rule.action == "delay":
                    await asyncio.sleep(rule.seconds)
                u_reader, u_writer = await asyncio.open_connection(self.up_host, self.up_port)
                try:
                    u_writer.write(head + body)
                    await u_writer.drain()
                    r_head, _r_headers, r_body = await self._read_response(u_reader, method=method)
                finally:
                    u_writer.close()
                writer.write(r_head + r_body)
                await writer.drain()
                if hdrs.get("connection", "").lower() == "close":
                    return
        except (ConnectionError, asyncio.IncompleteReadError, OSError):
            return
        finally:
            with contextlib.suppress(Exception):
                writer.close()

    @staticmethod
    async def _read_body(reader: asyncio.StreamReader, head: bytes) -> tuple[dict[str, str], bytes]:
        """The request's headers and its body as sent (chunked framing kept)."""
        headers = {
            k.strip().lower(): v.strip()
            for k, _, v in (line.partition(":") for line in head.decode("latin-1").split("\r\n")[1:] if ":" in line)
        }
        if headers.get("transfer-encoding", "").lower() == "chunked":
            chunks = []
            while True:
                size_line = await reader.readuntil(b"\r\n")
                size = int(size_line.split(b";")[0].strip(), 16)
                chunks.append(size_line)
                if size == 0:
                    while True:
                        line = await reader.readuntil(b"\r\n")
                        chunks.append(line)
                        if line == b"\r\n":
                            break
                    break
                chunks.append(await reader.readexactly(size + 2))
            return headers, b"".join(chunks)
        if "content-length" in headers:
            return headers, await reader.readexactly(int(headers["content-length"]))
        return headers, b""


# --------------------------------------------------------------------------- audit


@dataclass
class Audit:
    """What a quiet registry's data holds (see :func:`audit`)."""

    rows: int = 0
    missing: list[str] = field(default_factory=list)  # rows whose blob is gone
    damaged: list[str] = field(default_factory=list)  # rows whose blob does not hash to its sha256
    orphan_blobs: list[str] = field(default_factory=list)
    temp_files: list[str] = field(default_factory=list)
    intents: int = 0
    multipart_uploads: int = 0

    @property
    def orphaned(self) -> int:
        return len(self.orphan_blobs) + len(self.temp_files) + self.intents + self.multipart_uploads

    @property
    def lost_or_corrupt(self) -> int:
        return len(self.missing) + len(self.damaged)


def settings_from_env(env: dict[str, str]) -> Any:
    """The registry's Settings for a server started with ``env`` (its ``CORAL_*`` and ``AWS_*`` variables)."""
    from registry.settings import Settings

    kwargs: dict[str, Any] = {k[len("CORAL_") :].lower(): v for k, v in env.items() if k.startswith("CORAL_")}
    if "AWS_ACCESS_KEY_ID" in env:
        kwargs.setdefault("s3_access_key_id", env["AWS_ACCESS_KEY_ID"])
        kwargs.setdefault("s3_secret_access_key", env.get("AWS_SECRET_ACCESS_KEY", ""))
    known = set(Settings.model_fields)
    return Settings(**{k: v for k, v in kwargs.items() if k in known})


def audit(env: dict[str, str]) -> Audit:
    """Compare rows and store for the registry configured by ``env``, reading every blob whole
    (``registry.fsck.check``), and count what failed uploads could have left behind."""
    from sqlalchemy import func, select

    from registry import fsck
    from registry.db import Database
    from registry.models import UploadIntent
    from registry.store import open_store

    settings = settings_from_env(env)
    db = Database(settings)
    try:
        store: Any = open_store(settings)
        report = fsck.check(db=db, store=store)
        with db.read() as session:
            intents = int(session.scalar(select(func.count()).select_from(UploadIntent)) or 0)
    finally:
        db.dispose()
    temp = list(report.temp_files)
    multipart = 0
    spool = getattr(store, "spool", None)
    if spool is not None:
        temp += [p.name for p in spool.incoming.iterdir() if p.is_file()]
        pages = store.client.get_paginator("list_multipart_uploads").paginate(Bucket=store.bucket)
        multipart = sum(len(page.get("Uploads", [])) for page in pages)
    a = Audit(
        rows=report.checked,
        orphan_blobs=list(report.orphans),
        temp_files=temp,
        intents=intents,
        multipart_uploads=multipart,
    )
    for bad in report.bad:
        (a.missing if bad.problem == "missing" else a.damaged).append(bad.sha256)
    return a


def wait_for(predicate: Callable[[], bool], timeout: float, interval: float = 0.1) -> float | None:
    """Seconds until ``predicate()`` held (polled), None if it never did within ``timeout``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        with contextlib.suppress(Exception):
            if predicate():
                return time.monotonic() - t0
        time.sleep(interval)
    return None


@contextlib.contextmanager
def sigstop(pid: int) -> Iterator[None]:
    """A process frozen (SIGSTOP) for the block: a peer that stops answering without closing."""
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(pid, signal.SIGCONT)
