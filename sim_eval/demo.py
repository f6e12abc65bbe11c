"""``coral demo``: the whole CORAL loop on this machine, end to end, in one command.

1. start a registry on the embedded default (``coral serve``: SQLite + a local
   blob folder in the data dir) and make an admin token;
2. record oracle demonstrations of every ``coral-tabletop`` task;
3. pre-train the base policy on all of them, register it as a backbone;
4. train one LoRA expert per task (rank 16, alpha 32, q/k/v/o of the encoder
   and the action head), push each to the registry; meanwhile, in two more
   processes, the paper's baselines: one full model fine-tuned on all tasks
   jointly (as many steps as all experts together), and one fine-tuned on the
   tasks one after the other;
5. run the evaluation job (``coral-eval run --all``: route, merge, roll out in
   worker processes, post to the registry) while the baselines finish, then
   evaluate the baselines locally on the same seeds;
6. print per task the success of the base, joint, sequential (the final model
   on every task, i.e. earlier tasks after the later ones, and each stage on
   its own task right after training it) and the CORAL experts, and the
   storage each approach needs.

Everything is seeded and runs one torch thread per process, so a rerun prints
the same table (measured: every full run printed the same table, whether the
baselines trained in series or in parallel).

``--quick`` shrinks everything (3 tasks, a small model, few steps and
episodes) into a smoke run of a minute or two, used by the tests.

This module is imported by ``coral``'s plugin loader on every ``coral``
command, so it imports nothing heavy at module level.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import click

from manager.cli_support import Command, examples, run_cli
from manager.errors import ConfigError, CoralError, RegistryUnavailableError


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of one demo run. The defaults are the full demo; :meth:`quick` is the smoke test."""

    tasks: tuple[str, ...] = ()  # empty: every task of the suite
    episodes_per_task: int = 30
    d_model: int = 128
    base_steps: int = 1500
    base_batch_size: int = 64
    expert_steps: int = 150
    joint_steps: int | None = None  # None: n_tasks * expert_steps (the experts' total compute)
    sequential_steps: int = 100
    batch_size: int = 32  # experts, joint and sequential fine-tuning
    eval_episodes: int = 20
    workers: int = 2
    parallel_training: bool = True  # baselines in a second process while the experts train
    suite: str = "coral-tabletop"

    @classmethod
    def quick(cls) -> DemoConfig:
        return cls(
            tasks=("push-red-left", "push-red-right", "push-blue-left"),
            episodes_per_task=6, d_model=32, base_steps=60, base_batch_size=16, expert_steps=30, sequential_steps=20,
            batch_size=16, eval_episodes=4, workers=2,
        )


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LocalRegistry:
    """``coral serve`` as a subprocess on a free loopback port, with its data in ``data_dir``."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = data_dir / "server.log"

    def _env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CORAL_")}
        env["CORAL_DATA_DIR"] = str(self.data_dir)
        env.setdefault("OMP_NUM_THREADS", "1")
        return env

    def start(self, timeout: float = 90.0) -> LocalRegistry:
        import httpx

        self.data_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "registry.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port), "--data-dir", str(self.data_dir)],
                env=self._env(), stdout=log, stderr=subprocess.STDOUT,
            )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RegistryUnavailableError(f"coral serve exited with {self.proc.returncode}; see {self.log_path}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RegistryUnavailableError(f"coral serve did not answer within {timeout:.0f}s; see {self.log_path}")

    def token(self, scope: str = "admin") -> str:
        res = subprocess.run(
            [sys.executable, "-m", "registry.cli", "token", "create", "--name", f"demo-{uuid.uuid4().hex[:8]}", "--scope", scope,
             "--data-dir", str(self.data_dir)],
            env=self._env(), capture_output=True, text=True, timeout=120,
        )
        if res.returncode != 0:
            raise ConfigError(f"coral token create failed: {res.stderr.strip()[-500:]}", field="token")
        return res.stdout.strip().splitlines()[-1].strip()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None


def train_joint_baseline(base_path: str, demos_path: str, out: str, steps: int, batch_size: int) -> str:
    """Joint fine-tuning from the saved base (a process entry point); returns the checkpoint path."""
    import torch

    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import load_policy, save_policy
    from sim_eval.train import train_joint

    torch.set_num_threads(1)
    joint, _ = train_joint(load_policy(base_path), DemoSet.load(demos_path), steps=steps, batch_size=batch_size)
    return str(save_policy(joint, out))


def train_sequential_baseline(
    base_path: str, demos_path: str, out_dir: str, tasks: list[str], steps_per_task: int, batch_size: int
) -> dict[str, str]:
    """Sequential fine-tuning from the saved base (a process entry point); returns each stage's checkpoint."""
    import torch

    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import load_policy, save_policy
    from sim_eval.train import train_sequential

    torch.set_num_threads(1)
    stages: dict[str, str] = {}

    def on_stage(i: int, task: str, model: Any) -> None:
        stages[task] = str(save_policy(model, Path(out_dir) / f"stage{i:02d}-{task}.safetensors"))

    train_sequential(load_policy(base_path), DemoSet.load(demos_path), tasks, steps_per_task=steps_per_task, batch_size=batch_size, on_stage=on_stage)
    return stages


