"""``coral-eval record-demos`` and ``train-*``: oracle demonstrations, the base policy, LoRA experts, baselines."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from manager.cli_support import Command, examples
from sim_eval.cli.options import REGISTRY, TASKS, TOKEN, common_options, log, set_threads, train_options


@click.command(
    "record-demos",
    cls=Command,
    help="Record oracle demonstrations (.npz).",
    epilog=examples(
        "coral-eval record-demos --out demos.npz",
        "coral-eval record-demos --out demos.npz --episodes-per-task 40 --tasks push-red-left push-blue-right --seed 1",
    ),
)
@common_options()
@click.option("--out", required=True, metavar="FILE")
@click.option("--episodes-per-task", type=int, default=30, show_default=True)
@TASKS
def record_demos_command(
    suite: str, threads: int, seed: int, out: str, episodes_per_task: int, tasks: tuple[str, ...]
) -> int:
    from sim_eval.demonstrations import record_demos

    demos = record_demos(suite, tasks=list(tasks) or None, episodes_per_task=episodes_per_task, seed=seed)
    demos.save(out)
    print(
        f"{len(demos)} samples from {episodes_per_task} episodes x {len(set(demos.task_ids.tolist()))} tasks -> {out}"
    )
    return 0


@click.command(
    "train-base",
    cls=Command,
    help="Pre-train the base policy on all tasks.",
    epilog=examples(
        "coral-eval train-base --demos demos.npz --out base.safetensors",
        "coral-eval train-base --demos demos.npz --out base.safetensors --steps 3000 --batch-size 128 --threads 4",
    ),
)
@train_options(batch_size=64)
@click.option("--out", required=True, metavar="FILE")
@click.option("--steps", type=int, default=1500, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--d-model", type=int, default=128, show_default=True)
def train_base_command(
    suite: str, threads: int, seed: int, demos: str, batch_size: int, out: str, steps: int, lr: float, d_model: int
) -> int:
    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import count_parameters, save_policy
    from sim_eval.train import train_base

    set_threads(threads)
    demo_set = DemoSet.load(demos)
    model, res = train_base(demo_set, steps=steps, lr=lr, batch_size=batch_size, seed=seed, log=log, d_model=d_model)
    save_policy(model, out)
    print(
        f"base: {count_parameters(model)} parameters, loss {res.first_loss:.4f} -> {res.last_loss:.4f} "
        f"in {res.seconds:.1f}s -> {out}"
    )
    return 0


@click.command(
    "train-experts",
    cls=Command,
    help="One LoRA expert per task, in the CORAL expert format.",
    epilog=examples(
        "coral-eval train-experts --base base.safetensors --demos demos.npz --out-dir experts/",
        "coral-eval train-experts --base base.safetensors --demos demos.npz --out-dir experts/ --push --token $TOKEN",
    ),
)
@train_options()
@click.option("--base", required=True, metavar="FILE", help="the base policy (train-base output)")
@click.option("--out-dir", required=True, metavar="DIR")
@click.option("--steps", type=int, default=150, show_default=True)
@click.option("--lr", type=float, default=2e-3, show_default=True)
@click.option("--rank", type=int, default=16, show_default=True)
@click.option("--alpha", type=float, default=32.0, show_default=True)
@TASKS
@click.option("--push", is_flag=True, help="upload each expert to the registry")
@REGISTRY
@TOKEN
def train_experts_command(
    suite: str,
    threads: int,
    seed: int,
    demos: str,
    batch_size: int,
    base: str,
    out_dir: str,
    steps: int,
    lr: float,
    rank: int,
    alpha: float,
    tasks: tuple[str, ...],
    push: bool,
    registry: str,
    token: str | None,
) -> int:
    from sim_eval.compat import backbone_hash
    from sim_eval.demonstrations import DemoSet
    from sim_eval.lora import write_lora_expert
    from sim_eval.policy import load_policy
    from sim_eval.train import train_expert

    set_threads(threads)
    demo_set = DemoSet.load(demos)
    base_model = load_policy(base)
    h = backbone_hash(base_model)
    folder = Path(out_dir)
    client = None
    if push:
        from manager.client import RegistryClient

        client = RegistryClient(registry, token=token)
    for task in tasks or demo_set.task_names:
        ex = train_expert(
            base_model, demo_set, task, steps=steps, lr=lr, rank=rank, alpha=alpha, batch_size=batch_size, seed=seed
        )
        path = write_lora_expert(
            folder / f"{task}.safetensors",
            ex.tensors,
            task_instruction=ex.instruction,
            backbone_hash=h,
            rank=ex.rank,
            alpha=ex.alpha,
            targets=ex.targets,
            name=task,
            tags=(demo_set.suite,),
        )
        line = (
            f"{task}: loss {ex.result.first_loss:.4f} -> {ex.result.last_loss:.4f} ({ex.result.seconds:.1f}s) -> {path}"
        )
        if client is not None:
            record = client.push_expert(
                path,
                task_instruction=ex.instruction,
                backbone_hash=h,
                alpha=ex.alpha,
                name=task,
                tags=(demo_set.suite,),
            )
            line += f" (expert id {_field(record, 'id')})"
        print(line, flush=True)
    return 0


def _field(obj: Any, name: str) -> Any:
    return obj.get(name) if isinstance(obj, dict) else getattr(obj, name, None)


@click.command(
    "train-joint",
    cls=Command,
    help="Baseline: full fine-tuning on all tasks at once.",
    epilog=examples(
        "coral-eval train-joint --base base.safetensors --demos demos.npz --out joint.safetensors",
    ),
)
@train_options()
@click.option("--base", required=True, metavar="FILE", help="the base policy (train-base output)")
@click.option("--out", required=True, metavar="FILE")
@click.option("--steps", type=int, default=1800, show_default=True, help="12 tasks x the experts' 150 steps")
@click.option("--lr", type=float, default=5e-4, show_default=True)
def train_joint_command(
    suite: str, threads: int, seed: int, demos: str, batch_size: int, base: str, out: str, steps: int, lr: float
) -> int:
    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import load_policy, save_policy
    from sim_eval.train import train_joint

    set_threads(threads)
    demo_set = DemoSet.load(demos)
    model, res = train_joint(load_policy(base), demo_set, steps=steps, lr=lr, batch_size=batch_size, seed=seed, log=log)
    save_policy(model, out)
    print(f"joint: loss {res.first_loss:.4f} -> {res.last_loss:.4f} in {res.seconds:.1f}s -> {out}")
    return 0


@click.command(
    "train-sequential",
    cls=Command,
    help="Baseline: full fine-tuning task after task.",
    epilog=examples(
        "coral-eval train-sequential --base base.safetensors --demos demos.npz --out-dir seq/",
        "coral-eval train-sequential --base base.safetensors --demos demos.npz --out-dir seq/ --steps-per-task 200",
    ),
)
@train_options()
@click.option("--base", required=True, metavar="FILE", help="the base policy (train-base output)")
@click.option("--out-dir", required=True, metavar="DIR")
@click.option("--steps-per-task", type=int, default=100, show_default=True)
@click.option("--lr", type=float, default=5e-4, show_default=True)
@TASKS
def train_sequential_command(
    suite: str,
    threads: int,
    seed: int,
    demos: str,
    batch_size: int,
    base: str,
    out_dir: str,
    steps_per_task: int,
    lr: float,
    tasks: tuple[str, ...],
) -> int:
    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import load_policy, save_policy
    from sim_eval.train import train_sequential

    set_threads(threads)
    demo_set = DemoSet.load(demos)
    order = list(tasks) or demo_set.task_names
    folder = Path(out_dir)

    def stage(i: int, task: str, model: Any) -> None:
        save_policy(model, folder / f"stage{i:02d}-{task}.safetensors")
        print(f"stage {i}: {task} -> {folder / f'stage{i:02d}-{task}.safetensors'}", flush=True)

    model, _ = train_sequential(
        load_policy(base),
        demo_set,
        order,
        steps_per_task=steps_per_task,
        lr=lr,
        batch_size=batch_size,
        seed=seed,
        on_stage=stage,
    )
    save_policy(model, folder / "final.safetensors")
    print(f"final model -> {folder / 'final.safetensors'}")
    return 0
