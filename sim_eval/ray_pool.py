"""Evaluation at scale: a job's rollouts as Ray tasks (``coral-eval run --ray ADDRESS``).

:class:`RayPool` stands in for :class:`sim_eval.jobs.RolloutPool`: the same
``submit``/``evaluate``/``close``, the same batches (:func:`sim_eval.jobs.split_batches`:
each task's seeds in ``--workers`` consecutive batches), each batch one Ray task
that runs exactly what a local worker process runs for it
(:func:`sim_eval.jobs.run_episodes`, one torch thread). So a job gives the same
JSON result on a cluster as here, for the same seeds and ``--workers``.
Everything else stays on the driver: routing, download and verification of the
experts, the merge check, the base numbers, the payload, the posts and the outbox.

What travels to the workers: the suite's name, the task, the batch's seeds, the
``ModelSpec`` and the bytes of the checkpoint and of the expert file (one
``ray.put`` each per job, so nodes need no shared disk and no registry access).
A worker writes them once per node, content-addressed, under
``$TMPDIR/coral-ray-files-<uid>/<sha256>.safetensors`` and loads them through
``ExpertManager`` as a local worker does. Cluster nodes need the same
``coral-registry[sim,ray]`` install as the driver (one container image); every
batch reports its versions (coral-registry, MuJoCo, suite, torch, numpy) and a
mismatch is an error, since the driver posts its own versions with the result.

A worker that dies is retried (``max_retries``; every episode is a function of
its seed, so a retry gives the same episodes); an error inside a batch is not
retried and fails that model's result, like a local worker's. Importing this
module does not import Ray; :func:`import_ray` does, with a clear error if it
is missing.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from manager.errors import ClusterError, ConfigError, CoralError, IntegrityError
from manager.fs import atomic_write, sha256_file
from manager.retry import RetryPolicy, TryAgain
from sim_eval.episodes import (
    ModelSpec,
    PendingRollouts,
    assemble,
    init_worker,
    run_episodes,
    simulator_version,
    split_batches,
)
from sim_eval.rollout import EpisodeResult
from sim_eval.suites import Suite, get_suite

INSTALL_FIX = "pip install 'coral-registry[ray]' (here and on every node of the cluster)."
ADDRESS_FIX = (
    "Use 'auto' (the cluster this machine is a node of, or $RAY_ADDRESS), 'local' (start one in this process), "
    "'ray://HOST:PORT' (Ray Client, the head's port 10001 by default) or 'HOST:PORT' (the head's GCS port, "
    "6379 by default, from a machine that is a node of the cluster)."
)
#: Seconds to wait for a TCP answer at HOST:PORT before giving up (Ray itself would retry for minutes).
PROBE_TIMEOUT = 5.0
#: Tries of a Ray Client connection (``ray://``) whose server process failed to start.
CLIENT_ATTEMPTS = 3


# ============================================================================ connecting
def import_ray() -> Any:
    """The ``ray`` module, or a clear error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "--ray needs the Ray package, which is not installed here", field="ray", fix=INSTALL_FIX
        ) from None
    return ray


#: The address a ``--ray local`` cluster advertises.
LOOPBACK = "127.0.0.1"


def parse_address(address: str) -> tuple[str, str | None, int | None]:
    """``(kind, host, port)``; kind is ``local``, ``auto``, ``client`` (``ray://``) or ``gcs`` (``HOST:PORT``)."""
    text = address.strip()
    if text in ("local", "auto"):
        return text, None, None
    kind, rest = "gcs", text
    if text.startswith("ray://"):
        kind, rest = "client", text[len("ray://") :]
    host, sep, port = rest.rpartition(":")
    host = host.strip("[]")
    if "://" in rest or "/" in rest or not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--ray {address!r} is not a Ray cluster address", field="ray", fix=ADDRESS_FIX)
    return kind, host, int(port)


def _probe(host: str, port: int, address: str) -> None:
    try:
        with socket.create_connection((host, port), timeout=PROBE_TIMEOUT):
            pass
    except OSError as exc:
        raise ClusterError(
            f"no Ray cluster answers at {address} ({exc.__class__.__name__}: {exc})",
            field="ray",
            fix="Start one (`ray start --head` on the head node) or check the host and port. " + ADDRESS_FIX,
        ) from None


