"""``coral-eval serve-policy``: the base model and its experts behind an openpi-style policy server."""

from __future__ import annotations

import click

from manager.cli_support import Command, examples
from sim_eval.cli.options import REGISTRY, TOKEN, set_threads


@click.command(
    "serve-policy",
    cls=Command,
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
@REGISTRY
@TOKEN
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
    set_threads(threads)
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
