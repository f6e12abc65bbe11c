"""``coral push`` and ``coral ls``: upload an expert file, list experts.

They are clients of the API through :class:`manager.client.RegistryClient`, as everything else that talks to
the registry: the same settings (``--registry``/``--token``, else ``CORAL_REGISTRY_URL``/``CORAL_TOKEN`` or
``CORAL_CONFIG``), retries and error classes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from manager.cli_support import Command, examples
from registry.cli_common import remote_options


@click.command(
    "push",
    cls=Command,
    help="Upload an expert file (needs scope write).",
    epilog=examples(
        "coral push stack-blocks.safetensors --tag libero --token $TOKEN",
        'coral push e.safetensors --instruction "put the bowl on the plate" --backbone $BACKBONE --alpha 32 --json',
    ),
)
@remote_options
@click.argument("file")
@click.option("--instruction", help="task instruction (else read from the file header)")
@click.option("--backbone", help="backbone hash (else read from the file header)")
@click.option("--alpha", type=float, help="LoRA alpha (else read from the file header)")
@click.option("--name")
@click.option("--tag", multiple=True, help="repeatable")
@click.option("--json", "as_json", is_flag=True, help="print the expert record as JSON")
def push_command(
    registry: str | None,
    token: str | None,
    file: str,
    instruction: str | None,
    backbone: str | None,
    alpha: float | None,
    name: str | None,
    tag: tuple[str, ...],
    as_json: bool,
) -> int:
    path = Path(file)
    if not path.is_file():
        print(f"coral: {path} is not a file", file=sys.stderr)
        return 1
    metadata: dict[str, Any] = {}
    for key, value in (
        ("task_instruction", instruction),
        ("backbone_hash", backbone),
        ("alpha", alpha),
        ("name", name),
    ):
        if value is not None:
            metadata[key] = value
    if tag:
        metadata["tags"] = list(tag)
    from manager.client import RegistryClient

    with RegistryClient(registry, token) as client:
        data, created = client.upload_expert(path, metadata)  # streamed from disk, never read whole
    state = "uploaded" if created else "already there"
    if as_json:
        print(json.dumps(data, indent=2))
    else:
        print(f"{state}: expert {data['id']} v{data['version']} {data['name']!r} sha256 {data['sha256']}")
    return 0


@click.command(
    "ls",
    cls=Command,
    help="List experts.",
    epilog=examples(
        "coral ls --backbone $BACKBONE",
        'coral ls --instruction "put the bowl on the plate" --include-yanked',
        "coral ls -q bowl --tag libero --sort -success_rate --limit 20 --json",
    ),
)
@remote_options
@click.option("--instruction", help="exact task (normalized)")
@click.option("--backbone", help="backbone hash")
@click.option("-q", "q", metavar="TEXT", help="substring of instruction or name")
@click.option("--tag", multiple=True, help="repeatable")
@click.option("--include-yanked", is_flag=True)
@click.option("--sort", default="-created_at", show_default=True)
@click.option("--limit", type=int, default=100, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="print the API's page as JSON")
def ls_command(
    registry: str | None,
    token: str | None,
    instruction: str | None,
    backbone: str | None,
    q: str | None,
    tag: tuple[str, ...],
    include_yanked: bool,
    sort: str,
    limit: int,
    as_json: bool,
) -> int:
    from manager.client import RegistryClient
    from manager.constants import format_size

    with RegistryClient(registry, token) as client:
        data = client.list_experts_page(
            limit=limit,
            sort=sort,
            instruction=instruction or None,
            backbone_hash=backbone or None,
            q=q or None,
            tag=list(tag) or None,
            include_yanked=include_yanked or None,
        )
    if as_json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"{'id':>6} {'ver':>4} {'rank':>4} {'size':>9} {'success':>7}  {'backbone':<12}  instruction")
    for e in data["data"]:
        rate = "-" if e["success_rate"] is None else f"{e['success_rate']:.2f}"
        flag = " (yanked)" if e["yanked"] else ""
        print(
            f"{e['id']:>6} {e['version']:>4} {e['rank']:>4} {format_size(e['size_bytes']):>9} {rate:>7}  "
            f"{e['backbone_hash'][:12]:<12}  {e['task_instruction']}{flag}"
        )
    more = " (more: use --limit)" if data.get("next") else ""
    print(f"{len(data['data'])} of {data['count']} experts{more}")
    return 0