def connect(address: str, log: Callable[[str], None]) -> tuple[Any, bool]:
    """Connect this process to the cluster at ``address``; returns ``(ray, connected_here)``.

    A process already connected (``ray.init`` called by the caller) keeps its connection,
    and closing the pool leaves it open.
    """
    ray = import_ray()
    if ray.is_initialized():
        log(f"ray: this process is already connected to a cluster; using it (not {address})")
        return ray, False
    kind, host, port = parse_address(address)
    if kind == "client":
        try:
            import grpc  # noqa: F401  (Ray Client's transport)
        except ImportError:
            raise ConfigError(
                "ray:// addresses need Ray Client (grpcio), which is not installed here",
                field="ray",
                fix="pip install 'coral-registry[ray]' (it installs ray[client]), "
                "or connect as HOST:PORT from a node of the cluster.",
            ) from None
    if host is not None and port is not None:
        _probe(host, port, address)
    # Workers' output is not forwarded: stdout stays the command's result; failures come back as errors.
    options: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}

    def init_once(attempt: int) -> tuple[Any, bool]:
        try:
            if kind == "local":
                # A cluster started here serves this process only: advertise loopback, so its nodes, workers
                # and this driver talk over 127.0.0.1 instead of the machine's network address.
                ray.init(address="local", include_dashboard=False, _node_ip_address=LOOPBACK, **options)
                log(f"ray: started a local cluster on {ray.util.get_node_ip_address()} (this machine only)")
            else:
                ray.init(address=address.strip(), **options)
            return ray, True
        except Exception as exc:  # ConnectionError, a version mismatch (RuntimeError), ...
            if kind == "client":
                _leave_client_mode()
                # The proxy starts one server process per client; on a busy head that can fail once.
                if isinstance(exc, ConnectionAbortedError):
                    if attempt < CLIENT_ATTEMPTS:
                        log(f"ray: {address}: the client server failed to start ({_last_line(exc)}); trying again")
                    raise TryAgain(str(exc), final=functools.partial(_cannot_connect, address, exc)) from None
            raise _cannot_connect(address, exc) from None

    policy = RetryPolicy(retries=CLIENT_ATTEMPTS - 1, backoff=1.0, max_attempts=CLIENT_ATTEMPTS)
    return policy.call(init_once)


def _cannot_connect(address: str, exc: BaseException) -> ClusterError:
    return ClusterError(
        f"cannot connect to the Ray cluster at {address} ({exc.__class__.__name__}: {_last_line(exc)})",
        field="ray",
        fix="Check that the cluster runs the same Ray and Python versions as this machine "
        "(`ray status` on a node). " + ADDRESS_FIX,
    )


def _last_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _leave_client_mode() -> None:
    """After a failed ``ray.init("ray://...")`` Ray stays in client mode, and every later ``ray.init`` fails."""
    with contextlib.suppress(Exception):
        from ray.util.client import ray as client

        client.disconnect()


# ============================================================================ the worker side
def runtime_versions(suite_name: str) -> dict[str, str]:
    """What must agree between driver and workers for a result to be the same experiment."""
    from importlib.metadata import PackageNotFoundError, version

    import torch

    try:
        coral = version("coral-registry")
    except PackageNotFoundError:
        coral = "unknown"
    return {
        "coral-registry": coral,
        "simulator": simulator_version(),
        "suite": get_suite(suite_name).version,
        "torch": str(torch.__version__),
        "numpy": np.__version__,
    }


_VERIFIED: set[str] = set()


def _local_file(sha256: str, data: np.ndarray) -> str:
    """The shipped bytes as a file on this node (written once; checked once per worker process)."""
    path = Path(tempfile.gettempdir()) / f"coral-ray-files-{os.getuid()}" / f"{sha256}.safetensors"
    key = str(path)
    if key in _VERIFIED:
        return key
    if not path.is_file() or sha256_file(path) != sha256:
        blob = np.ascontiguousarray(data, dtype=np.uint8).tobytes()
        if hashlib.sha256(blob).hexdigest() != sha256:
            raise IntegrityError(f"the bytes shipped as {sha256[:12]} hash to something else", field="ray")
        atomic_write(path, blob)
    _VERIFIED.add(key)
    return key


