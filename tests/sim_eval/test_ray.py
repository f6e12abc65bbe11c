"""Evaluation on a Ray cluster (``coral-eval run --ray``): the same JSON result as a local run, clear failures.

One real Ray head for the module (``ray start --head --block`` on loopback, in a
subprocess with its own temp dir and ports), reached by its GCS address, by
Ray Client (``ray://``) and by ``auto``; one test also starts an in-process
cluster (``--ray local``). The factories at the bottom are imported by the Ray
workers (the head runs with the repository on ``PYTHONPATH``).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch

from manager.errors import ClusterError, ConfigError, FormatError, NotFoundError
from sim_eval.cli import main as coral_eval
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.episodes import ModelSpec, RolloutPool, assemble, load_model, run_episodes, split_batches
from sim_eval.jobs import EvalConfig, make_pool, run_job
from sim_eval.results import TaskResult
from sim_eval.rollout import TorchChunkPolicy
from sim_eval.suites import get_suite
from tests.sim_eval.conftest import Trained, train_tiny_library
from tests.sim_eval.test_jobs import _setup_registry
from tests.support.server import LiveRegistry

if os.environ.get("CORAL_NO_LOOPBACK_NAMESPACE") == "1":
    pytest.skip(
        "no loopback-only network namespace could be made here, and a Ray head listens on every interface "
        "(scripts/loopback_only.sh says how to allow one)",
        allow_module_level=True,
    )
torch.set_num_threads(1)
pytestmark = pytest.mark.slow  # a Ray head, an in-process cluster, fresh Ray workers: 1-2 min on 2 loaded cores
REPO = Path(__file__).resolve().parents[2]
TASKS = ["push-red-left", "push-blue-right"]
EPISODES = 6
RAY_REASON = "ray is not installed (pip install 'coral-registry[ray]')"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ray_bin() -> str:
    exe = Path(sys.executable).with_name("ray")
    return str(exe) if exe.exists() else (shutil.which("ray") or "ray")


@dataclass
class Cluster:
    """A head started in the background: :meth:`ready` waits for it (meanwhile the other fixtures run)."""

    gcs: str  # HOST:PORT of the head's GCS
    client: str  # ray://HOST:PORT of its Ray Client server
    temp_dir: str
    head: subprocess.Popen[bytes]
    log: Path

    def ready(self) -> Cluster:
        deadline = time.monotonic() + 120
        while b"Ray runtime started" not in self.log.read_bytes():
            if self.head.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"ray start --head did not come up:\n{self.log.read_text()[-3000:]}")
            time.sleep(0.2)
        return self


def _processes_of(temp_dir: str) -> list[Any]:
    """Processes of a cluster started with ``TMPDIR=temp_dir`` (Ray renames most of them, ``ray::...``)."""
    import psutil

    found = []
    for proc in psutil.process_iter(["pid", "cmdline"]):
        if proc.info["pid"] == os.getpid():
            continue
        try:
            if any(temp_dir in part for part in proc.info["cmdline"] or []) or proc.environ().get("TMPDIR") == temp_dir:
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


def _wait_gone(temp_dir: str, timeout: float = 20.0) -> list[Any]:
    deadline = time.monotonic() + timeout
    while (left := _processes_of(temp_dir)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    pytest.importorskip("ray", reason=RAY_REASON)
    temp_dir = tempfile.mkdtemp(prefix="coral-ray-")  # short: Ray's socket paths live under it
    port, client_port = _free_port(), _free_port()
    env = {
        **os.environ,
        "RAY_USAGE_STATS_ENABLED": "0",
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
        "TMPDIR": temp_dir,
    }  # the workers' copies of shipped files go there too
    env.pop("RAY_ADDRESS", None)
    # Ray >= 2.5x refuses to start a head without a token (RAY_AUTH_MODE=token by default): this cluster
    # gets one, and the drivers (this process, the coral-eval subprocesses) get it through the environment.
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN")}
    os.environ.update({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)})
    env.update({k: os.environ[k] for k in saved})
    log_path = Path(temp_dir) / "head.log"
    with open(log_path, "wb") as log:
        head = subprocess.Popen(
            [
                _ray_bin(),
                "start",
                "--head",
                "--block",
                "--node-ip-address",
                "127.0.0.1",
                "--port",
                str(port),
                "--ray-client-server-port",
                str(client_port),
                "--num-cpus",
                "2",
                "--include-dashboard",
                "false",
                "--dashboard-port",
                str(_free_port()),
                "--dashboard-agent-listen-port",
                str(_free_port()),
                "--object-store-memory",
                str(200 * 2**20),
                "--temp-dir",
                temp_dir,
                "--disable-usage-stats",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=temp_dir,
            start_new_session=True,
        )
    try:
        yield Cluster(f"127.0.0.1:{port}", f"ray://127.0.0.1:{client_port}", temp_dir, head, log_path)
    finally:
        head.send_signal(signal.SIGTERM)  # --block: stops every process it started, then exits
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(timeout=10)
        left = _wait_gone(temp_dir)
        for proc in left:  # only processes of this head (they have its TMPDIR)
            proc.kill()
        shutil.rmtree(temp_dir, ignore_errors=True)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        assert not left, f"Ray processes outlived the head: {[p.pid for p in left]}"


@pytest.fixture(autouse=True)
def _no_connection_left() -> Iterator[None]:
    yield
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()
        pytest.fail("a test left this process connected to Ray")


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Trained:
    return train_tiny_library(tmp_path_factory.mktemp("ray-trained"), TASKS, base_steps=150, expert_steps=60)


@pytest.fixture(scope="module")
def registry(
    tmp_path_factory: pytest.TempPathFactory, trained: Trained
) -> Iterator[tuple[LiveRegistry, str, dict[str, int]]]:
    with LiveRegistry(tmp_path_factory.mktemp("ray-registry")) as reg:
        token, ids = _setup_registry(reg, trained)
        yield reg, token, ids


def _config(reg: LiveRegistry, token: str, trained: Trained, out: Path, **kw: Any) -> EvalConfig:
    base: dict[str, Any] = {
        "suite": "coral-tabletop",
        "backbone": trained.backbone,
        "base_model": trained.base,
        "episodes": EPISODES,
        "workers": 2,
        "registry": reg.url,
        "token": token,
        "all_experts": True,
        "results": out / "job.json",
        "outbox": out / "outbox.jsonl",
        "cache_dir": out / "cache",
        "post_backoff": 0.05,
    }
    base.update(kw)
    return EvalConfig(**base)


def _untimed(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if k != "seconds"}


def _differences(a: Any, b: Any, path: str = "") -> list[str]:
    """Where two JSON values differ (a readable assertion message instead of pytest's truncated one)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str) for d in _differences(a.get(k), b.get(k), f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def assert_same(a: Any, b: Any) -> None:
    diff = _differences(a, b)
    assert not diff, "results differ:\n" + "\n".join(diff[:20])


@pytest.fixture(scope="module")
def local_job(
    registry: tuple[LiveRegistry, str, dict[str, int]], trained: Trained, tmp_path_factory: pytest.TempPathFactory
) -> Any:
    """The reference: the job run locally, with 2 worker processes.

    Run twice: the routing reason quotes the registry's current success rate of the
    expert, so the reference is the run that sees what every later run sees (the
    posted results; re-posting them records nothing new).
    """
    reg, token, _ = registry
    with RolloutPool(2) as pool:
        run_job(_config(reg, token, trained, tmp_path_factory.mktemp("ray-first-job")), pool=pool)
        report = run_job(_config(reg, token, trained, tmp_path_factory.mktemp("ray-local-job")), pool=pool)
    assert report.ok and all(e.status == "posted" for e in report.experts)
    outcomes = [o for r in [*report.base.values(), *(e.result for e in report.experts)] if r for o in r.outcomes]
    assert any(outcomes) and not all(outcomes), "all episodes alike: equal results would prove little"
    return report


# ============================================================================ same results
def _non_loopback(ip: str) -> bool:
    import ipaddress

    addr = ipaddress.ip_address(ip.split("%")[0])
    mapped = getattr(addr, "ipv4_mapped", None)  # ::ffff:127.0.0.1 (Python < 3.13 calls it non-loopback)
    return not (mapped or addr).is_loopback


def test_cluster_reachable_on_loopback_only(cluster: Cluster) -> None:
    """Every socket the head's processes listen on is reachable from loopback only.

    Ray binds its gRPC servers to every interface whatever ``--node-ip-address`` says, so this
    holds only where every interface is loopback: ``make test`` runs this module through
    ``scripts/loopback_only.sh`` (a network namespace of its own). Run directly on a host network,
    this test fails and says so, rather than let a cluster listen on the machine's address unseen.
    """
    import psutil

    cluster.ready()
    other_interfaces = sorted(
        name
        for name, addrs in psutil.net_if_addrs().items()
        if any(a.family in (socket.AF_INET, socket.AF_INET6) and _non_loopback(a.address) for a in addrs)
    )
    exposed = []
    for proc in _processes_of(cluster.temp_dir):
        try:
            conns = proc.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        for c in conns:
            if c.status != psutil.CONN_LISTEN:
                continue
            wildcard = c.laddr.ip in ("0.0.0.0", "::")
            if (wildcard and other_interfaces) or (not wildcard and _non_loopback(c.laddr.ip)):
                exposed.append(f"{proc.name()} {c.laddr.ip}:{c.laddr.port}")
    assert not exposed, (
        f"the Ray head listens beyond loopback ({exposed}; interfaces {other_interfaces}): run this module as "
        "`bash scripts/loopback_only.sh .venv/bin/python -m pytest tests/sim_eval/test_ray.py`, as `make test` does"
    )


def test_job_on_ray_equals_local_job(
    cluster: Cluster,
    registry: tuple[LiveRegistry, str, dict[str, int]],
    trained: Trained,
    local_job: Any,
    tmp_path: Path,
) -> None:
    """Through the head's GCS address (HOST:PORT): the result JSON and every posted payload equal the local run's."""
    from sim_eval.ray_pool import RayPool

    reg, token, ids = registry
    with RayPool(cluster.ready().gcs, workers=2) as pool:
        report = run_job(_config(reg, token, trained, tmp_path), pool=pool)
        seen = set(pool.workers_seen)
    assert seen and all(pid != os.getpid() for _, pid in seen), "the episodes did not run in Ray workers"
    assert_same(_untimed(report.to_dict()), _untimed(local_job.to_dict()))
    assert_same([e.payload for e in report.experts], [e.payload for e in local_job.experts])
    assert_same(_untimed(json.loads((tmp_path / "job.json").read_text())), _untimed(local_job.to_dict()))
    # Posting stayed on the driver and is idempotent: the registry still holds one evaluation per expert.
    import httpx

    for expert_id in ids.values():
        assert len(httpx.get(f"{reg.api}/experts/{expert_id}/evaluations", timeout=30).json()["data"]) == 1


def test_cli_run_with_ray_client_address(
    cluster: Cluster,
    registry: tuple[LiveRegistry, str, dict[str, int]],
    trained: Trained,
    local_job: Any,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``coral-eval run --ray ray://...``: same --results JSON as the local job."""
    reg, token, _ = registry
    rc = coral_eval(
        [
            "run",
            "--suite",
            "coral-tabletop",
            "--backbone",
            trained.backbone,
            "--all",
            "--episodes",
            str(EPISODES),
            "--workers",
            "2",
            "--registry",
            reg.url,
            "--token",
            token,
            "--base-model",
            str(trained.base),
            "--results",
            str(tmp_path / "r.json"),
            "--outbox",
            str(tmp_path / "o.jsonl"),
            "--cache-dir",
            str(tmp_path / "c"),
            "--ray",
            cluster.ready().client,
        ]
    )
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f"ray: {cluster.client}: 1 node(s), 2 CPU(s)" in err
    assert_same(_untimed(json.loads((tmp_path / "r.json").read_text())), _untimed(local_job.to_dict()))


def test_cli_evaluate_on_a_local_cluster(
    trained: Trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--ray local`` starts a cluster in this process (and stops it): the numbers of two local worker processes."""
    pytest.importorskip("ray", reason=RAY_REASON)
    suite, seeds = get_suite("coral-tabletop"), list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + 4))
    spec = ModelSpec(str(trained.base), str(trained.experts[TASKS[0]]))
    temp_dir = tempfile.mkdtemp(prefix="coral-ray-")  # the cluster's sessions and files, removed after
    monkeypatch.setenv("RAY_TMPDIR", temp_dir)
    monkeypatch.setenv("TMPDIR", temp_dir)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    try:
        rc = coral_eval(
            [
                "evaluate",
                "--model",
                spec.checkpoint,
                "--expert",
                str(spec.expert),
                "--tasks",
                *TASKS,
                "--episodes",
                "4",
                "--workers",
                "2",
                "--json",
                str(tmp_path / "ray.json"),
                "--ray",
                "local",
            ]
        )
    finally:
        left = _wait_gone(temp_dir)
        for proc in left:
            proc.kill()
        shutil.rmtree(temp_dir, ignore_errors=True)
    assert rc == 0
    assert "ray: started a local cluster on 127.0.0.1 (this machine only)" in capsys.readouterr().err
    assert not left, f"the local cluster outlived the command: {[p.pid for p in left]}"
    assert_same(
        json.loads((tmp_path / "ray.json").read_text()),
        {t: TaskResult.from_episodes(t, r).to_dict() for t, r in _local(suite, TASKS, seeds, spec).items()},
    )


def _local(suite: Any, tasks: list[str], seeds: list[int], spec: ModelSpec) -> dict[str, Any]:
    """What two local worker processes return, computed here: each of their batches through their entry point."""
    return assemble(
        tasks, seeds, [(t, run_episodes(suite.name, t, b, spec, 4)) for t, b in split_batches(tasks, seeds, 2)]
    )


# ============================================================================ failures
def test_failed_workers_and_batches(
    cluster: Cluster, trained: Trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A dead worker is retried (same episodes), then a clear error; a batch's own error comes back as
    itself. (``auto``.)"""
    import sim_eval.ray_pool as ray_pool

    suite, seeds = get_suite("coral-tabletop"), list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + 4))
    plain = ModelSpec(str(trained.base), str(trained.experts[TASKS[0]]), trained.backbone)
    marker = tmp_path / "crashed"
    flaky = ModelSpec(
        plain.checkpoint,
        plain.expert,
        plain.backbone_hash,
        factory=f"{__name__}:crash_once",
        options=(("marker", str(marker)),),
    )
    monkeypatch.setenv("RAY_ADDRESS", cluster.ready().gcs)
    with ray_pool.RayPool("auto", workers=2, max_retries=1) as pool:
        # The first batch kills its worker process; Ray re-runs it and the episodes are the local ones.
        assert pool.evaluate(suite, TASKS[:1], seeds, flaky) == _local(suite, TASKS[:1], seeds, plain)
        assert marker.exists(), "no worker died: the retry was not exercised"

        # The worker's own error comes back as itself, naming the driver's file.
        garbage = tmp_path / "garbage.safetensors"
        garbage.write_bytes(b"\x08" + b"\0" * 7 + b"not a header")
        with pytest.raises(
            FormatError, match=f"^{re.escape(str(garbage))} \\(copied to .*is not a readable safetensors"
        ) as info:
            pool.evaluate(suite, TASKS[:1], seeds, ModelSpec(str(garbage)))
        assert str(info.value).count("How to fix") == 1
        # Files the driver cannot read never leave it.
        with pytest.raises(ConfigError, match="no policy checkpoint at"):
            pool.evaluate(suite, TASKS[:1], seeds, ModelSpec(str(tmp_path / "missing.safetensors")))
        # Workers with other versions than the driver's: refused, as their episodes would be posted under ours.
        real = ray_pool.runtime_versions
        with monkeypatch.context() as m:
            m.setattr(ray_pool, "runtime_versions", lambda name: {**real(name), "simulator": "mujoco 0.0"})
            pool._versions.clear()
            with pytest.raises(ClusterError, match=r"runs .*'mujoco 4\..*this driver .*'mujoco 0\.0'"):
                pool.evaluate(suite, TASKS[:1], seeds, plain)
        pool._versions.clear()
        # A worker that dies every time: the error names the batch and the tries (last: its workers stay dead).
        with pytest.raises(
            ClusterError, match=r"push-red-left, seeds 10000000-10000001 died \(\w+\); it was tried 2 time"
        ):
            pool.evaluate(suite, TASKS[:1], seeds, ModelSpec(plain.checkpoint, factory=f"{__name__}:crash"))


def test_bad_addresses_are_clear_errors(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("ray", reason=RAY_REASON)
    from sim_eval.ray_pool import RayPool, parse_address

    for bad in ("", "cluster", "http://head:6379", "head:", ":6379", "head:99999", "ray://head", "head:6379/x"):
        with pytest.raises(ConfigError, match="is not a Ray cluster address"):
            parse_address(bad)
    assert parse_address("ray://10.0.0.1:10001") == ("client", "10.0.0.1", 10001)
    assert parse_address("head.example:6379") == ("gcs", "head.example", 6379)
    started = time.monotonic()
    with pytest.raises(ClusterError, match=r"no Ray cluster answers at 127\.0\.0\.1:\d+"):
        RayPool(f"127.0.0.1:{_free_port()}")  # nothing listens there: a quick error, not Ray's minutes of retries
    assert time.monotonic() - started < 30
    rc = coral_eval(["run", "--policy-server", "ws://127.0.0.1:9", "--ray", "auto", "--expert", "1"])
    assert rc == 1 and "--ray does not apply with --policy-server" in capsys.readouterr().err


def test_without_ray_the_error_says_how_to_install(
    monkeypatch: pytest.MonkeyPatch, trained: Trained, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'coral-registry\[ray\]'"):
        make_pool(2, "auto")
    assert (
        coral_eval(["evaluate", "--model", str(trained.base), "--tasks", TASKS[0], "--episodes", "1", "--ray", "local"])
        == 1
    )
    assert "pip install 'coral-registry[ray]'" in capsys.readouterr().err


def test_sim_eval_and_local_runs_never_import_ray(trained: Trained) -> None:
    code = (
        "import sys, sim_eval, sim_eval.cli, sim_eval.jobs, sim_eval.ray_pool\n"
        "from sim_eval.jobs import evaluate_checkpoint\n"
        f"evaluate_checkpoint({str(trained.base)!r}, tasks=[{TASKS[0]!r}], episodes=1, workers=0)\n"
        'assert sim_eval.cli.main(["run", "--help"]) == 0\n'
        "assert 'ray' not in sys.modules, 'ray was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=120)


def _raise_not_found() -> None:
    raise NotFoundError("expert 3 is gone", status_code=404, field="expert", expert_id=3)


def test_errors_cross_processes_intact() -> None:
    """Worker errors cross a real process boundary (as in process pools and Ray): message, fix and context
    survive, the fix once."""
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("fork")) as pool, pytest.raises(NotFoundError) as caught:
        pool.submit(_raise_not_found).result(timeout=60)
    err = caught.value
    assert isinstance(err, NotFoundError) and isinstance(err, LookupError)
    assert str(err).count("How to fix") == 1 and err.message == "expert 3 is gone"
    assert (err.status_code, err.field, err.context) == (404, "expert", {"expert_id": 3})


# ============================================================================ factories the Ray workers import
def crash_once(spec: ModelSpec) -> TorchChunkPolicy:
    """Kill this worker process the first time any worker gets here; afterwards, the spec's real policy."""
    marker = dict(spec.options)["marker"]
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return TorchChunkPolicy(load_model(ModelSpec(spec.checkpoint, spec.expert, spec.backbone_hash)))
    os._exit(17)


def crash(spec: ModelSpec) -> TorchChunkPolicy:
    os._exit(17)
