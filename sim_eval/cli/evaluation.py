"""``coral-eval tasks``, ``evaluate``, ``run`` and ``flush``: the suite's tasks, local and posted evaluations."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click

from manager.cli_support import Command, examples, multi_value_option
from manager.errors import ConfigError
from sim_eval.cli.options import EVAL, REGISTRY, TASKS, TOKEN, common_options, log

if TYPE_CHECKING:
    from sim_eval.results import JobReport


@click.command(
    "tasks",
    cls=Command,
    help="List the suite's tasks (name, step limit, instruction).",
    epilog=examples(
        "coral-eval tasks",
        "coral-eval tasks --suite libero_spatial",
    ),
)
@common_options()
def tasks_command(suite: str, threads: int, seed: int) -> int:
    from sim_eval.suites import get_suite

    found = get_suite(suite)
    print(f"# {found.name} {found.version}")
    for t in found.tasks():
        print(f"{t.name}\t{t.max_steps}\t{t.instruction}")
    return 0


@click.command(
    "evaluate",
    cls=Command,
    help="Evaluate a checkpoint locally (posts nothing).",
    epilog=examples(
        "coral-eval evaluate --model base.safetensors --episodes 20",
        "coral-eval evaluate --model base.safetensors --expert experts/push-red-left.safetensors "
        "--tasks push-red-left --json out.json",
    ),
)
@EVAL
@click.option("--model", required=True, metavar="FILE")
@click.option("--expert", metavar="FILE", help="an expert file merged into the model first")
@TASKS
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


@click.command(
    "run",
    cls=Command,
    help="Evaluate experts and post the results to the registry.",
    epilog=examples(
        "coral-eval run --all --base-model base.safetensors --episodes 20 --workers 2 --token $TOKEN",
        "coral-eval run --expert 3 --expert 7 --base-model base.safetensors --results out.json --ray auto",
        "coral-eval run --policy-server ws://127.0.0.1:8765 --tasks push-red-left push-blue-right --episodes 10",
    ),
)
@EVAL
@click.option("--backbone", help="the backbone hash the experts were trained on (default: the hash of --base-model)")
@click.option(
    "--base-model",
    envvar="CORAL_BASE_MODEL",
    metavar="FILE",
    help="the backbone checkpoint (train-base output; default $CORAL_BASE_MODEL)",
)
@click.option("--expert", type=int, multiple=True, help="expert id (repeatable)")
@click.option("--all", "all_experts", is_flag=True, help="every expert of the backbone in the registry")
@REGISTRY
@TOKEN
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
        log=log,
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
    return _summary(report)


def _summary(report: JobReport) -> int:
    """The run's last line, one JSON object for scripts; the exit status it implies."""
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
            log=log,
        )
    )
    for e in report.experts:
        r = e.result
        print(
            f"expert {e.expert_id if e.expert_id >= 0 else '-'}\t{e.task}\t"
            f"{f'{r.successes}/{r.episodes}' if r else '-'}\t{e.status}\t{e.message}"
        )
    return _summary(report)


@click.command(
    "flush",
    cls=Command,
    help="Post the results waiting in the outbox.",
    epilog=examples(
        "coral-eval flush --token $TOKEN",
        "coral-eval flush --outbox /var/lib/coral/outbox.jsonl --registry http://127.0.0.1:8000",
    ),
)
@click.option("--outbox", metavar="FILE", help="the outbox (default: the one `run` uses)")
@TOKEN
@click.option("--registry", "registry_filter", metavar="URL", help="only entries for this registry")
def flush_command(outbox: str | None, token: str | None, registry_filter: str | None) -> int:
    from sim_eval.delivery import flush_outbox

    report = flush_outbox(Path(outbox) if outbox else None, token=token, registry=registry_filter)
    for err in report.errors or []:
        print(f"kept: {err}", file=sys.stderr)
    print(json.dumps({"posted": report.posted, "kept": report.kept}))
    return 0 if report.kept == 0 else 1
