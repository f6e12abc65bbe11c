"""``coral demo``: the whole CORAL loop on this machine, end to end, in one command, on two task families.

1. start a registry on the embedded default (``coral serve``: SQLite + a local
   blob folder in the data dir) and make an admin token;
2. pre-train the base policy on oracle demonstrations of ``coral-tabletop``
   (its tokenizer knows the words of ``coral-doors`` too, but it never sees a
   door), register it as a backbone;
3. record fine-tuning demonstrations of both families (for the tabletop a fresh
   set, not the pre-training one, so its validation episodes are new to the base);
4. for each family and each of three training seeds, the paper's comparison
   (:mod:`sim_eval.comparison`): independent, joint and sequential full
   fine-tuning and one LoRA expert per task, all with the same training
   episodes, gradient steps per task and best-by-validation checkpoints, in
   worker processes;
5. push the first seed's experts of both families to the registry and run the
   evaluation job on them (``coral-eval run``: route, merge, roll out, post);
   evaluate everything else locally on the same episode seeds per training seed;
6. print per family the success of every approach per task and on the mean with
   95% Wilson intervals, the per-seed means, the storage of each approach, and
   which of the paper's claims the numbers hold and which they do not
   (``--results FILE`` writes all of it as JSON).

Everything is seeded and runs one torch thread per process, so a rerun on the
same machine prints the same tables.

``--quick`` shrinks everything (two tasks per family, two seeds, a small model,
few steps and episodes) into a smoke run of a minute or two, used by the tests.

This module is imported by ``coral``'s plugin loader on every ``coral``
command, so it imports nothing heavy at module level.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from manager.cli_support import Command, examples, run_cli
from manager.errors import ConfigError, CoralError, RegistryUnavailableError
from sim_eval.comparison import FamilyResult, FineTuneSettings

if TYPE_CHECKING:
    from sim_eval.stats import Rate


@dataclass(frozen=True)
class Family:
    """One task family of the demo and how it is fine-tuned."""

    suite: str
    #: Seed of the fine-tuning demonstrations (the tabletop base was pre-trained on seed 0's).
    demo_seed: int
    #: Whether the family's variants want conflicting behaviour under the same observations.
    conflicting: bool
    settings: FineTuneSettings


#: Settings from the measured sweep (``python -m sim_eval.sweep``; docs/sim_eval.md, "Choosing the settings"):
#: per family, the cheapest expert setting (steps, then size) within noise of the best validation
#: success, and likewise the full fine-tuning learning rate at those steps. Every approach of a
#: family trains the same steps per task.
FAMILIES: dict[str, Family] = {
    "coral-tabletop": Family(
        "coral-tabletop",
        demo_seed=1,
        conflicting=False,
        settings=FineTuneSettings(
            steps_per_task=50,
            expert_lr=2e-3,
            full_lr=5e-4,
            rank=4,
            alpha=8.0,
            targets=("q_proj", "k_proj", "v_proj", "o_proj"),
        ),
    ),
    "coral-doors": Family(
        "coral-doors",
        demo_seed=0,
        conflicting=True,
        settings=FineTuneSettings(
            steps_per_task=200,
            expert_lr=4e-3,
            full_lr=5e-4,
            rank=4,
            alpha=8.0,
            targets=("q_proj", "k_proj", "v_proj", "o_proj", "fc1", "fc2"),
        ),
    ),
}


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of one demo run. The defaults are the full demo; :meth:`quick` is the smoke test."""

    families: tuple[str, ...] = ("coral-tabletop", "coral-doors")
    tasks_per_family: int = 0  # 0: every task of each family
    episodes_per_task: int = 30  # demonstrations, pre-training and fine-tuning alike
    d_model: int = 64
    base_steps: int = 1500
    base_batch_size: int = 64
    seeds: tuple[int, ...] = (0, 1, 2)
    eval_episodes: int = 40  # per task and training seed
    workers: int = 2
    settings: dict[str, FineTuneSettings] = field(
        default_factory=lambda: {f.suite: f.settings for f in FAMILIES.values()}
    )

    @classmethod
    def quick(cls) -> DemoConfig:
        small = FineTuneSettings(steps_per_task=15, batch_size=16)
        return cls(
            tasks_per_family=2,
            episodes_per_task=5,
            d_model=32,
            base_steps=60,
            base_batch_size=16,
            seeds=(0, 1),
            eval_episodes=4,
            settings={f: small for f in FAMILIES},
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "settings": {k: v.to_dict() for k, v in self.settings.items()}}


