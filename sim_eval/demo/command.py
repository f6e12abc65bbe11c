"""``coral demo`` (click): its options, their checks, and ``main`` for ``python -m sim_eval.demo``."""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import click

from manager.cli_support import Command, examples, run_cli
from manager.errors import ConfigError, CoralError
from sim_eval.demo.config import DemoConfig
from sim_eval.demo.run import run_demo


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