def run_chunk(
    suite_name: str,
    task: str,
    seeds: Sequence[int],
    spec: ModelSpec,
    execute: int,
    checkpoint_sha256: str | None,
    checkpoint: np.ndarray | None,
    expert_sha256: str | None,
    expert: np.ndarray | None,
) -> dict[str, Any]:
    """One batch in a Ray worker: exactly what a local worker process runs for it (the body of the Ray task)."""
    init_worker()
    local = ModelSpec(
        _local_file(checkpoint_sha256, checkpoint)
        if checkpoint_sha256 is not None and checkpoint is not None
        else spec.checkpoint,
        _local_file(expert_sha256, expert) if expert_sha256 is not None and expert is not None else spec.expert,
        spec.backbone_hash,
        spec.factory,
        spec.options,
    )
    try:
        episodes = run_episodes(suite_name, task, seeds, local, execute)
    except CoralError as exc:  # name the user's files, not this node's copies of them
        for copy, original in ((local.checkpoint, spec.checkpoint), (local.expert, spec.expert)):
            if copy and original and copy != original and copy in exc.message:
                exc.message = exc.message.replace(copy, f"{original} (copied to {socket.gethostname()}:{copy})")
        exc.args = (exc._render(),)
        raise
    return {
        "episodes": episodes,
        "versions": runtime_versions(suite_name),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }


