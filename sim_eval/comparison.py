"""The paper's comparison on one task family, with the same data and gradient steps per task for each approach.

From one pre-trained base, for each training seed:

* ``independent``: a full copy fine-tuned on each task alone (the storage-heavy
  upper bound: one full checkpoint per task);
* ``joint``: one full copy fine-tuned on all tasks at once, ``n_tasks x
  steps_per_task`` steps (so every task gets as many steps as an expert);
* ``sequential``: one full copy fine-tuned on the tasks one after the other,
  ``steps_per_task`` each; its final model is evaluated on every task, the
  earlier ones after the later ones were learnt;
* ``coral``: one LoRA expert per task on the frozen base, ``steps_per_task`` steps.

All four train on the same episodes: the seed's validation split holds out a
fifth of every task's demonstration episodes, and every run (each stage of the
sequential one) keeps its best checkpoint by the validation loss of the
tasks it trains on, the starting point included. ``base`` is the pre-trained
model as it is.

Each training seed's models are evaluated on their own block of episode seeds
(:func:`episode_seeds`); the base on every block. Per task the table pools a
seed's episodes into one success rate with its 95% Wilson interval
(:mod:`sim_eval.stats`), the mean over tasks pools all episodes of all tasks.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sim_eval.stats import Rate, compare, pooled

APPROACHES = ("base", "independent", "joint", "sequential", "coral")
TRAINED = ("coral", "independent", "joint", "sequential")
LABELS = {
    "base": "base",
    "independent": "independent full FT",
    "joint": "joint full FT",
    "sequential": "sequential full FT",
    "coral": "CORAL experts",
}
#: Episode seeds of training seed s start at EVAL_SEED_BASE + s * SEED_BLOCK.
SEED_BLOCK = 100_000


def episode_seeds(training_seed: int, episodes: int) -> list[int]:
    """The evaluation episodes of one training seed's models (disjoint blocks, all above the demonstrations')."""
    from sim_eval.demonstrations import EVAL_SEED_BASE

    if episodes > SEED_BLOCK:
        raise ValueError(f"at most {SEED_BLOCK} episodes per training seed")
    first = EVAL_SEED_BASE + training_seed * SEED_BLOCK
    return [first + i for i in range(episodes)]


@dataclass(frozen=True)
class FineTuneSettings:
    """How every approach fine-tunes (from the sweep in ``sim_eval.sweep``; ``docs/sim_eval.md`` shows it)."""

    steps_per_task: int = 100
    expert_lr: float = 2e-3
    full_lr: float = 1e-3
    rank: int = 16
    alpha: float = 32.0
    targets: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj")
    batch_size: int = 32
    val_fraction: float = 0.2
    val_every: int = 0  # 0: five measurements per run

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "targets": list(self.targets)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FineTuneSettings:
        return cls(**{**data, "targets": tuple(data["targets"])})


def lora_policy(base: Any, tensors: dict[str, Any], *, rank: int, alpha: float, targets: Sequence[str]) -> Any:
    """A copy of ``base`` running with an expert's LoRA branches (what a merged expert computes, unmerged)."""
    import torch

    from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX
    from sim_eval.lora import inject_lora

    model = copy.deepcopy(base)
    for path, layer in inject_lora(model, targets, rank=rank, alpha=alpha).items():
        layer.lora_A.data = torch.as_tensor(tensors[path + LORA_A_SUFFIX])
        layer.lora_B.data = torch.as_tensor(tensors[path + LORA_B_SUFFIX])
    return model.eval()


