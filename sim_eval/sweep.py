"""The measured sweep behind the fine-tuning settings of ``coral demo`` (``python -m sim_eval.sweep``).

For tasks of each family it trains, from the demo's base, with every candidate
setting and each of the demo's three training seeds (a seed changes the
validation split, the batch order and the LoRA initialisation, and at a
marginal setting the initialisation alone can decide whether an expert works),
and scores each run by rollouts on *validation* episode seeds (from
:data:`VALIDATION_SEED_BASE`, never used for demonstrations or for the
evaluation that ``coral demo`` reports), so the settings are not chosen on the
numbers they are later judged by. Three stages, each from the previous one's
winner:

A. experts (LoRA rank 16 on the attention q/k/v/o): learning rate x steps per task;
B. experts at A's learning rate and steps: rank x targets (attention; attention + MLP);
C. full fine-tuning (the baselines' update) at A's steps: learning rate.

Each family gets its own winners: the tabletop base was pre-trained on its
tasks, the doors are new to it, and what suits one need not suit the other.

Every run holds out a fifth of its task's demonstration episodes and keeps the
best checkpoint by validation loss (step 0, the base itself, included), as the
demo does. A stage's winner is the cheapest setting that is not worse beyond
noise than the best one (a one-standard-error rule, here with the 95% Wilson
interval): every setting whose validation success reaches the lower end of the
best setting's interval is a candidate; of those the one with the fewest steps
per task wins, then the fewest trained numbers (the expert's size), then the
lower mean validation loss. Cheapest, because three seeds of the whole
comparison on both families must fit in ``coral demo``'s 15 minutes on two
cores, and a smaller expert is the point of CORAL. The result (every run, each
stage's table and the winners) is written as JSON; ``docs/sim_eval.md`` shows
the tables.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

VALIDATION_SEED_BASE = 20_000_000
ATTENTION = ("q_proj", "k_proj", "v_proj", "o_proj")
ATTENTION_MLP = ("q_proj", "k_proj", "v_proj", "o_proj", "fc1", "fc2")

#: Stage A's grid per family: learning rates and steps per task. The doors need 100 steps or more
#: (50 reached 58-80% in a first sweep), the tabletop's base already does its tasks, and the demo's
#: budget cannot afford 200 steps on twelve tasks.
GRID: dict[str, tuple[tuple[float, ...], tuple[int, ...]]] = {
    "coral-tabletop": ((1e-3, 2e-3, 4e-3), (50, 100)),
    "coral-doors": ((2e-3, 4e-3), (100, 200)),
}

#: The tabletop's tasks are one skill with different goals, two of them stand for the rest; the
#: door variants differ in kind, and a setting that suits one can fail another, so all six are swept.
SWEEP_TASKS = {
    "coral-tabletop": ("push-red-left", "push-green-back"),
    "coral-doors": (
        "door-push-left",
        "door-push-right",
        "door-pull-left",
        "door-pull-right",
        "button-slide-left",
        "button-slide-right",
    ),
}


@dataclass(frozen=True)
class Run:
    """One training run of the sweep."""

    stage: str
    kind: str  # "expert" | "full"
    suite: str
    task: str
    lr: float
    steps: int
    rank: int = 16
    targets: tuple[str, ...] = ATTENTION
    seed: int = 0

    @property
    def setting(self) -> tuple[Any, ...]:
        return (self.kind, self.lr, self.steps, self.rank, self.targets)


_CACHE: dict[str, Any] = {}


def validation_seeds(training_seed: int, episodes: int) -> list[int]:
    """The validation episodes of one training seed's runs (a block per seed, like the evaluation's)."""
    first = VALIDATION_SEED_BASE + 100_000 * training_seed
    return [first + i for i in range(episodes)]


def _load(data_dir: str) -> dict[str, Any]:
    if "base" not in _CACHE:
        import torch

        from sim_eval.demonstrations import DemoSet
        from sim_eval.policy import load_policy

        torch.set_num_threads(1)
        root = Path(data_dir)
        _CACHE["base"] = load_policy(root / "base.safetensors")
        _CACHE["demos"] = {s: DemoSet.load(root / f"finetune-{s}.npz") for s in SWEEP_TASKS}
    return _CACHE


def run_one(data_dir: str, run: Run, episodes: int, batch_size: int) -> dict[str, Any]:
    """Train one setting on one task and score it by validation rollouts (a process entry point)."""
    from sim_eval.comparison import lora_policy
    from sim_eval.rollout import TorchChunkPolicy, rollout
    from sim_eval.suites import get_suite
    from sim_eval.train import train_expert, train_independent

    cache = _load(data_dir)
    base = cache["base"]
    train, val = cache["demos"][run.suite].split_validation(0.2, seed=run.seed)
    start = time.perf_counter()
    if run.kind == "expert":
        ex = train_expert(
            base,
            train,
            run.task,
            steps=run.steps,
            lr=run.lr,
            rank=run.rank,
            alpha=2.0 * run.rank,
            batch_size=batch_size,
            targets=run.targets,
            val=val,
            seed=run.seed,
        )
        model, result = lora_policy(base, ex.tensors, rank=ex.rank, alpha=ex.alpha, targets=ex.targets), ex.result
    else:
        model, result = train_independent(
            base,
            train,
            run.task,
            steps=run.steps,
            lr=run.lr,
            batch_size=batch_size,
            val=val,
            seed=run.seed,
        )
    seconds = time.perf_counter() - start
    seeds = validation_seeds(run.seed, episodes)
    outcomes = rollout(get_suite(run.suite), run.task, seeds, TorchChunkPolicy(model))
    return {
        **asdict(run),
        "targets": list(run.targets),
        "successes": sum(o.success for o in outcomes),
        "episodes": episodes,
        "best_step": result.best_step,
        "best_val_loss": result.best_val_loss,
        "base_val_loss": result.val_losses[0][1],
        "train_seconds": round(seconds, 2),
    }


def base_rates(data_dir: str, suite: str, task: str, episodes: int, training_seeds: Sequence[int]) -> dict[str, Any]:
    from sim_eval.rollout import TorchChunkPolicy, rollout
    from sim_eval.suites import get_suite

    base = _load(data_dir)["base"]
    successes = 0
    for s in training_seeds:
        outcomes = rollout(get_suite(suite), task, validation_seeds(s, episodes), TorchChunkPolicy(base))
        successes += sum(o.success for o in outcomes)
    return {"suite": suite, "task": task, "successes": successes, "episodes": episodes * len(training_seeds)}


def summarize(rows: Sequence[dict[str, Any]], base: Any) -> list[dict[str, Any]]:
    """One line per setting: mean validation success and loss over the sweep's tasks, per family too."""
    by: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault((r["kind"], r["lr"], r["steps"], r["rank"], tuple(r["targets"])), []).append(r)
    out = []
    for (kind, lr, steps, rank, targets), rs in by.items():
        line: dict[str, Any] = {
            "kind": kind,
            "lr": lr,
            "steps": steps,
            "rank": rank,
            "targets": list(targets),
            "successes": sum(r["successes"] for r in rs),
            "episodes": sum(r["episodes"] for r in rs),
            "success": sum(r["successes"] for r in rs) / sum(r["episodes"] for r in rs),
            "trained": trained_numbers(base, kind, rank, targets),
            "val_loss": sum(r["best_val_loss"] for r in rs) / len(rs),
            "kept_base": sum(r["best_step"] == 0 for r in rs),
        }
        for suite in SWEEP_TASKS:
            sr = [r for r in rs if r["suite"] == suite]
            if sr:
                line[suite] = sum(r["successes"] for r in sr) / sum(r["episodes"] for r in sr)
        out.append(line)
    return out


