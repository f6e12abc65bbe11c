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

import sys
from collections.abc import Sequence

from manager.cli_support import CONTEXT_SETTINGS, Group, examples, run_cli
from manager.errors import CoralError
from sim_eval.cli.evaluation import evaluate_command, flush_command, run_command, tasks_command
from sim_eval.cli.options import DEFAULT_REGISTRY_URL
from sim_eval.cli.serving import serve_policy_command
from sim_eval.cli.training import (
    record_demos_command,
    train_base_command,
    train_experts_command,
    train_joint_command,
    train_sequential_command,
)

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


for _command in (
    tasks_command,
    record_demos_command,
    train_base_command,
    train_experts_command,
    train_joint_command,
    train_sequential_command,
    evaluate_command,
    run_command,
    serve_policy_command,
    flush_command,
):
    cli.add_command(_command)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return run_cli(cli, argv, prog="coral-eval")
    except CoralError as exc:
        print(f"coral-eval: {exc}", file=sys.stderr)
        return 1


__all__ = [
    "DEFAULT_REGISTRY_URL",
    "cli",
    "evaluate_command",
    "flush_command",
    "main",
    "record_demos_command",
    "run_command",
    "serve_policy_command",
    "tasks_command",
    "train_base_command",
    "train_experts_command",
    "train_joint_command",
    "train_sequential_command",
]