def train_approach(
    approach: str,
    suite: str,
    base_path: str,
    demos_path: str,
    out_dir: str,
    tasks: Sequence[str],
    settings: dict[str, Any],
    seed: int,
    backbone_hash: str,
) -> dict[str, Any]:
    """Train one approach for one training seed and write its files (a process entry point).

    Returns ``{"files": {task: path}, "best_steps": {task: step}, "seconds": s, ...}``; for
    ``joint`` and ``sequential`` every task maps to the one final checkpoint.
    """
    import torch

    from sim_eval.demonstrations import DemoSet
    from sim_eval.lora import write_lora_expert
    from sim_eval.policy import load_policy, save_policy
    from sim_eval.train import train_expert, train_independent, train_joint, train_sequential

    torch.set_num_threads(1)
    s = FineTuneSettings.from_dict(settings)
    base = load_policy(base_path)
    demos = DemoSet.load(demos_path).subset(list(tasks))
    train, val = demos.split_validation(s.val_fraction, seed=seed)
    out = Path(out_dir) / approach / f"seed{seed}"
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    best: dict[str, int] = {}
    start = time.perf_counter()
    common = {"batch_size": s.batch_size, "seed": seed, "val": val, "val_every": s.val_every}
    if approach == "coral":
        for task in tasks:
            ex = train_expert(
                base,
                train,
                task,
                steps=s.steps_per_task,
                lr=s.expert_lr,
                rank=s.rank,
                alpha=s.alpha,
                targets=s.targets,
                **common,  # type: ignore[arg-type]
            )
            files[task] = str(
                write_lora_expert(
                    out / f"{task}.safetensors",
                    ex.tensors,
                    task_instruction=ex.instruction,
                    backbone_hash=backbone_hash,
                    rank=ex.rank,
                    alpha=ex.alpha,
                    targets=ex.targets,
                    name=task,
                    tags=(suite, f"seed-{seed}"),
                )
            )
            best[task] = ex.result.best_step
    elif approach == "independent":
        for task in tasks:
            model, res = train_independent(base, train, task, steps=s.steps_per_task, lr=s.full_lr, **common)  # type: ignore[arg-type]
            files[task] = str(save_policy(model, out / f"{task}.safetensors"))
            best[task] = res.best_step
    elif approach == "joint":
        model, res = train_joint(base, train, steps=s.steps_per_task * len(tasks), lr=s.full_lr, **common)  # type: ignore[arg-type]
        path = str(save_policy(model, out / "joint.safetensors"))
        files = dict.fromkeys(tasks, path)
        best = dict.fromkeys(tasks, res.best_step)
    elif approach == "sequential":
        model, results = train_sequential(
            base,
            train,
            list(tasks),
            steps_per_task=s.steps_per_task,
            lr=s.full_lr,
            **common,  # type: ignore[arg-type]
        )
        path = str(save_policy(model, out / "final.safetensors"))
        files = dict.fromkeys(tasks, path)
        best = {t: r.best_step for t, r in zip(tasks, results, strict=True)}
    else:
        raise ValueError(f"unknown approach {approach!r}; use one of {TRAINED}")
    return {
        "approach": approach,
        "suite": suite,
        "seed": seed,
        "files": files,
        "best_steps": best,
        "kept_start": sum(v == 0 for v in best.values()),
        "seconds": round(time.perf_counter() - start, 1),
        "storage_bytes": sum(Path(p).stat().st_size for p in set(files.values())),
    }


def evaluation_plan(
    approach: str,
    trained: dict[str, Any] | None,
    tasks: Sequence[str],
    base_path: str,
    backbone_hash: str,
) -> list[tuple[list[str], Any]]:
    """``[(tasks, ModelSpec)]``: which model each task of ``approach`` is evaluated with."""
    from sim_eval.jobs import ModelSpec

    if approach == "base":
        return [(list(tasks), ModelSpec(base_path))]
    assert trained is not None
    files = trained["files"]
    if approach == "coral":
        return [([t], ModelSpec(base_path, files[t], backbone_hash)) for t in tasks]
    by_file: dict[str, list[str]] = {}
    for t in tasks:
        by_file.setdefault(files[t], []).append(t)
    return [(ts, ModelSpec(path)) for path, ts in by_file.items()]


@dataclass
class FamilyResult:
    """Successes per (approach, training seed, task) and what each approach stores."""

    suite: str
    version: str
    tasks: list[str]
    seeds: list[int]
    episodes_per_seed: int
    outcomes: dict[str, dict[int, dict[str, Rate]]]
    storage_bytes: dict[str, int]
    storage_what: dict[str, str]
    training: dict[str, dict[int, dict[str, Any]]]
    #: Whether the family's variants want conflicting behaviour under the same observations
    #: (where the paper claims experts beat joint fine-tuning).
    conflicting: bool = False

    def rate(self, approach: str, task: str) -> Rate:
        return pooled([self.outcomes[approach][s][task] for s in self.seeds])

    def mean(self, approach: str, tasks: Sequence[str] | None = None) -> Rate:
        return pooled([self.rate(approach, t) for t in (tasks or self.tasks)])

    def seed_mean(self, approach: str, seed: int, tasks: Sequence[str] | None = None) -> float:
        return pooled([self.outcomes[approach][seed][t] for t in (tasks or self.tasks)]).rate

    def to_dict(self) -> dict[str, Any]:
        return {
            "suite": self.suite,
            "suite_version": self.version,
            "conflicting": self.conflicting,
            "tasks": self.tasks,
            "seeds": self.seeds,
            "episodes_per_seed": self.episodes_per_seed,
            "episodes_per_task": self.episodes_per_seed * len(self.seeds),
            "episode_seeds": {
                str(s): [episode_seeds(s, self.episodes_per_seed)[0], episode_seeds(s, self.episodes_per_seed)[-1]]
                for s in self.seeds
            },
            "approaches": {
                a: {
                    "label": LABELS[a],
                    "tasks": {t: self.rate(a, t).to_dict() for t in self.tasks},
                    "mean": self.mean(a).to_dict(),
                    "seed_means": {str(s): self.seed_mean(a, s) for s in self.seeds},
                    "seed_successes": {
                        str(s): {t: self.outcomes[a][s][t].successes for t in self.tasks} for s in self.seeds
                    },
                    "storage_bytes": self.storage_bytes[a],
                    "storage": self.storage_what[a],
                }
                for a in APPROACHES
            },
            "training": {
                a: {str(s): {k: v for k, v in info.items() if k != "files"} for s, info in by.items()}
                for a, by in self.training.items()
            },
            "claims": family_claims(self),
        }