def trained_numbers(base: Any, kind: str, rank: int, targets: Sequence[str]) -> int:
    """How many numbers a run trains (and an expert stores): the LoRA pairs, or the whole model."""
    from torch import nn

    from manager.format import target_matches

    if kind == "full":
        return sum(p.numel() for p in base.parameters())
    return sum(
        rank * (m.in_features + m.out_features)
        for name, m in base.named_modules()
        if isinstance(m, nn.Linear) and any(target_matches(name, t) for t in targets)
    )


def winner(lines: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The cheapest setting not worse beyond noise than the best (see the module docstring)."""
    from sim_eval.stats import wilson

    best = max(lines, key=lambda line: line["success"])
    floor, _ = wilson(best["successes"], best["episodes"])
    candidates = [line for line in lines if line["success"] >= floor]
    return min(candidates, key=lambda line: (line["steps"], line["trained"], line["val_loss"]))


def prepare(data_dir: Path, *, d_model: int, base_steps: int, episodes_per_task: int, log: Any = print) -> None:
    """The demo's base and fine-tuning demonstrations, recorded and trained exactly as ``coral demo`` does."""
    import torch

    from sim_eval.demo import FAMILIES, pretrain_base

    torch.set_num_threads(1)
    data_dir.mkdir(parents=True, exist_ok=True)
    if not (data_dir / "base.safetensors").is_file():
        pretrain_base(
            data_dir, d_model=d_model, steps=base_steps, episodes_per_task=episodes_per_task, batch_size=64, log=log
        )
    for suite in SWEEP_TASKS:
        path = data_dir / f"finetune-{suite}.npz"
        if not path.is_file():
            from sim_eval.demonstrations import record_demos

            record_demos(suite, episodes_per_task=episodes_per_task, seed=FAMILIES[suite].demo_seed).save(path)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_eval.sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--data-dir",
        default=str(Path(tempfile.gettempdir()) / "coral-sweep"),
        help="base, demonstrations and finished runs (made if missing; a rerun skips the runs already in runs.jsonl)",
    )
    parser.add_argument("--out", default="benchmarks/results/expert_sweep.json")
    parser.add_argument("--episodes", type=int, default=40, help="validation rollouts per run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds of every setting")
    parser.add_argument("--ranks", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--full-lrs", type=float, nargs="+", default=[5e-4, 1e-3])
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from sim_eval.demo import DemoConfig

    cfg = DemoConfig()
    data_dir = Path(args.data_dir)
    started = time.perf_counter()
    prepare(data_dir, d_model=cfg.d_model, base_steps=cfg.base_steps, episodes_per_task=cfg.episodes_per_task)
    done_path = data_dir / "runs.jsonl"
    done: dict[str, dict[str, Any]] = {}
    if done_path.is_file():
        for line in done_path.read_text().splitlines():
            row = json.loads(line)
            done[row["key"]] = row
    from sim_eval.policy import load_policy

    base_model = load_policy(data_dir / "base.safetensors")
    pool = ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"))

    def key(run: Run) -> str:
        return json.dumps(
            [
                run.kind,
                run.suite,
                run.task,
                run.lr,
                run.steps,
                run.rank,
                list(run.targets),
                run.seed,
                args.episodes,
                args.batch_size,
            ]
        )

    def stage(runs: list[Run]) -> list[dict[str, Any]]:
        todo = [r for r in runs if key(r) not in done]
        futures = [(r, pool.submit(run_one, str(data_dir), r, args.episodes, args.batch_size)) for r in todo]
        for r, f in futures:
            row = {**f.result(), "key": key(r)}
            done[row["key"]] = row
            with open(done_path, "a") as fh:
                fh.write(json.dumps(row) + "\n")
        got = [{**done[key(r)], "stage": r.stage} for r in runs]
        lines = summarize(got, base_model)
        for line in sorted(lines, key=lambda x: -x["success"]):
            print(json.dumps(line), flush=True)
        return lines

    stages: dict[str, dict[str, list[dict[str, Any]]]] = {}
    winners: dict[str, dict[str, dict[str, Any]]] = {}
    try:
        base_rows = [
            pool.submit(base_rates, str(data_dir), s, t, args.episodes, args.seeds)
            for s, ts in SWEEP_TASKS.items()
            for t in ts
        ]
        bases = [f.result() for f in base_rows]
        for suite, tasks in SWEEP_TASKS.items():
            print(f"== {suite}", flush=True)
            lrs, steps_grid = GRID[suite]
            a = stage(
                [
                    Run("A", "expert", suite, t, lr, steps, seed=s)
                    for lr in lrs
                    for steps in steps_grid
                    for t in tasks
                    for s in args.seeds
                ]
            )
            wa = winner(a)
            b = stage(
                [
                    Run("B", "expert", suite, t, wa["lr"], wa["steps"], rank, targets, seed=s)
                    for rank in args.ranks
                    for targets in (ATTENTION, ATTENTION_MLP)
                    for t in tasks
                    for s in args.seeds
                ]
            )
            wb = winner(b)
            c = stage(
                [
                    Run("C", "full", suite, t, lr, wa["steps"], seed=s)
                    for lr in args.full_lrs
                    for t in tasks
                    for s in args.seeds
                ]
            )
            wc = winner(c)
            stages[suite] = {"A": a, "B": b, "C": c}
            winners[suite] = {"A": wa, "B": wb, "C": wc}
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    result = {
        "tasks": {s: list(t) for s, t in SWEEP_TASKS.items()},
        "episodes_per_run": args.episodes,
        "training_seeds": args.seeds,
        "validation_seeds": {
            str(s): [validation_seeds(s, args.episodes)[0], validation_seeds(s, args.episodes)[-1]] for s in args.seeds
        },
        "batch_size": args.batch_size,
        "base": bases,
        "stages": stages,
        "winners": winners,
        "runs": list(done.values()),
        "wall_s": round(time.perf_counter() - started, 1),
        "load_average_end": list(os.getloadavg()),
        "cpus": os.cpu_count(),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    for suite, w in winners.items():
        print(
            f"{suite}: experts lr {w['A']['lr']} steps {w['A']['steps']}, "
            f"rank {w['B']['rank']} targets {w['B']['targets']}; "
            f"full fine-tuning lr {w['C']['lr']}"
        )
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
