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
if any expert's result could neither be posted nor queued.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from manager.errors import CoralError


def _threads(args: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(max(1, int(args.threads)))


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ============================================================================ commands
def cmd_tasks(args: argparse.Namespace) -> int:
    from sim_eval.suites import get_suite

    suite = get_suite(args.suite)
    print(f"# {suite.name} {suite.version}")
    for t in suite.tasks():
        print(f"{t.name}\t{t.max_steps}\t{t.instruction}")
    return 0


def cmd_record_demos(args: argparse.Namespace) -> int:
    from sim_eval.demonstrations import record_demos

    demos = record_demos(args.suite, tasks=args.tasks or None, episodes_per_task=args.episodes_per_task, seed=args.seed)
    demos.save(args.out)
    print(f"{len(demos)} samples from {args.episodes_per_task} episodes x {len(set(demos.task_ids.tolist()))} tasks -> {args.out}")
    return 0


def cmd_train_base(args: argparse.Namespace) -> int:
    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import count_parameters, save_policy
    from sim_eval.train import train_base

    _threads(args)
    demos = DemoSet.load(args.demos)
    model, res = train_base(demos, steps=args.steps, lr=args.lr, batch_size=args.batch_size, seed=args.seed, log=_log, d_model=args.d_model)
    save_policy(model, args.out)
    print(f"base: {count_parameters(model)} parameters, loss {res.first_loss:.4f} -> {res.last_loss:.4f} in {res.seconds:.1f}s -> {args.out}")
    return 0


def cmd_train_experts(args: argparse.Namespace) -> int:
    from sim_eval.compat import backbone_hash
    from sim_eval.demonstrations import DemoSet
    from sim_eval.lora import write_lora_expert
    from sim_eval.policy import load_policy
    from sim_eval.train import train_expert

    _threads(args)
    demos = DemoSet.load(args.demos)
    base = load_policy(args.base)
    h = backbone_hash(base)
    out_dir = Path(args.out_dir)
    client = None
    if args.push:
        from manager.client import RegistryClient

        client = RegistryClient(args.registry, token=args.token)
    for task in args.tasks or demos.task_names:
        ex = train_expert(base, demos, task, steps=args.steps, lr=args.lr, rank=args.rank, alpha=args.alpha, batch_size=args.batch_size, seed=args.seed)
        path = write_lora_expert(
            out_dir / f"{task}.safetensors", ex.tensors, task_instruction=ex.instruction, backbone_hash=h,
            rank=ex.rank, alpha=ex.alpha, targets=ex.targets, name=task, tags=(demos.suite,),
        )
        line = f"{task}: loss {ex.result.first_loss:.4f} -> {ex.result.last_loss:.4f} ({ex.result.seconds:.1f}s) -> {path}"
        if client is not None:
            record = client.push_expert(path, task_instruction=ex.instruction, backbone_hash=h, alpha=ex.alpha, name=task, tags=(demos.suite,))
            line += f" (expert id {_field(record, 'id')})"
        print(line, flush=True)
    return 0


def _field(obj: Any, name: str) -> Any:
    return obj.get(name) if isinstance(obj, dict) else getattr(obj, name, None)


def cmd_train_joint(args: argparse.Namespace) -> int:
    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import load_policy, save_policy
    from sim_eval.train import train_joint

    _threads(args)
    demos = DemoSet.load(args.demos)
    model, res = train_joint(load_policy(args.base), demos, steps=args.steps, lr=args.lr, batch_size=args.batch_size, seed=args.seed, log=_log)
    save_policy(model, args.out)
    print(f"joint: loss {res.first_loss:.4f} -> {res.last_loss:.4f} in {res.seconds:.1f}s -> {args.out}")
    return 0


def cmd_train_sequential(args: argparse.Namespace) -> int:
    from sim_eval.demonstrations import DemoSet
    from sim_eval.policy import load_policy, save_policy
    from sim_eval.train import train_sequential

    _threads(args)
    demos = DemoSet.load(args.demos)
    tasks = args.tasks or demos.task_names
    out_dir = Path(args.out_dir)

    def stage(i: int, task: str, model: Any) -> None:
        save_policy(model, out_dir / f"stage{i:02d}-{task}.safetensors")
        print(f"stage {i}: {task} -> {out_dir / f'stage{i:02d}-{task}.safetensors'}", flush=True)

    model, _ = train_sequential(
        load_policy(args.base), demos, tasks, steps_per_task=args.steps_per_task, lr=args.lr, batch_size=args.batch_size,
        seed=args.seed, on_stage=stage,
    )
    save_policy(model, out_dir / "final.safetensors")
    print(f"final model -> {out_dir / 'final.safetensors'}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from sim_eval.jobs import evaluate_checkpoint
    from sim_eval.results import mean_rate

    results = evaluate_checkpoint(
        args.model, suite=args.suite, tasks=args.tasks or None, episodes=args.episodes, seed=args.seed,
        workers=args.workers, execute=args.execute, expert=args.expert, ray=args.ray,
    )
    for task, r in results.items():
        print(f"{task}\t{r.successes}/{r.episodes}\t{r.success_rate:.2f}")
    print(f"mean\t{mean_rate(results):.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps({t: r.to_dict() for t, r in results.items()}, indent=2))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from sim_eval.jobs import EvalConfig, run_job

    if args.policy_server:
        if args.ray:
            from manager.errors import ConfigError

            raise ConfigError("--ray does not apply with --policy-server (the server runs the policy)", field="ray",
                              fix="Drop --ray, or evaluate the experts themselves: --ray with --expert ID / --all and --base-model.")
        return _run_through_server(args)

    config = EvalConfig(
        suite=args.suite, backbone=args.backbone or "", base_model=Path(args.base_model) if args.base_model else None,
        experts=args.expert or None, all_experts=args.all, episodes=args.episodes, workers=args.workers,
        registry=args.registry, token=args.token, seed=args.seed, execute=args.execute,
        results=Path(args.results) if args.results else None, outbox=Path(args.outbox) if args.outbox else None,
        cache_dir=Path(args.cache_dir) if args.cache_dir else None, route=not args.no_route, log=_log, ray=args.ray,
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
    print(json.dumps({"ok": report.ok, "seconds": round(report.seconds, 1), "posted": sum(e.status == "posted" for e in report.experts),
                      "queued": sum(e.status == "queued" for e in report.experts)}))
    return 0 if report.ok else 1


def _run_through_server(args: argparse.Namespace) -> int:
    """``run --policy-server``: the server's policy (it reports its expert), this process's simulator."""
    from manager.errors import ConfigError
    from sim_eval.policy_server import ServerEvalConfig, run_server_job
    from sim_eval.suites import get_suite

    if args.all:
        raise ConfigError("--all does not apply with --policy-server (the server runs one policy)", field="all",
                         fix="Name --expert ID (repeatable), or --tasks to post for the experts the server reports.")
    suite = get_suite(args.suite)
    report = run_server_job(ServerEvalConfig(
        suite=args.suite, server=args.policy_server, experts=args.expert or None, tasks=args.tasks or None,
        episodes=args.episodes, seed=args.seed, execute=args.execute, registry=args.registry, token=args.token,
        results=Path(args.results) if args.results else None, outbox=Path(args.outbox) if args.outbox else None,
        timeout=args.policy_timeout, lockstep=int(getattr(suite, "lockstep", 8)), log=_log,
    ))
    for e in report.experts:
        r = e.result
        print(f"expert {e.expert_id if e.expert_id >= 0 else '-'}\t{e.task}\t{f'{r.successes}/{r.episodes}' if r else '-'}\t{e.status}\t{e.message}")
    print(json.dumps({"ok": report.ok, "seconds": round(report.seconds, 1), "posted": sum(e.status == "posted" for e in report.experts),
                      "queued": sum(e.status == "queued" for e in report.experts)}))
    return 0 if report.ok else 1


def cmd_serve_policy(args: argparse.Namespace) -> int:
    import logging

    from sim_eval.policy_server import CoralPolicy, PolicyServer

    # Each refused request is logged on stderr with its time and peer (the client got the same line).
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    _threads(args)
    policy = CoralPolicy.from_files(args.base_model, registry=args.registry if not args.experts_dir else None, token=args.token,
                                    experts_dir=args.experts_dir, cache_dir=args.cache_dir)
    server = PolicyServer(policy, args.host, args.port)
    server.serve_forever(lambda port: print(f"serving {policy.metadata['policy']} on ws://{args.host}:{port}", flush=True))
    return 0


def cmd_flush(args: argparse.Namespace) -> int:
    from sim_eval.delivery import flush_outbox

    report = flush_outbox(Path(args.outbox) if args.outbox else None, token=args.token, registry=args.registry_filter)
    for err in report.errors or []:
        print(f"kept: {err}", file=sys.stderr)
    print(json.dumps({"posted": report.posted, "kept": report.kept}))
    return 0 if report.kept == 0 else 1


# ============================================================================ parser
def build_parser() -> argparse.ArgumentParser:
    from sim_eval.demonstrations import EVAL_SEED_BASE

    env_registry = os.environ.get("CORAL_REGISTRY_URL", "http://127.0.0.1:8000")
    env_token = os.environ.get("CORAL_TOKEN")
    parser = argparse.ArgumentParser(prog="coral-eval", description="CORAL simulated evaluation and training.")
    sub = parser.add_subparsers(dest="command")

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--suite", default="coral-tabletop", help="suite name (coral-eval tasks lists its tasks)")
    common.add_argument("--threads", type=int, default=1, help="torch intra-op threads (pinned; default 1)")
    common.add_argument("--seed", type=int, default=0)

    p = sub.add_parser("tasks", parents=[common], help="list the suite's tasks")
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser("record-demos", parents=[common], help="record oracle demonstrations (.npz)")
    p.add_argument("--out", required=True)
    p.add_argument("--episodes-per-task", type=int, default=30)
    p.add_argument("--tasks", nargs="*")
    p.set_defaults(func=cmd_record_demos)

    train = argparse.ArgumentParser(add_help=False, parents=[common])
    train.add_argument("--demos", required=True)
    train.add_argument("--batch-size", type=int, default=32)

    p = sub.add_parser("train-base", parents=[train], help="pre-train the base policy on all tasks")
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--d-model", type=int, default=128)
    p.set_defaults(func=cmd_train_base, batch_size=64)

    p = sub.add_parser("train-experts", parents=[train], help="one LoRA expert per task, in the CORAL expert format")
    p.add_argument("--base", required=True)
    p.add_argument("--out-dir", required=True)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--rank", type=int, default=16)
    p.add_argument("--alpha", type=float, default=32.0)
    p.add_argument("--tasks", nargs="*")
    p.add_argument("--push", action="store_true", help="upload each expert to the registry")
    p.add_argument("--registry", default=env_registry)
    p.add_argument("--token", default=env_token)
    p.set_defaults(func=cmd_train_experts)

    p = sub.add_parser("train-joint", parents=[train], help="baseline: full fine-tuning on all tasks at once")
    p.add_argument("--base", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=1800, help="default: 12 tasks x the experts' 150 steps")
    p.add_argument("--lr", type=float, default=5e-4)
    p.set_defaults(func=cmd_train_joint)

    p = sub.add_parser("train-sequential", parents=[train], help="baseline: full fine-tuning task after task")
    p.add_argument("--base", required=True)
    p.add_argument("--out-dir", required=True)
    p.add_argument("--steps-per-task", type=int, default=100)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--tasks", nargs="*")
    p.set_defaults(func=cmd_train_sequential)

    evalp = argparse.ArgumentParser(add_help=False)
    evalp.add_argument("--suite", default="coral-tabletop")
    evalp.add_argument("--episodes", type=int, default=20)
    evalp.add_argument("--workers", type=int, default=2, help="worker processes (0: in this process)")
    evalp.add_argument("--seed", type=int, default=EVAL_SEED_BASE, help="first episode seed (episodes use seed, seed+1, ...)")
    evalp.add_argument("--execute", type=int, default=4, help="actions of each predicted chunk run before re-planning")
    evalp.add_argument(
        "--ray", metavar="ADDRESS",
        help="run the episode batches as Ray tasks: auto, local, ray://HOST:PORT or HOST:PORT (pip install "
             "'coral-registry[ray]'); --workers is then the batches per task, and the same --workers gives the same result",
    )

    p = sub.add_parser("evaluate", parents=[evalp], help="evaluate a checkpoint locally (posts nothing)")
    p.add_argument("--model", required=True)
    p.add_argument("--expert", help="an expert file merged into the model first")
    p.add_argument("--tasks", nargs="*")
    p.add_argument("--json")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("run", parents=[evalp], help="evaluate experts and post the results to the registry")
    p.add_argument("--backbone", help="the backbone hash the experts were trained on (default: the hash of --base-model)")
    p.add_argument(
        "--base-model", default=os.environ.get("CORAL_BASE_MODEL"),
        help="the backbone checkpoint (train-base output; default $CORAL_BASE_MODEL)",
    )
    group = p.add_mutually_exclusive_group()  # one of them is required (checked), except with --policy-server
    group.add_argument("--expert", type=int, action="append", help="expert id (repeatable)")
    group.add_argument("--all", action="store_true", help="every expert of the backbone in the registry")
    p.add_argument("--registry", default=env_registry)
    p.add_argument("--token", default=env_token)
    p.add_argument("--results", help="write the job's JSON result here (base and experts)")
    p.add_argument("--outbox", help="where unposted results wait for `coral-eval flush`")
    p.add_argument("--cache-dir", help="where expert files are downloaded")
    p.add_argument("--no-route", action="store_true", help="activate experts by path, without the instruction router")
    p.add_argument("--policy-server", help="ws://HOST:PORT: evaluate the policy an openpi-style server runs (posts for the expert it reports, or --expert)")
    p.add_argument("--policy-timeout", type=float, default=60.0, help="with --policy-server: seconds one reply may take")
    p.add_argument("--tasks", nargs="*", help="with --policy-server and no --expert: the suite tasks to run (default: all)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("serve-policy", help="serve the base model + ExpertManager (routing by prompt) as an openpi-style policy server")
    p.add_argument("--base-model", default=os.environ.get("CORAL_BASE_MODEL"), required=os.environ.get("CORAL_BASE_MODEL") is None)
    p.add_argument("--registry", default=env_registry, help="route prompts through this registry's catalog")
    p.add_argument("--token", default=env_token)
    p.add_argument("--experts-dir", help="route prompts over a folder of expert files instead of a registry (the same router: "
                                         "exact, then embedding; the base model when it abstains)")
    p.add_argument("--cache-dir", help="where expert files are downloaded and the router keeps its catalog embeddings")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8765, help="0: any free port (printed)")
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=cmd_serve_policy)

    p = sub.add_parser("flush", help="post the results waiting in the outbox")
    p.add_argument("--outbox")
    p.add_argument("--token", default=env_token)
    p.add_argument("--registry", dest="registry_filter", default=None, help="only entries for this registry")
    p.set_defaults(func=cmd_flush)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except CoralError as exc:
        print(f"coral-eval: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