# ============================================================================ the driver side
class RayPool:
    """Run rollouts as Ray tasks on the cluster at ``address`` (see the module docstring).

    ``workers``: batches per task, as for :class:`sim_eval.jobs.RolloutPool` (the same number
    gives the same result); each batch is one Ray task of one CPU. ``workers_seen`` collects
    ``(host, pid)`` of the workers that returned batches.
    """

    def __init__(
        self, address: str = "auto", *, workers: int = 2, max_retries: int = 3, log: Callable[[str], None] | None = None
    ) -> None:
        self.address = address
        self.workers = workers
        self.max_retries = max_retries
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.ray, self._own = connect(address, self.log)
        self._files: dict[tuple[str, int, int], tuple[str, Any]] = {}
        self._versions: dict[str, dict[str, str]] = {}
        self.workers_seen: set[tuple[str, int]] = set()
        try:
            cpus = self.ray.cluster_resources().get("CPU", 0)
            nodes = sum(1 for n in self.ray.nodes() if n.get("Alive"))
            self.log(
                f"ray: {address}: {nodes} node(s), {cpus:g} CPU(s); {max(1, workers)} batch(es) per task, one CPU each"
            )
            self._task = self.ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(run_chunk)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Disconnect if this pool connected (a local cluster it started stops; its workers end)."""
        if self._own and self.ray.is_initialized():
            self.ray.shutdown()
        self._own = False
        self._files.clear()

    # ------------------------------------------------------------------ files
    def _ship(self, path: str, what: str, field: str) -> tuple[str, Any]:
        """``(sha256, object ref)`` of a file's bytes, put into the object store once per pool."""
        p = Path(path)
        if not p.is_file():
            raise ConfigError(
                f"no {what} at {path}",
                field=field,
                fix="Check the path on this machine (the driver sends the bytes to the workers).",
            )
        st = p.stat()
        key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
        got = self._files.get(key)
        if got is None:
            got = self._files[key] = (sha256_file(p), self.ray.put(np.fromfile(p, dtype=np.uint8)))
        return got

    # ------------------------------------------------------------------ rollouts
    def submit(
        self, suite: Suite, tasks: Sequence[str], seeds: Sequence[int], spec: ModelSpec, *, execute: int = 4
    ) -> PendingRollouts:
        """Send every batch to the cluster now; the result is collected (and checked) when asked for."""
        expected = self._versions.get(suite.name)
        if expected is None:
            expected = self._versions[suite.name] = runtime_versions(suite.name)
        ckpt: tuple[Any, Any] = (None, None)
        if spec.factory is None or Path(spec.checkpoint).is_file():
            ckpt = self._ship(spec.checkpoint, "policy checkpoint", "base_model")
        expert: tuple[Any, Any] = (None, None)
        if spec.expert is not None:
            expert = self._ship(spec.expert, "expert file", "expert")
        refs = [
            (task, batch, self._task.remote(suite.name, task, batch, spec, execute, *ckpt, *expert))
            for task, batch in split_batches(tasks, seeds, self.workers)
        ]
        return PendingRollouts(lambda: self._collect(tasks, seeds, refs, expected))

    def evaluate(
        self, suite: Suite, tasks: Sequence[str], seeds: Sequence[int], spec: ModelSpec, *, execute: int = 4
    ) -> dict[str, list[EpisodeResult]]:
        return self.submit(suite, tasks, seeds, spec, execute=execute).result()

    def _collect(
        self,
        tasks: Sequence[str],
        seeds: Sequence[int],
        refs: list[tuple[str, list[int], Any]],
        expected: dict[str, str],
    ) -> dict[str, list[EpisodeResult]]:
        parts: list[tuple[str, list[dict[str, Any]]]] = []
        for i, (task, batch, ref) in enumerate(refs):
            try:
                out = self.ray.get(ref)
                if out["versions"] != expected:
                    raise ClusterError(
                        f"the Ray worker on {out['host']} runs {out['versions']}, this driver {expected}: "
                        "its episodes would be posted under the driver's versions",
                        field="ray",
                        fix="Install the same coral-registry, MuJoCo, torch and numpy on every node "
                        "(one image for all).",
                    )
            except BaseException as exc:
                # The model's result is lost anyway: free the cluster. force=True ends those workers: a
                # plain cancel raises KeyboardInterrupt wherever the task is, which can leave a
                # half-imported module (torch) behind in a worker that Ray then reuses.
                for _, _, other in refs[i + 1 :]:
                    with contextlib.suppress(Exception):
                        self.ray.cancel(other, force=True)
                if isinstance(exc, self.ray.exceptions.RayError):
                    raise self._error(exc, task, batch) from None
                raise
            self.workers_seen.add((str(out["host"]), int(out["pid"])))
            parts.append((task, out["episodes"]))
        return assemble(tasks, seeds, parts)

    def _error(self, exc: BaseException, task: str, batch: Sequence[int]) -> CoralError:
        """A clear error for a failed batch: the worker's own CoralError, or what happened to the worker."""
        where = f"{task}, seeds {batch[0]}-{batch[-1]}"
        errors = self.ray.exceptions
        if isinstance(exc, errors.RayTaskError):
            cause = getattr(exc, "cause", None)
            if isinstance(cause, CoralError):
                return cause
            lines = str(exc).strip().splitlines()
            what = f"{cause.__class__.__name__}: {cause}" if cause is not None else (lines[-1] if lines else "")
            return ClusterError(
                f"a Ray worker (pid {getattr(exc, 'pid', '?')} on {getattr(exc, 'ip', '?')}) failed on {where}: {what}",
                field="ray",
                fix="Fix the cause and rerun; the traceback is in the worker's log "
                "(`ray logs worker --pid PID --node-ip IP --err`).",
            )
        if isinstance(exc, errors.TaskCancelledError):
            return ClusterError(f"the Ray task for {where} was cancelled", field="ray")
        died = (errors.WorkerCrashedError, errors.NodeDiedError, errors.ObjectLostError, errors.OutOfMemoryError)
        if isinstance(exc, died):
            return ClusterError(
                f"the Ray worker running {where} died ({exc.__class__.__name__}); "
                f"it was tried {self.max_retries + 1} time(s)",
                field="ray",
                fix="A node ran out of memory or went away: check `ray status` and the node's logs, then rerun "
                "(every episode is seeded, so the rerun gives the same result).",
            )
        line = (str(exc).strip().splitlines() or [""])[0]
        return ClusterError(f"Ray could not run {where} ({exc.__class__.__name__}: {line})", field="ray")
