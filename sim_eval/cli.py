"""``coral-eval``: record demonstrations, train the base, experts and baselines, run evaluation jobs.

::

    coral-eval tasks [--suite coral-tabletop]
    coral-eval record-demos --out demos.npz [--episodes-per-task 40] [--seed 0]
    coral-eval train-base --demos demos.npz --out base.safetensors [--steps 1500 --batch-size 64]
    coral-eval train-experts --base base.safetensors --demos demos.npz --out-dir experts/ [--steps 150]
                             [--push --registry URL --token T]
    coral-eval train-joint --base base.safetensors --demos demos.npz --out joint.safetensors [--steps 1800]
    coral-eval train-sequential --base base.safetensors --demos demos.npz --out-dir seq/ [--steps-per-task 100]
    coral-eval evaluate --model CKPT [--expert FILE] [--episodes 20] [--workers 2]   # local, posts nothing
    coral-eval run --suite coral-tabletop --backbone H (--expert ID ... | --all) --episodes N --workers W
                   --registry URL [--token T] --base-model PATH [--results out.json] [--outbox F]
                   [--ray auto|local|ray://HOST:PORT|HOST:PORT]     # episodes as Ray tasks on a cluster
    coral-eval flush [--registry URL] [--token T] [--outbox F]
    coral-eval serve-policy --base-model PATH (--registry URL | --experts-dir DIR) [--port 8765]
    coral-eval run --suite libero_spatial --policy-server ws://HOST:PORT [--expert ID ... | --tasks T ...] --episodes N

Every command prints a clear error (and exits 1) on bad input; ``run`` exits 1
if any expert's result could neither be posted nor queued; bad usage exits 2. The CLI is
click (:mod:`manager.cli_support`); ``--tasks`` takes several values (``--tasks a b``) or
repeats (``--tasks a --tasks b``).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click

from manager.cli_support import CONTEXT_SETTINGS, Group, examples, multi_value_option, run_cli
from manager.errors import ConfigError, CoralError
from sim_eval.demonstrations import EVAL_SEED_BASE

DEFAULT_REGISTRY_URL = "http://127.0.0.1:8000"
Decorator = Callable[[Callable[..., int]], Callable[..., int]]


def _threads(threads: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(threads)))


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _options(*options: Decorator) -> Decorator:
    """Several click options as one decorator, listed in the order given."""

    def apply(f: Callable[..., int]) -> Callable[..., int]:
        for option in reversed(options):
            f = option(f)
        return f

    return apply


def _common(seed_default: Any = 0) -> Decorator:
    return _options(
        click.option(
            "--suite", default="coral-tabletop", show_default=True, help="suite name (coral-eval tasks lists its tasks)"
        ),
        click.option("--threads", type=int, default=1, show_default=True, help="torch intra-op threads (pinned)"),
        click.option("--seed", type=int, default=seed_default, show_default=True),
    )


def _train(batch_size: int = 32) -> Decorator:
    return _options(
        _common(),
        click.option("--demos", required=True, metavar="FILE", help="demonstrations (record-demos output)"),
        click.option("--batch-size", type=int, default=batch_size, show_default=True),
    )


_TASKS = multi_value_option("--tasks", metavar="TASK...", help="the suite tasks to use (default: all)")
_EVAL = _options(
    click.option("--suite", default="coral-tabletop", show_default=True),
    click.option("--episodes", type=int, default=20, show_default=True),
    click.option("--workers", type=int, default=2, show_default=True, help="worker processes (0: in this process)"),
    click.option(
        "--seed",
        type=int,
        default=EVAL_SEED_BASE,
        show_default=True,
        help="first episode seed (episodes use seed, seed+1, ...)",
    ),
    click.option(
        "--execute",
        type=int,
        default=4,
        show_default=True,
        help="actions of each predicted chunk run before re-planning",
    ),
    click.option(
        "--ray",
        metavar="ADDRESS",
        help="run the episode batches as Ray tasks: auto, local, ray://HOST:PORT or HOST:PORT (pip install "
        "'coral-registry[ray]'); --workers is then the batches per task, and the same --workers gives the same result",
    ),
)
_REGISTRY = click.option(
    "--registry",
    envvar="CORAL_REGISTRY_URL",
    default=DEFAULT_REGISTRY_URL,
    show_default=True,
    metavar="URL",
    help="the registry (CORAL_REGISTRY_URL)",
)
_TOKEN = click.option("--token", envvar="CORAL_TOKEN", help="bearer token (CORAL_TOKEN)")

cli = Group(
    "coral-eval",
    help="CORAL simulated evaluation and training.",
    context_settings=CONTEXT_SETTINGS,
    epilog=examples(
        "coral-eval record-demos --out demos.npz",
        "coral-eval train-base --demos demos.npz --out base.safetensors",
        "coral-eval train-experts --base base.safetensors --demos demos.npz --out-dir experts/ --push",
        "coral-eval run --all --base-model base.safetensors --episodes 20 "
        "--registry http://127.0.0.1:8000 --token $TOKEN",
    ),
)


# ============================================================================ commands
@cli.command(
    "tasks",
    help="List the suite's tasks (name, step limit, instruction).",
    epilog=examples(
        "coral-eval tasks",
        "coral-eval tasks --suite libero_spatial",
    ),
)
@_common()
def tasks_command(suite: str, threads: int, seed: int) -> int:
    from sim_eval.suites import get_suite

    found = get_suite(suite)
    print(f"# {found.name} {found.version}")
    for t in found.tasks():
        print(f"{t.name}\t{t.max_steps}\t{t.instruction}")
    return 0


@cli.command(
    "record-demos",
    help="Record oracle demonstrations (.npz).",
    epilog=examples(
        "coral-eval record-demos --out demos.npz",
        "coral-eval record-demos --out demos.npz --episodes-per-task 40 --tasks push-red-left push-blue-right --seed 1",
    ),
)
@_common()
@click.option("--out", required=True, metavar="FILE")
@click.option("--episodes-per-task", type=int, default=30, show_default=True)
@_TASKS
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


@cli.command(
    "train-base",
    help="Pre-train the base policy on all tasks.",
    epilog=examples(
        "coral-eval train-base --demos demos.npz --out base.safetensors",
        "coral-eval train-base --demos demos.npz --out base.safetensors --steps 3000 --batch-size 128 --threads 4",
    ),
)
@_train(batch_size=64)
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

    _threads(threads)
    demo_set = DemoSet.load(demos)
    model, res = train_base(demo_set, steps=steps, lr=lr, batch_size=batch_size, seed=seed, log=_log, d_model=d_model)
    save_policy(model, out)
    print(
        f"base: {count_parameters(model)} parameters, loss {res.first_loss:.4f} -> {res.last_loss:.4f} "
        f"in {res.seconds:.1f}s -> {out}"
    )
    return 0


@cli.command(
    "train-experts",
    help="One LoRA expert per task, in the CORAL expert format.",
    epilog=examples(
        "coral-eval train-experts --base base.safetensors --demos demos.npz --out-dir experts/",
        "coral-eval train-experts --base base.safetensors --demos demos.npz --out-dir experts/ --push --token $TOKEN",
    ),
)
@_train()
@click.option("--base", required=True, metavar="FILE", help="the base policy (train-base output)")
@click.option("--out-dir", required=True, metavar="DIR")
@click.option("--steps", type=int, default=150, show_default=True)
@click.option("--lr", type=float, default=2e-3, show_default=True)
@click.option("--rank", type=int, default=16, show_default=True)
@click.option("--alpha", type=float, default=32.0, show_default=True)
@_TASKS
@click.option("--push", is_flag=True, help="upload each expert to the registry")
@_REGISTRY
@_TOKEN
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

    _threads(threads)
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


@cli.command(
    "train-joint",
    help="Baseline: full fine-tuning on all tasks at once.",
    epilog=examples(
        "coral-eval train-joint --base base.safetensors --demos demos.npz --out joint.safetensors",
    ),
)
@_train()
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

    _threads(threads)
    demo_set = DemoSet.load(demos)
    model, res = train_joint(
        load_policy(base), demo_set, steps=steps, lr=lr, batch_size=batch_size, seed=seed, log=_log
    )
    save_policy(model, out)
    print(f"joint: loss {res.first_loss:.4f} -> {res.last_loss:.4f} in {res.seconds:.1f}s -> {out}")
    return 0


@cli.command(
    "train-sequential",
    help="Baseline: full fine-tuning task after task.",
    epilog=examples(
        "coral-eval train-sequential --base base.safetensors --demos demos.npz --out-dir seq/",
        "coral-eval train-sequential --base base.safetensors --demos demos.npz --out-dir seq/ --steps-per-task 200",
    ),
)
@_train()
@click.option("--base", required=True, metavar="FILE", help="the base policy (train-base output)")
@click.option("--out-dir", required=True, metavar="DIR")
@click.option("--steps-per-task", type=int, default=100, show_default=True)
@click.option("--lr", type=float, default=5e-4, show_default=True)
@_TASKS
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

    _threads(threads)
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


@cli.command(
    "evaluate",
    help="Evaluate a checkpoint locally (posts nothing).",
    epilog=examples(
        "coral-eval evaluate --model base.safetensors --episodes 20",
        "coral-eval evaluate --model base.safetensors --expert experts/push-red-left.safetensors "
        "--tasks push-red-left --json out.json",
    ),
)
@_EVAL
@click.option("--model", required=True, metavar="FILE")
@click.option("--expert", metavar="FILE", help="an expert file merged into the model first")
@_TASKS
@click.option("--json", "json_out", metavar="FILE", help="write the results here")
def evaluate_command(
    suite: str,
    episodes: int,
    workers: int,
    seed: int,
    execute: int,
    ray: str | None,
    model: str,
    expert: str | None,
    tasks: tuple[str, ...],
    json_out: str | None,
) -> int:
    from sim_eval.jobs import evaluate_checkpoint
    from sim_eval.results import mean_rate

    results = evaluate_checkpoint(
        model,
        suite=suite,
        tasks=list(tasks) or None,
        episodes=episodes,
        seed=seed,
        workers=workers,
        execute=execute,
        expert=expert,
        ray=ray,
    )
    for task, r in results.items():
        print(f"{task}\t{r.successes}/{r.episodes}\t{r.success_rate:.2f}")
    print(f"mean\t{mean_rate(results):.3f}")
    if json_out:
        Path(json_out).write_text(json.dumps({t: r.to_dict() for t, r in results.items()}, indent=2))
    return 0


@cli.command(
    "run",
    help="Evaluate experts and post the results to the registry.",
    epilog=examples(
        "coral-eval run --all --base-model base.safetensors --episodes 20 --workers 2 --token $TOKEN",
        "coral-eval run --expert 3 --expert 7 --base-model base.safetensors --results out.json --ray auto",
        "coral-eval run --policy-server ws://127.0.0.1:8765 --tasks push-red-left push-blue-right --episodes 10",
    ),
)
@_EVAL
@click.option("--backbone", help="the backbone hash the experts were trained on (default: the hash of --base-model)")
@click.option(
    "--base-model",
    envvar="CORAL_BASE_MODEL",
    metavar="FILE",
    help="the backbone checkpoint (train-base output; default $CORAL_BASE_MODEL)",
)
@click.option("--expert", type=int, multiple=True, help="expert id (repeatable)")
@click.option("--all", "all_experts", is_flag=True, help="every expert of the backbone in the registry")
@_REGISTRY
@_TOKEN
@click.option("--results", metavar="FILE", help="write the job's JSON result here (base and experts)")
@click.option("--outbox", metavar="FILE", help="where unposted results wait for `coral-eval flush`")
@click.option("--cache-dir", metavar="DIR", help="where expert files are downloaded")
@click.option("--no-route", is_flag=True, help="activate experts by path, without the instruction router")
@click.option(
    "--policy-server",
    metavar="URL",
    help="ws://HOST:PORT: evaluate the policy an openpi-style server runs "
    "(posts for the expert it reports, or --expert)",
)
@click.option(
    "--policy-timeout",
    type=float,
    default=60.0,
    show_default=True,
    help="with --policy-server: seconds one reply may take",
)
@multi_value_option(
    "--tasks", metavar="TASK...", help="with --policy-server and no --expert: the suite tasks to run (default: all)"
)
def run_command(
    suite: str,
    episodes: int,
    workers: int,
    seed: int,
    execute: int,
    ray: str | None,
    backbone: str | None,
    base_model: str | None,
    expert: tuple[int, ...],
    all_experts: bool,
    registry: str,
    token: str | None,
    results: str | None,
    outbox: str | None,
    cache_dir: str | None,
    no_route: bool,
    policy_server: str | None,
    policy_timeout: float,
    tasks: tuple[str, ...],
) -> int:
    from sim_eval.jobs import EvalConfig, run_job

    if expert and all_experts:  # one of them is required (checked by the job), except with --policy-server
        raise click.UsageError("--all and --expert exclude each other", ctx=click.get_current_context())
    if policy_server:
        if ray:
            raise ConfigError(
                "--ray does not apply with --policy-server (the server runs the policy)",
                field="ray",
                fix="Drop --ray, or evaluate the experts themselves: --ray with --expert ID / --all and --base-model.",
            )
        return _run_through_server(
            suite=suite,
            server=policy_server,
            experts=list(expert),
            all_experts=all_experts,
            tasks=list(tasks),
            episodes=episodes,
            seed=seed,
            execute=execute,
            registry=registry,
            token=token,
            results=results,
            outbox=outbox,
            timeout=policy_timeout,
        )

    config = EvalConfig(
        suite=suite,
        backbone=backbone or "",
        base_model=Path(base_model) if base_model else None,
        experts=list(expert) or None,
        all_experts=all_experts,
        episodes=episodes,
        workers=workers,
        registry=registry,
        token=token,
        seed=seed,
        execute=execute,
        results=Path(results) if results else None,
        outbox=Path(outbox) if outbox else None,
        cache_dir=Path(cache_dir) if cache_dir else None,
        route=not no_route,
        log=_log,
        ray=ray,
    )
    report = run_job(config)
    base = report.base
    for e in report.experts:
        if e.result is None:
            print(f"expert {e.expert_id}\t{e.task or '-'}\t{e.status}\t{e.message}")
            continue
        b = base.get(e.result.task)
        print(
            f"expert {e.expert_id}\t{e.result.task}\t{e.result.successes}/{e.result.episodes}"
            f"\tbase {b.successes if b else '?'}/{b.episodes if b else '?'}\t{e.status}"
        )
    print(
        json.dumps(
            {
                "ok": report.ok,
                "seconds": round(report.seconds, 1),
                "posted": sum(e.status == "posted" for e in report.experts),
                "queued": sum(e.status == "queued" for e in report.experts),
            }
        )
    )
    return 0 if report.ok else 1


def _run_through_server(
    *,
    suite: str,
    server: str,
    experts: list[int],
    all_experts: bool,
    tasks: list[str],
    episodes: int,
    seed: int,
    execute: int,
    registry: str,
    token: str | None,
    results: str | None,
    outbox: str | None,
    timeout: float,
) -> int:
    """``run --policy-server``: the server's policy (it reports its expert), this process's simulator."""
    from sim_eval.policy_server import ServerEvalConfig, run_server_job
    from sim_eval.suites import get_suite

    if all_experts:
        raise ConfigError(
            "--all does not apply with --policy-server (the server runs one policy)",
            field="all",
            fix="Name --expert ID (repeatable), or --tasks to post for the experts the server reports.",
        )
    found = get_suite(suite)
    report = run_server_job(
        ServerEvalConfig(
            suite=suite,
            server=server,
            experts=experts or None,
            tasks=tasks or None,
            episodes=episodes,
            seed=seed,
            execute=execute,
            registry=registry,
            token=token,
            results=Path(results) if results else None,
            outbox=Path(outbox) if outbox else None,
            timeout=timeout,
            lockstep=int(getattr(found, "lockstep", 8)),
            log=_log,
        )
    )
    for e in report.experts:
        r = e.result
        print(
            f"expert {e.expert_id if e.expert_id >= 0 else '-'}\t{e.task}\t"
            f"{f'{r.successes}/{r.episodes}' if r else '-'}\t{e.status}\t{e.message}"
        )
    print(
        json.dumps(
            {
                "ok": report.ok,
                "seconds": round(report.seconds, 1),
                "posted": sum(e.status == "posted" for e in report.experts),
                "queued": sum(e.status == "queued" for e in report.experts),
            }
        )
    )
    return 0 if report.ok else 1


@cli.command(
    "serve-policy",
    help="Serve the base model + ExpertManager (routing by prompt) as an openpi-style policy server.",
    short_help="Serve the base model + experts as an openpi-style policy server.",
    epilog=examples(
        "coral-eval serve-policy --base-model base.safetensors --registry http://127.0.0.1:8000 --port 8765",
        "coral-eval serve-policy --base-model base.safetensors --experts-dir experts/ --port 0",
    ),
)
@click.option(
    "--base-model",
    envvar="CORAL_BASE_MODEL",
    required=True,
    metavar="FILE",
    help="the backbone checkpoint (default $CORAL_BASE_MODEL)",
)
@_REGISTRY
@_TOKEN
@click.option(
    "--experts-dir",
    metavar="DIR",
    help="route prompts over a folder of expert files instead of a registry (the same "
    "router: exact, then embedding; the base model when it abstains)",
)
@click.option(
    "--cache-dir", metavar="DIR", help="where expert files are downloaded and the router keeps its catalog embeddings"
)
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", type=int, default=8765, show_default=True, help="0: any free port (printed)")
@click.option("--threads", type=int, default=1, show_default=True)
def serve_policy_command(
    base_model: str,
    registry: str,
    token: str | None,
    experts_dir: str | None,
    cache_dir: str | None,
    host: str,
    port: int,
    threads: int,
) -> int:
    import logging

    from sim_eval.policy_server import CoralPolicy, PolicyServer

    # Each refused request is logged on stderr with its time and peer (the client got the same line).
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    _threads(threads)
    policy = CoralPolicy.from_files(
        base_model,
        registry=registry if not experts_dir else None,
        token=token,
        experts_dir=experts_dir,
        cache_dir=cache_dir,
    )
    server = PolicyServer(policy, host, port)
    server.serve_forever(lambda bound: print(f"serving {policy.metadata['policy']} on ws://{host}:{bound}", flush=True))
    return 0


@cli.command(
    "flush",
    help="Post the results waiting in the outbox.",
    epilog=examples(
        "coral-eval flush --token $TOKEN",
        "coral-eval flush --outbox /var/lib/coral/outbox.jsonl --registry http://127.0.0.1:8000",
    ),
)
@click.option("--outbox", metavar="FILE", help="the outbox (default: the one `run` uses)")
@_TOKEN
@click.option("--registry", "registry_filter", metavar="URL", help="only entries for this registry")
def flush_command(outbox: str | None, token: str | None, registry_filter: str | None) -> int:
    from sim_eval.delivery import flush_outbox

    report = flush_outbox(Path(outbox) if outbox else None, token=token, registry=registry_filter)
    for err in report.errors or []:
        print(f"kept: {err}", file=sys.stderr)
    print(json.dumps({"posted": report.posted, "kept": report.kept}))
    return 0 if report.kept == 0 else 1


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return run_cli(cli, argv, prog="coral-eval")
    except CoralError as exc:
        print(f"coral-eval: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
