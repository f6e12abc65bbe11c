"""``coral backbone register``: a backbone added to the catalog.

They are clients of the API through :class:`manager.client.RegistryClient`, as everything else that talks to
the registry: the same settings (``--registry``/``--token``, else ``CORAL_REGISTRY_URL``/``CORAL_TOKEN`` or
``CORAL_CONFIG``), retries and error classes.
"""

from __future__ import annotations

import click

from manager.cli_support import Group, examples
from registry.cli_common import remote_options


@click.group(
    "backbone",
    cls=Group,
    help="Backbones (client of the API).",
    epilog=examples(
        "coral backbone register --hash $(coral backbone-hash ./my-vla | tail -n1) --name my-vla-0.8b --token $TOKEN",
    ),
)
def backbone_group() -> None:
    pass


@backbone_group.command(
    "register",
    help="POST /api/v1/backbones (needs scope write).",
    epilog=examples(
        "coral backbone register --hash $BACKBONE --name my-vla-0.8b --param-count 800000000 --size-bytes 3200000000",
        "coral backbone register --hash $(coral backbone-hash ./my-vla | tail -n1) --name my-vla-0.8b "
        "--registry http://registry:8000 --token $TOKEN",
    ),
)
@remote_options
@click.option("--hash", "backbone_hash", required=True, help="64-hex backbone hash (`coral backbone-hash MODEL`)")
@click.option("--name", required=True)
@click.option("--architecture")
@click.option("--param-count", type=int)
@click.option("--size-bytes", type=int, help="bytes of a full checkpoint")
def backbone_register_command(
    registry: str | None,
    token: str | None,
    backbone_hash: str,
    name: str,
    architecture: str | None,
    param_count: int | None,
    size_bytes: int | None,
) -> int:
    from manager.client import RegistryClient

    with RegistryClient(registry, token) as client:
        data, created = client.register_backbone(
            hash=backbone_hash, name=name, architecture=architecture, param_count=param_count, size_bytes=size_bytes
        )
    print(f"{'registered' if created else 'already registered'}: {data['hash']} {data['name']}")
    return 0