class _Timer:
    def __init__(self, out: Callable[[str], None]) -> None:
        self.out = out
        self.start = time.perf_counter()
        self.marks: dict[str, float] = {}
        self._last = self.start

    def step(self, name: str) -> None:
        now = time.perf_counter()
        self.marks[name] = now - self._last
        self.out(f"[{now - self.start:6.1f}s] {name} done ({now - self._last:.1f}s)")
        self._last = now

    @property
    def total(self) -> float:
        return time.perf_counter() - self.start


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


def _register_backbone(
    client: Any, url: str, token: str, *, backbone_hash: str, name: str, param_count: int, size_bytes: int
) -> None:
    body = {
        "hash": backbone_hash,
        "name": name,
        "architecture": "sim_eval.policy.CoralPolicy",
        "param_count": param_count,
        "size_bytes": size_bytes,
    }
    register = getattr(client, "register_backbone", None) or getattr(client, "create_backbone", None)
    if register is not None:
        try:
            register(**body)
            return
        except TypeError:
            pass
    import httpx  # the documented API, if this client has no backbone call

    r = httpx.post(f"{url}/api/v1/backbones", json=body, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    if r.status_code not in (200, 201, 409):
        raise ConfigError(f"POST /backbones answered {r.status_code}: {r.text[:300]}", field="backbone")


def pretrain_base(
    work: Path,
    *,
    d_model: int,
    steps: int,
    episodes_per_task: int,
    batch_size: int,
    log: Callable[[str], None] = print,
) -> tuple[Path, Any]:
    """Record the tabletop's pre-training demonstrations and pre-train the base; returns its path and model.

    The tokenizer's vocabulary covers every family's instructions: the base knows the
    words of a door task, as a VLA's language model would, but has never acted on them.
    """
    from sim_eval.demonstrations import record_demos
    from sim_eval.policy import save_policy
    from sim_eval.suites import get_suite
    from sim_eval.train import train_base

    demos = record_demos("coral-tabletop", episodes_per_task=episodes_per_task, seed=0)
    demos.save(work / "pretrain-coral-tabletop.npz")
    words = [t.instruction for f in FAMILIES for t in get_suite(f).tasks()]
    base, res = train_base(demos, steps=steps, batch_size=batch_size, d_model=d_model, vocabulary=words)
    log(f"  base: {len(demos)} samples, loss {res.first_loss:.3f} -> {res.last_loss:.3f} in {res.seconds:.0f}s")
    return save_policy(base, work / "base.safetensors"), base


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@dataclass(frozen=True)
class _Plan:
    """What one demo run works on: its sizes, folders and the tasks of each family."""

    cfg: DemoConfig
    root: Path
    work: Path
    suites: dict[str, Any]
    tasks: dict[str, list[str]]


def run_demo(
    data_dir: Path | None = None,
    *,
    config: DemoConfig | None = None,
    out: Callable[[str], None] = print,
    results: Path | None = None,
) -> dict[str, Any]:
    """Run the whole loop; returns the summary (also written to ``<data_dir>/demo-results.json`` and ``results``)."""
    import torch

    from manager.client import RegistryClient
    from sim_eval.compat import backbone_hash
    from sim_eval.policy import count_parameters

    torch.set_num_threads(1)
    timer = _Timer(out)
    plan = _plan(data_dir, config or DemoConfig())
    cfg = plan.cfg
    out(
        f"coral demo: {', '.join(f'{len(plan.tasks[f])} tasks of {f}' for f in cfg.families)}, training seeds "
        f"{list(cfg.seeds)}, {cfg.eval_episodes} episodes per task and seed; data in {plan.root}"
    )

    registry = LocalRegistry(plan.root / "registry").start()
    try:
        token = registry.token("admin")
        client = RegistryClient(registry.url, token=token)
        timer.step(f"registry up at {registry.url}")

        base_path, base = pretrain_base(
            plan.work,
            d_model=cfg.d_model,
            steps=cfg.base_steps,
            episodes_per_task=cfg.episodes_per_task,
            batch_size=cfg.base_batch_size,
            log=out,
        )
        h = backbone_hash(base)
        _register_backbone(
            client,
            registry.url,
            token,
            backbone_hash=h,
            name="coral-demo-base",
            param_count=count_parameters(base),
            size_bytes=base_path.stat().st_size,
        )
        timer.step(f"base pre-trained on coral-tabletop ({count_parameters(base)} params), backbone {h[:12]}")

        demo_paths = _record_finetune_demos(plan)
        timer.step(
            "fine-tuning demonstrations recorded ("
            + ", ".join(f"{f}: {cfg.episodes_per_task} episodes x {len(plan.tasks[f])} tasks" for f in cfg.families)
            + ")"
        )

        trained = _train_all(plan, base_path, demo_paths, h, timer)
        outcomes, jobs_posted = _evaluate_all(plan, client, registry.url, token, base_path, h, trained, timer)
        families = _family_results(plan, base_path, trained, outcomes)
        summary = _summary(plan, families, h, registry.url, jobs_posted, timer)
        _write_and_print(plan, families, summary, results, out)
        return summary
    finally:
        registry.stop()


def _plan(data_dir: Path | None, cfg: DemoConfig) -> _Plan:
    from sim_eval.suites import get_suite

    root = Path(data_dir) if data_dir else Path(tempfile.mkdtemp(prefix="coral-demo-"))
    root.mkdir(parents=True, exist_ok=True)
    work = root / "sim"
    work.mkdir(parents=True, exist_ok=True)
    suites = {f: get_suite(f) for f in cfg.families}
    tasks = {f: [t.name for t in s.tasks()][: cfg.tasks_per_family or None] for f, s in suites.items()}
    return _Plan(cfg, root, work, suites, tasks)


def _record_finetune_demos(plan: _Plan) -> dict[str, Path]:
    from sim_eval.demonstrations import record_demos

    demo_paths: dict[str, Path] = {}
    for f in plan.cfg.families:
        d = record_demos(
            f, tasks=plan.tasks[f], episodes_per_task=plan.cfg.episodes_per_task, seed=FAMILIES[f].demo_seed
        )
        demo_paths[f] = d.save(plan.work / f"finetune-{f}.npz")
    return demo_paths


#: family -> approach -> training seed -> what :func:`sim_eval.comparison.train_approach` returned.
_Trained = dict[str, dict[str, dict[int, dict[str, Any]]]]
#: family -> approach -> training seed -> task -> its success rate.
_Outcomes = dict[str, dict[str, dict[int, dict[str, "Rate"]]]]


def _train_all(plan: _Plan, base_path: Path, demo_paths: dict[str, Path], h: str, timer: _Timer) -> _Trained:
    """Every approach of every family and seed, in worker processes."""
    from sim_eval.comparison import TRAINED, train_approach

    cfg = plan.cfg
    # Longest runs first, so the last one to finish is short.
    jobs = [(f, a, s) for a in ("sequential", "joint", "independent", "coral") for f in cfg.families for s in cfg.seeds]
    trained: _Trained = {f: {a: {} for a in TRAINED} for f in cfg.families}
    with ProcessPoolExecutor(max(1, cfg.workers), mp_context=multiprocessing.get_context("spawn")) as trainer:
        futures = {
            (f, a, s): trainer.submit(
                train_approach,
                a,
                f,
                str(base_path),
                str(demo_paths[f]),
                str(plan.work / f),
                plan.tasks[f],
                cfg.settings[f].to_dict(),
                s,
                h,
            )
            for f, a, s in jobs
        }
        for (f, a, s), fut in futures.items():
            trained[f][a][s] = fut.result()
    timer.step(
        f"{len(jobs)} fine-tuning runs ({len(cfg.families)} families x {len(TRAINED)} approaches x "
        f"{len(cfg.seeds)} seeds), {max(1, cfg.workers)} processes"
    )
    return trained


def _evaluate_all(
    plan: _Plan,
    client: Any,
    registry_url: str,
    token: str,
    base_path: Path,
    h: str,
    trained: _Trained,
    timer: _Timer,
) -> tuple[_Outcomes, dict[str, Any]]:
    """The first seed's experts through the registry and the evaluation job, everything else locally, on one pool."""
    from sim_eval.comparison import APPROACHES
    from sim_eval.jobs import RolloutPool

    cfg = plan.cfg
    pool = RolloutPool(cfg.workers)
    outcomes: _Outcomes = {f: {a: {} for a in APPROACHES} for f in cfg.families}
    try:
        expert_ids = _push_first_seed(plan, client, h, trained)
        timer.step(f"{sum(len(v) for v in expert_ids.values())} experts of seed {cfg.seeds[0]} pushed")
        jobs_posted = _run_eval_jobs(plan, pool, registry_url, token, base_path, h, expert_ids, outcomes)
        timer.step(
            f"evaluation jobs: base + seed-{cfg.seeds[0]} experts x {cfg.eval_episodes} episodes, "
            "posted to the registry"
        )
        pending = _evaluate_locally(plan, pool, base_path, h, trained, outcomes)
        timer.step(f"{pending} local evaluations on the same episode seeds per training seed")
    finally:
        pool.close()
    return outcomes, jobs_posted


def _push_first_seed(plan: _Plan, client: Any, h: str, trained: _Trained) -> dict[str, dict[str, int]]:
    """The first seed's experts go to the registry and are evaluated by the evaluation job, the robot's path."""
    first = plan.cfg.seeds[0]
    expert_ids: dict[str, dict[str, int]] = {}
    for f in plan.cfg.families:
        expert_ids[f] = {}
        suite_tasks = plan.suites[f].tasks()
        for t in plan.tasks[f]:
            path = trained[f]["coral"][first]["files"][t]
            instruction = suite_tasks[[x.name for x in suite_tasks].index(t)].instruction
            record = client.push_expert(
                path,
                task_instruction=instruction,
                backbone_hash=h,
                alpha=plan.cfg.settings[f].alpha,
                name=t,
                tags=(f, "demo"),
            )
            expert_ids[f][t] = int(record["id"])
    return expert_ids


def _run_eval_jobs(
    plan: _Plan,
    pool: Any,
    registry_url: str,
    token: str,
    base_path: Path,
    h: str,
    expert_ids: dict[str, dict[str, int]],
    outcomes: _Outcomes,
) -> dict[str, Any]:
    """``coral-eval run`` on each family's pushed experts (route, merge, roll out, post); what each posted."""
    from sim_eval.comparison import episode_seeds
    from sim_eval.jobs import EvalConfig, run_job
    from sim_eval.stats import Rate

    cfg, first = plan.cfg, plan.cfg.seeds[0]
    jobs_posted: dict[str, Any] = {}
    for f in cfg.families:
        job = run_job(
            EvalConfig(
                suite=f,
                backbone=h,
                base_model=base_path,
                experts=list(expert_ids[f].values()),
                episodes=cfg.eval_episodes,
                workers=cfg.workers,
                registry=registry_url,
                token=token,
                seed=episode_seeds(first, cfg.eval_episodes)[0],
                results=plan.root / f"eval-job-{f}.json",
                outbox=plan.root / "eval-outbox.jsonl",
                cache_dir=plan.work / "cache",
                log=lambda _m: None,
            ),
            pool=pool,
        )
        if not job.ok:
            raise RuntimeError(f"the evaluation job failed: {[e.message for e in job.experts if e.status == 'failed']}")
        outcomes[f]["base"][first] = {t: Rate(r.successes, r.episodes) for t, r in job.base.items()}
        outcomes[f]["coral"][first] = {
            e.task: Rate(e.result.successes, e.result.episodes) for e in job.experts if e.task and e.result
        }
        jobs_posted[f] = {e.task: {"expert_id": e.expert_id, "status": e.status} for e in job.experts}
    return jobs_posted


def _evaluate_locally(plan: _Plan, pool: Any, base_path: Path, h: str, trained: _Trained, outcomes: _Outcomes) -> int:
    """Everything the evaluation job did not run, on the same episode seeds per training seed; how many runs."""
    from sim_eval.comparison import APPROACHES, episode_seeds, evaluation_plan
    from sim_eval.stats import Rate

    first = plan.cfg.seeds[0]
    pending = []
    for f in plan.cfg.families:
        for a in APPROACHES:
            for s in plan.cfg.seeds:
                if a in ("base", "coral") and s == first:
                    continue
                seeds = episode_seeds(s, plan.cfg.eval_episodes)
                for ts, spec in evaluation_plan(a, trained[f].get(a, {}).get(s), plan.tasks[f], str(base_path), h):
                    pending.append((f, a, s, pool.submit(plan.suites[f], ts, seeds, spec)))
    for f, a, s, runs in pending:
        for t, eps in runs.result().items():
            outcomes[f][a].setdefault(s, {})[t] = Rate(sum(e.success for e in eps), len(eps))
    return len(pending)


def _family_results(plan: _Plan, base_path: Path, trained: _Trained, outcomes: _Outcomes) -> dict[str, FamilyResult]:
    from sim_eval.comparison import TRAINED

    cfg = plan.cfg
    families: dict[str, FamilyResult] = {}
    for f in cfg.families:
        tasks = plan.tasks[f]
        base_bytes = base_path.stat().st_size
        size = {a: int(sum(trained[f][a][s]["storage_bytes"] for s in cfg.seeds) / len(cfg.seeds)) for a in TRAINED}
        families[f] = FamilyResult(
            suite=f,
            version=plan.suites[f].version,
            tasks=tasks,
            seeds=list(cfg.seeds),
            episodes_per_seed=cfg.eval_episodes,
            outcomes=outcomes[f],
            storage_bytes={
                "base": base_bytes,
                "independent": size["independent"],
                "joint": size["joint"],
                "sequential": size["sequential"],
                "coral": base_bytes + size["coral"],
            },
            storage_what={
                "base": "one checkpoint",
                "independent": f"{len(tasks)} full checkpoints",
                "joint": "one full checkpoint",
                "sequential": "the final full checkpoint",
                "coral": f"base + {len(tasks)} experts",
            },
            training={a: trained[f][a] for a in TRAINED},
            conflicting=FAMILIES[f].conflicting,
        )
    return families


def _summary(
    plan: _Plan,
    families: dict[str, FamilyResult],
    h: str,
    registry_url: str,
    jobs_posted: dict[str, Any],
    timer: _Timer,
) -> dict[str, Any]:
    from sim_eval.demonstrations import EVAL_SEED_BASE

    return {
        "config": plan.cfg.to_dict(),
        "families": {f: r.to_dict() for f, r in families.items()},
        "backbone_hash": h,
        "registry": registry_url,
        "data_dir": str(plan.root),
        "posted": jobs_posted,
        "timings_s": timer.marks,
        "wall_s": timer.total,
        "cpu": _cpu_model(),
        "cpus": os.cpu_count(),
        "load_average_end": list(os.getloadavg()),
        "eval_seed_base": EVAL_SEED_BASE,
    }


def _write_and_print(
    plan: _Plan,
    families: dict[str, FamilyResult],
    summary: dict[str, Any],
    results: Path | None,
    out: Callable[[str], None],
) -> None:
    from manager.fs import atomic_write
    from sim_eval.comparison import format_family

    text = json.dumps(summary, indent=2).encode()
    atomic_write(plan.root / "demo-results.json", text)
    if results is not None:
        atomic_write(results, text)
    for f in plan.cfg.families:
        for line in format_family(families[f]):
            out(line)
    out("")
    load = summary["load_average_end"]
    out(
        f"wall time {summary['wall_s']:.0f}s on {summary['cpus']} CPUs ({summary['cpu']}), load average at the end "
        f"{', '.join(f'{x:.1f}' for x in load)} (1, 5, 15 min)"
    )


# ============================================================================ CLI
def cmd_demo(args: argparse.Namespace) -> int:
    # A SIGTERM (a CI timeout, `kill`) unwinds like Ctrl-C, so the registry subprocess is stopped too.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    cfg = DemoConfig.quick() if args.quick else DemoConfig()
    if args.workers is not None:
        if args.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {args.workers}", field="workers")
        cfg = DemoConfig(
            **{
                **asdict(cfg),
                "workers": args.workers,
                "settings": cfg.settings,
                "families": cfg.families,
                "seeds": cfg.seeds,
            }
        )
    results = Path(args.results) if args.results else None
    if results is not None and not results.parent.is_dir():
        raise ConfigError(
            f"--results {results}: the folder {results.parent} does not exist",
            field="results",
            fix="Create the folder first, or name a file in an existing one.",
        )
    run_demo(Path(args.data_dir) if args.data_dir else None, config=cfg, results=results)
    return 0


@click.command(
    "demo",
    cls=Command,
    short_help="The whole CORAL loop on coral-tabletop and coral-doors, end to end.",
    help="Run the whole CORAL loop on coral-tabletop and coral-doors and print the comparison tables.",
    epilog=examples("coral demo --quick", "coral demo --data-dir ./demo-run --workers 4 --results demo.json"),
)
@click.option("--data-dir", help="where the registry, demonstrations and checkpoints go (default: a new temp dir)")
@click.option("--quick", is_flag=True, help="a 1-2 minute smoke version (2 tasks per family, 2 seeds, tiny model)")
@click.option("--workers", type=int, default=None, help="training and evaluation processes (default 2)")
@click.option(
    "--results", metavar="FILE", help="also write the tables (per task, means, intervals, claims) as JSON here"
)
def demo_command(**options: Any) -> int:
    """``coral demo``: added to ``coral`` by the ``coral.commands`` entry point ``demo``."""
    return cmd_demo(argparse.Namespace(**options))


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return run_cli(demo_command, argv, prog="python -m sim_eval.demo")
    except CoralError as exc:
        print(f"coral demo: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
