"""What the ``coral-eval`` commands share: their common options, torch's thread count, the progress log."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

import click

from manager.cli_support import multi_value_option
from sim_eval.demonstrations import EVAL_SEED_BASE

DEFAULT_REGISTRY_URL = "http://127.0.0.1:8000"
Decorator = Callable[[Callable[..., int]], Callable[..., int]]


def set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(max(1, int(threads)))


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def options(*options: Decorator) -> Decorator:
    """Several click options as one decorator, listed in the order given."""

    def apply(f: Callable[..., int]) -> Callable[..., int]:
        for option in reversed(options):
            f = option(f)
        return f

    return apply


def common_options(seed_default: Any = 0) -> Decorator:
    return options(
        click.option(
            "--suite", default="coral-tabletop", show_default=True, help="suite name (coral-eval tasks lists its tasks)"
        ),
        click.option("--threads", type=int, default=1, show_default=True, help="torch intra-op threads (pinned)"),
        click.option("--seed", type=int, default=seed_default, show_default=True),
    )


def train_options(batch_size: int = 32) -> Decorator:
    return options(
        common_options(),
        click.option("--demos", required=True, metavar="FILE", help="demonstrations (record-demos output)"),
        click.option("--batch-size", type=int, default=batch_size, show_default=True),
    )


TASKS = multi_value_option("--tasks", metavar="TASK...", help="the suite tasks to use (default: all)")
EVAL = options(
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
REGISTRY = click.option(
    "--registry",
    envvar="CORAL_REGISTRY_URL",
    default=DEFAULT_REGISTRY_URL,
    show_default=True,
    metavar="URL",
    help="the registry (CORAL_REGISTRY_URL)",
)
TOKEN = click.option("--token", envvar="CORAL_TOKEN", help="bearer token (CORAL_TOKEN)")