def family_claims(r: FamilyResult) -> list[dict[str, Any]]:
    """The comparisons the demo states as held or not held, each with its intervals."""
    claims: list[dict[str, Any]] = []
    per_task = {t: compare(r.rate("coral", t), r.rate("base", t)) for t in r.tasks}
    worse = [t for t, c in per_task.items() if c == "lower"]
    better = [t for t, c in per_task.items() if c == "higher"]
    mean_cmp = compare(r.mean("coral"), r.mean("base"))
    claims.append(
        {
            "claim": "experts >= base on their own task",
            "held": not worse and mean_cmp != "lower",
            "detail": (
                f"worse beyond noise on {len(worse)} of {len(r.tasks)} tasks"
                f"{' (' + ', '.join(worse) + ')' if worse else ''}, "
                f"better beyond noise on {len(better)}, "
                f"indistinguishable on {len(r.tasks) - len(worse) - len(better)}; "
                f"mean {r.mean('coral')} vs {r.mean('base')} ({mean_cmp})"
            ),
            "per_task": per_task,
        }
    )
    joint = compare(r.mean("coral"), r.mean("joint"))
    claims.append(
        {
            "claim": "experts >= joint fine-tuning (mean)",
            "held": joint != "lower",
            "beyond_noise": joint,
            "paper": r.conflicting,
            "detail": (
                f"CORAL {r.mean('coral')} vs joint {r.mean('joint')}: {joint}"
                + ("; the paper's claim for variants that conflict" if r.conflicting else "")
            ),
            "seed_means": {
                "coral": [r.seed_mean("coral", s) for s in r.seeds],
                "joint": [r.seed_mean("joint", s) for s in r.seeds],
            },
        }
    )
    indep = compare(r.mean("coral"), r.mean("independent"))
    claims.append(
        {
            "claim": "experts close to independent full fine-tuning (mean)",
            "held": indep != "lower",
            "beyond_noise": indep,
            "detail": f"CORAL {r.mean('coral')} vs independent {r.mean('independent')}: {indep}",
        }
    )
    earlier = r.tasks[:-1]
    if earlier:
        seq, ind, cor = r.mean("sequential", earlier), r.mean("independent", earlier), r.mean("coral", earlier)
        forgets = compare(seq, ind)
        keeps = compare(cor, seq)
        claims.append(
            {
                "claim": "sequential fine-tuning forgets the earlier tasks, experts do not",
                "held": forgets == "lower" and keeps == "higher",
                "detail": (
                    f"on the {len(earlier)} earlier tasks: sequential (final model) {seq} "
                    f"vs independent {ind} ({forgets}); "
                    f"CORAL {cor} vs sequential ({keeps}); an expert is never changed by training a later one"
                ),
            }
        )
    expert_bytes = r.storage_bytes["coral"] - r.storage_bytes["base"]
    full = r.storage_bytes["joint"]
    claims.append(
        {
            "claim": "an expert is a small fraction of a full checkpoint",
            "held": expert_bytes / len(r.tasks) < full,
            "detail": (
                f"{expert_bytes / len(r.tasks) / 1e3:.0f} kB per expert vs {full / 1e3:.0f} kB per full checkpoint "
                f"({100 * expert_bytes / len(r.tasks) / full:.0f}%); all {len(r.tasks)} tasks: base + experts "
                f"{r.storage_bytes['coral'] / 1e6:.2f} MB vs independent {r.storage_bytes['independent'] / 1e6:.2f} MB"
            ),
        }
    )
    return claims


def format_family(r: FamilyResult) -> list[str]:
    """The family's table: per task and mean, each approach's success with its 95% Wilson interval."""
    n = r.episodes_per_seed * len(r.seeds)
    width = 22
    lines = [
        "",
        f"{r.suite} {r.version}: success over {n} episodes per task "
        f"({len(r.seeds)} training seeds x {r.episodes_per_seed}), "
        "95% Wilson intervals",
        f"{'task':<20} " + " ".join(f"{LABELS[a]:>{width}}" for a in APPROACHES),
    ]
    for t in r.tasks:
        lines.append(f"{t:<20} " + " ".join(f"{r.rate(a, t)!s:>{width}}" for a in APPROACHES))
    lines.append(f"{'mean':<20} " + " ".join(f"{r.mean(a)!s:>{width}}" for a in APPROACHES))
    lines.append(
        f"{'seed means':<20} "
        + " ".join(f"{' / '.join(f'{100 * r.seed_mean(a, s):.0f}' for s in r.seeds):>{width}}" for a in APPROACHES)
    )
    lines.append(f"{'storage':<20} " + " ".join(f"{_size(r.storage_bytes[a]):>{width}}" for a in APPROACHES))
    lines.append("")
    for c in family_claims(r):
        lines.append(f"  [{'held' if c['held'] else 'NOT held'}] {c['claim']}: {c['detail']}")
    return lines


def _size(n: int) -> str:
    from manager.constants import format_size

    return format_size(n)