def _register_backbone(client: Any, url: str, token: str, *, backbone_hash: str, name: str, param_count: int, size_bytes: int) -> None:
    body = {"hash": backbone_hash, "name": name, "architecture": "sim_eval.policy.CoralPolicy", "param_count": param_count, "size_bytes": size_bytes}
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


def _fmt_rate(x: float | None) -> str:
    return "   -  " if x is None else f"{100 * x:5.1f}%"


def _fmt_bytes(n: int) -> str:
    from manager.constants import format_size

    return format_size(n)


def run_demo(
    data_dir: Path | None = None, *, config: DemoConfig | None = None, out: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the whole loop; returns the summary (also written to ``<data_dir>/demo-results.json``)."""
    import torch

    from manager.client import RegistryClient
    from sim_eval.compat import backbone_hash
    from sim_eval.demonstrations import EVAL_SEED_BASE, record_demos
    from sim_eval.episodes import RolloutPool
    from sim_eval.jobs import EvalConfig, evaluate_checkpoint, run_job
    from sim_eval.lora import write_lora_expert
    from sim_eval.policy import count_parameters, save_policy
    from sim_eval.results import mean_rate
    from sim_eval.suites import get_suite
    from sim_eval.train import train_base, train_expert

    cfg = config or DemoConfig()
    torch.set_num_threads(1)
    root = Path(data_dir) if data_dir else Path(tempfile.mkdtemp(prefix="coral-demo-"))
    root.mkdir(parents=True, exist_ok=True)
    work = root / "sim"
    for sub in ("experts", "sequential"):
        shutil.rmtree(work / sub, ignore_errors=True)
        (work / sub).mkdir(parents=True, exist_ok=True)
    timer = _Timer(out)
    suite = get_suite(cfg.suite)
    tasks = list(cfg.tasks) or [t.name for t in suite.tasks()]
    out(f"coral demo: {len(tasks)} tasks of {suite.name} {suite.version}, data in {root}")

    registry = LocalRegistry(root / "registry").start()
    try:
        token = registry.token("admin")
        client = RegistryClient(registry.url, token=token)
        timer.step(f"registry up at {registry.url}")

        demos = record_demos(cfg.suite, tasks=tasks, episodes_per_task=cfg.episodes_per_task, seed=0)
        demos.save(work / "demos.npz")
        timer.step(f"{len(demos)} demonstration samples recorded ({cfg.episodes_per_task} episodes x {len(tasks)} tasks)")

        base, res = train_base(demos, steps=cfg.base_steps, batch_size=cfg.base_batch_size, d_model=cfg.d_model)
        base_path = save_policy(base, work / "base.safetensors")
        h = backbone_hash(base)
        _register_backbone(client, registry.url, token, backbone_hash=h, name=f"{cfg.suite}-base", param_count=count_parameters(base), size_bytes=base_path.stat().st_size)
        timer.step(f"base pre-trained ({count_parameters(base)} params, loss {res.first_loss:.3f} -> {res.last_loss:.3f}), backbone {h[:12]}")

        # The two baselines train in two more processes while the experts train and are evaluated here.
        joint_steps = cfg.joint_steps or cfg.expert_steps * len(tasks)
        joint_args = (str(base_path), str(work / "demos.npz"), str(work / "joint.safetensors"), joint_steps, cfg.batch_size)
        seq_args = (str(base_path), str(work / "demos.npz"), str(work / "sequential"), tasks, cfg.sequential_steps, cfg.batch_size)
        trainer = ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) if cfg.parallel_training else None
        joint_future = trainer.submit(train_joint_baseline, *joint_args) if trainer is not None else None
        seq_future = trainer.submit(train_sequential_baseline, *seq_args) if trainer is not None else None
        pool = RolloutPool(cfg.workers)
        try:
            expert_files: dict[str, Path] = {}
            expert_ids: dict[str, int] = {}
            for task in tasks:
                ex = train_expert(base, demos, task, steps=cfg.expert_steps, batch_size=cfg.batch_size)
                path = write_lora_expert(
                    work / "experts" / f"{task}.safetensors", ex.tensors, task_instruction=ex.instruction, backbone_hash=h,
                    rank=ex.rank, alpha=ex.alpha, targets=ex.targets, name=task, tags=(cfg.suite, "demo"),
                )
                record = client.push_expert(path, task_instruction=ex.instruction, backbone_hash=h, alpha=ex.alpha, name=task, tags=(cfg.suite, "demo"))
                expert_files[task] = path
                expert_ids[task] = int(record["id"])
            timer.step(f"{len(tasks)} LoRA experts trained and pushed")

            job = run_job(EvalConfig(
                suite=cfg.suite, backbone=h, base_model=base_path, all_experts=True, episodes=cfg.eval_episodes,
                workers=cfg.workers, registry=registry.url, token=token, seed=EVAL_SEED_BASE,
                results=root / "eval-job.json", outbox=root / "eval-outbox.jsonl", cache_dir=work / "cache", log=out,
            ), pool=pool)
            if not job.ok:
                raise RuntimeError(f"the evaluation job failed: {[e.message for e in job.experts if e.status == 'failed']}")
            timer.step(f"evaluation job: base + {len(job.experts)} experts x {cfg.eval_episodes} episodes, posted to the registry")

            joint_path = Path(joint_future.result() if joint_future is not None else train_joint_baseline(*joint_args))
            stage_names = seq_future.result() if seq_future is not None else train_sequential_baseline(*seq_args)
            stage_paths = {t: Path(p) for t, p in stage_names.items()}
            seq_path = stage_paths[tasks[-1]]
            timer.step(
                f"baselines trained{' (in parallel)' if trainer is not None else ''}: joint ({joint_steps} steps on all tasks), "
                f"sequential ({cfg.sequential_steps} steps per task, {len(tasks)} stages)"
            )

            common = {"suite": cfg.suite, "tasks": tasks, "episodes": cfg.eval_episodes, "seed": EVAL_SEED_BASE, "pool": pool}
            joint_res = evaluate_checkpoint(joint_path, **common)  # type: ignore[arg-type]
            seq_res = evaluate_checkpoint(seq_path, **common)  # type: ignore[arg-type]
            seq_own = {
                t: evaluate_checkpoint(stage_paths[t], **{**common, "tasks": [t]})[t]  # type: ignore[arg-type]
                for t in tasks
            }
            timer.step("baselines evaluated on the same seeds")
        finally:
            pool.close()
            if trainer is not None:
                trainer.shutdown(wait=True, cancel_futures=True)

        posted = {e.task: e for e in job.experts}
        rows: list[dict[str, Any]] = []
        for t in tasks:
            e = posted.get(t)
            rows.append({
                "task": t,
                "base": job.base[t].success_rate,
                "joint": joint_res[t].success_rate,
                "sequential_final": seq_res[t].success_rate,
                "sequential_own_stage": seq_own[t].success_rate,
                "coral": e.result.success_rate if e and e.result else None,
                "expert_id": expert_ids[t],
                "status": e.status if e else "missing",
            })
        base_bytes = base_path.stat().st_size
        expert_bytes = sum(p.stat().st_size for p in expert_files.values())
        storage = {
            "base": base_bytes,
            "coral": base_bytes + expert_bytes,
            "coral_experts_only": expert_bytes,
            "joint": joint_path.stat().st_size,
            "sequential_all_stages": sum(p.stat().st_size for p in stage_paths.values()),
            "sequential_final": seq_path.stat().st_size,
        }
        means = {
            "base": mean_rate(job.base),
            "joint": mean_rate(joint_res),
            "sequential_final": mean_rate(seq_res),
            "sequential_own_stage": mean_rate(seq_own),
            "coral": sum(float(r["coral"] or 0.0) for r in rows) / len(rows),
        }
        summary = {
            "config": asdict(cfg), "tasks": tasks, "rows": rows, "mean": means, "storage_bytes": storage,
            "timings_s": timer.marks, "wall_s": timer.total, "backbone_hash": h, "registry": registry.url,
            "data_dir": str(root), "episodes": cfg.eval_episodes, "load_average_end": list(os.getloadavg()),
            "cpus": os.cpu_count(),
        }
        (root / "demo-results.json").write_text(json.dumps(summary, indent=2))
        for line in format_table(summary):
            out(line)
        return summary
    finally:
        registry.stop()


def format_table(summary: dict[str, Any]) -> list[str]:
    """The demo's table (also what docs/sim_eval.md shows)."""
    n = summary["episodes"]
    lines = [
        "",
        f"Success over {n} seeded episodes per task (same seeds for every approach)",
        f"{'task':<20} {'base':>7} {'joint':>7} {'seq.final':>9} {'seq.own':>8} {'CORAL':>7}",
    ]
    for r in summary["rows"]:
        lines.append(
            f"{r['task']:<20} {_fmt_rate(r['base']):>7} {_fmt_rate(r['joint']):>7} {_fmt_rate(r['sequential_final']):>9} "
            f"{_fmt_rate(r['sequential_own_stage']):>8} {_fmt_rate(r['coral']):>7}"
        )
    m = summary["mean"]
    lines.append(
        f"{'mean':<20} {_fmt_rate(m['base']):>7} {_fmt_rate(m['joint']):>7} {_fmt_rate(m['sequential_final']):>9} "
        f"{_fmt_rate(m['sequential_own_stage']):>8} {_fmt_rate(m['coral']):>7}"
    )
    s = summary["storage_bytes"]
    k = len(summary["rows"])
    lines += [
        "",
        "Storage",
        f"  CORAL: base + {k} experts      {_fmt_bytes(s['coral']):>10}  (experts alone {_fmt_bytes(s['coral_experts_only'])})",
        f"  joint: one full checkpoint    {_fmt_bytes(s['joint']):>10}",
        f"  sequential: {k} full checkpoints {_fmt_bytes(s['sequential_all_stages']):>8}  (final model only {_fmt_bytes(s['sequential_final'])}, which forgets)",
        "",
        f"wall time {summary['wall_s']:.0f}s on {summary.get('cpus')} CPUs, load average at the end "
        f"{', '.join(f'{x:.1f}' for x in summary.get('load_average_end', []))} (1, 5, 15 min)",
    ]
    return lines


# ============================================================================ CLI
def cmd_demo(args: argparse.Namespace) -> int:
    # A SIGTERM (a CI timeout, `kill`) unwinds like Ctrl-C, so the registry subprocess is stopped too.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    cfg = DemoConfig.quick() if args.quick else DemoConfig()
    if args.workers is not None:
        cfg = DemoConfig(**{**asdict(cfg), "workers": args.workers, "tasks": tuple(cfg.tasks)})
    run_demo(Path(args.data_dir) if args.data_dir else None, config=cfg)
    return 0


@click.command("demo", cls=Command, short_help="The whole CORAL loop on coral-tabletop, end to end.",
               help="Run the whole CORAL loop on coral-tabletop and print the comparison table.",
               epilog=examples("coral demo --quick", "coral demo --data-dir ./demo-run --workers 4"))
@click.option("--data-dir", help="where the registry, demonstrations and checkpoints go (default: a new temp dir)")
@click.option("--quick", is_flag=True, help="a 1-2 minute smoke version (3 tasks, tiny model)")
@click.option("--workers", type=int, default=None, help="evaluation worker processes (default 2)")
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
