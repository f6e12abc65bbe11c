"""``coral key`` and ``coral channel``: team keys, and moving release channels through the registry's API.

::

    coral key create NAME [--out DIR]              # NAME.key (0600) and NAME.pub; the .pub's path alone on
                                                   # the last line
    coral key export NAME.key [--out FILE]          # the public key of a private one (PEM), for robots
    coral channel ls --backbone H [--channel NAME]
    coral channel gate --backbone H --channel NAME [--suite S] [--min-episodes N] [--min-success-rate X] [--min-gain X]
    coral channel promote EXPERT_ID --channel NAME [--key FILE] [--reason TEXT] [--dry-run]
    coral channel set EXPERT_ID --channel NAME --reason TEXT [--key FILE]      # no gate: an admin decision
    coral channel rollback --backbone H --task INSTRUCTION --channel NAME [--reason TEXT] [--key FILE]
    coral channel history --backbone H [--channel NAME] [--task INSTRUCTION] [--json]

The channel commands are clients of the API (``--registry URL`` / ``CORAL_REGISTRY_URL``,
``--token`` / ``CORAL_TOKEN``; moves and gates need scope admin, the rest read). A ``--key`` signs
the approval on this machine (``manager.signing``); the private key never leaves it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import click

from manager.cli_support import Group, examples
from registry.cli_common import remote_options


def _client(registry: str | None, token: str | None) -> Any:
    from manager.channels import ChannelClient

    return ChannelClient(registry, token)


def _key(path: Path | None) -> Any:
    if path is None:
        return None
    from manager.signing import load_signing_key

    return load_signing_key(path)


def _short(sha: str | None) -> str:
    return f"{sha[:12]}…" if sha else "-"


def _expert(eid: Any, sha: Any) -> str:
    return "nothing" if eid is None else f"expert {eid} ({_short(sha)})"


def _print_move(result: Mapping[str, Any]) -> None:
    ev = result["event"]
    gate = result.get("gate")
    if gate and gate.get("rules"):
        for rule in gate["rules"]:
            print(f"  {'ok  ' if rule['passed'] else 'FAIL'} {rule['rule']:17s} {rule['detail']}")
    signed = f"; signed by key {ev['signature_key_id']}" if ev.get("signature_key_id") else "; unsigned"
    print(
        f"{ev['action']}: channel {ev['name']!r} of {ev['task_instruction']!r}: "
        f"{_expert(ev['from_expert_id'], ev['from_sha256'])} -> {_expert(ev['to_expert_id'], ev['to_sha256'])} "
        f"by {ev['actor']}{signed} (history #{ev['id']})"
    )


# =========================================================================== coral key
@click.group(
    "key",
    cls=Group,
    help="Team signing keys (Ed25519) for channel promotions.",
    epilog=examples("coral key create team-2026 --out ~/.config/coral/keys", "coral key export team-2026.key"),
)
def key_group() -> None:
    pass


@key_group.command(
    "create",
    help="Write NAME.key (private, mode 0600) and NAME.pub; print the .pub's path alone on the last line.",
    epilog=examples("coral key create team-2026", "coral key create release --out /secure/keys"),
)
@click.argument("name")
@click.option(
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("."),
    show_default=True,
    help="folder to write the two files into",
)
def key_create(name: str, out: Path) -> int:
    from manager.signing import create_key

    files = create_key(name, out)
    print(f"private key: {files.private_path} (mode 0600: keep it with the team, never on robots or the registry)")
    print(f"key id: {files.key_id}")
    print("public key (give it to robots: CORAL_TRUSTED_KEYS=<path>):")
    print(str(files.public_path.resolve()))
    return 0


@key_group.command(
    "export",
    help="Print (or write with --out) the public key of the private key file KEY, for robots.",
    epilog=examples("coral key export team-2026.key", "coral key export team-2026.key --out robot/team.pub"),
)
@click.argument("key", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--out", type=click.Path(dir_okay=False, path_type=Path), help="write the PEM here instead of printing it"
)
def key_export(key: Path, out: Path | None) -> int:
    from manager.signing import load_signing_key

    public = load_signing_key(key).public
    pem = public.pem()
    if out is None:
        click.echo(pem.decode("ascii"), nl=False)
    else:
        out.write_bytes(pem)
        print(f"key id: {public.key_id}")
        print(str(out.resolve()))
    return 0


# =========================================================================== coral channel
@click.group(
    "channel",
    cls=Group,
    help="Release channels: which expert each task runs on robots following stable, canary, ...",
    epilog=examples(
        "coral channel promote 42 --channel canary --key team.key --reason 'try on 5 robots'",
        "coral channel rollback --backbone $BACKBONE --task 'open the drawer' --channel stable",
    ),
)
def channel_group() -> None:
    pass


@channel_group.command(
    "ls",
    help="List what each channel of each task points at.",
    epilog=examples(
        "coral channel ls --backbone $BACKBONE", "coral channel ls --backbone $BACKBONE --channel stable --json"
    ),
)
@remote_options
@click.option("--backbone", required=True, help="backbone hash")
@click.option("--channel", "name", help="only this channel")
@click.option("--json", "as_json", is_flag=True, help="print the records as JSON")
def channel_ls(registry: str | None, token: str | None, backbone: str, name: str | None, as_json: bool) -> int:
    with _client(registry, token) as client:
        rows = client.list_channels(backbone, channel=name)
    if as_json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'CHANNEL':10s} {'EXPERT':>7s} {'VER':>4s} {'SHA256':14s} {'SIGNED':8s} {'MOVED':17s} TASK")
    for r in rows:
        x = r.get("expert") or {}
        signed = ",".join(sorted({s["key_id"][:6] for s in r.get("signatures") or ()})) or "-"
        print(
            f"{r['channel']:10s} {x.get('id', '-')!s:>7s} {('v' + str(x['version'])) if x else '-':>4s} "
            f"{_short(x.get('sha256')):14s} {signed:8s} {r['updated_at'][:16]:17s} {r['task_instruction']}"
        )
    print(f"{len(rows)} pointer(s)")
    return 0


@channel_group.command(
    "gate",
    help="Show a channel's gate, or set it when a rule is given (rules not given are cleared).",
    epilog=examples(
        "coral channel gate --backbone $BACKBONE --channel stable",
        "coral channel gate --backbone $BACKBONE --channel stable --suite coral-tabletop "
        "--min-episodes 40 --min-gain 0.05",
    ),
)
@remote_options
@click.option("--backbone", required=True, help="backbone hash")
@click.option("--channel", "name", required=True, help="channel name, e.g. stable")
@click.option("--suite", help="the rules read the expert's newest evaluation on this suite (default: any suite)")
@click.option("--min-episodes", type=click.IntRange(min=1), help="the evaluation ran at least N episodes")
@click.option("--min-success-rate", type=click.FloatRange(0, 1), help="its success rate is at least X")
@click.option(
    "--min-gain",
    type=click.FloatRange(-1, 1),
    help="success rate minus the base's is at least X and its interval lies above zero",
)
@click.option(
    "--confidence", type=click.FloatRange(0.5, 0.999), default=0.95, show_default=True, help="of that interval"
)
@click.option("--require-signature", is_flag=True, help="promotions must carry a signed approval (--key)")
@click.option("--clear", is_flag=True, help="remove every rule (any live expert may be promoted)")
def channel_gate(
    registry: str | None,
    token: str | None,
    backbone: str,
    name: str,
    suite: str | None,
    min_episodes: int | None,
    min_success_rate: float | None,
    min_gain: float | None,
    confidence: float,
    require_signature: bool,
    clear: bool,
) -> int:
    rules = {"suite": suite, "min_episodes": min_episodes, "min_success_rate": min_success_rate, "min_gain": min_gain}
    with _client(registry, token) as client:
        if clear or any(v is not None for v in rules.values()) or require_signature:
            policy = {k: v for k, v in rules.items() if v is not None and not clear}
            policy.update(confidence=confidence, require_signature=require_signature and not clear)
            gate = client.set_gate(backbone, name, policy)
            print(f"gate of channel {name!r} set by {gate['updated_by']}:")
        else:
            gate = client.get_gate(backbone, name)
            if gate is None:
                print(f"channel {name!r} has no gate: any live expert of the backbone may be promoted")
                return 0
    for key in ("suite", "min_episodes", "min_success_rate", "min_gain", "confidence", "require_signature"):
        print(f"  {key:18s} {gate[key] if gate[key] is not None else '-'}")
    return 0


def _promote(
    registry: str | None,
    token: str | None,
    expert_id: int,
    name: str,
    key: Path | None,
    reason: str | None,
    check: bool,
) -> int:
    with _client(registry, token) as client:
        result = client.promote(expert_id, name, reason=reason, key=_key(key), check=check)
    _print_move(result)
    return 0


@channel_group.command(
    "promote",
    help="Point the channel of the expert's task at EXPERT_ID if it passes the channel's gate.",
    epilog=examples(
        "coral channel promote 42 --channel stable --key team.key --reason 'beats the base on 200 episodes'",
        "coral channel promote 42 --channel stable --dry-run",
    ),
)
@remote_options
@click.argument("expert_id", type=click.IntRange(min=1))
@click.option("--channel", "name", required=True, help="channel name, e.g. stable or canary")
@click.option("--key", type=click.Path(dir_okay=False, path_type=Path), help="team private key: sign the approval")
@click.option("--reason", help="why, for the history")
@click.option("--dry-run", is_flag=True, help="only show the gate's verdict")
def channel_promote(
    registry: str | None,
    token: str | None,
    expert_id: int,
    name: str,
    key: Path | None,
    reason: str | None,
    dry_run: bool,
) -> int:
    if dry_run:
        with _client(registry, token) as client:
            report = client.check_gate(expert_id, name)
        for rule in report["rules"]:
            print(f"  {'ok  ' if rule['passed'] else 'FAIL'} {rule['rule']:17s} {rule['detail']}")
        print(report["summary"])
        return 0 if report["passed"] else 1
    return _promote(registry, token, expert_id, name, key, reason, check=True)


@channel_group.command(
    "set",
    help="Point the channel at EXPERT_ID without the gate (recorded with the gate's verdict).",
    epilog=examples("coral channel set 17 --channel stable --reason 'first release' --key team.key"),
)
@remote_options
@click.argument("expert_id", type=click.IntRange(min=1))
@click.option("--channel", "name", required=True, help="channel name")
@click.option("--reason", required=True, help="why the gate is bypassed, for the history")
@click.option("--key", type=click.Path(dir_okay=False, path_type=Path), help="team private key: sign the approval")
def channel_set(
    registry: str | None, token: str | None, expert_id: int, name: str, reason: str, key: Path | None
) -> int:
    return _promote(registry, token, expert_id, name, key, reason, check=False)


@channel_group.command(
    "rollback",
    help="Undo the channel's newest promotion: back to the expert it ran before.",
    epilog=examples("coral channel rollback --backbone $BACKBONE --task 'open the drawer' --channel stable"),
)
@remote_options
@click.option("--backbone", required=True, help="backbone hash")
@click.option("--task", required=True, help="the task's instruction (compared normalized)")
@click.option("--channel", "name", required=True, help="channel name")
@click.option("--reason", help="why, for the history")
@click.option(
    "--key",
    type=click.Path(dir_okay=False, path_type=Path),
    help="sign a fresh approval (default: the one the earlier expert was promoted with)",
)
def channel_rollback(
    registry: str | None, token: str | None, backbone: str, task: str, name: str, reason: str | None, key: Path | None
) -> int:
    with _client(registry, token) as client:
        result = client.rollback(backbone, task, name, reason=reason, key=_key(key))
    _print_move(result)
    return 0


@channel_group.command(
    "history",
    help="Every move of the backbone's channels, newest first: who, when, from what to what, why.",
    epilog=examples(
        "coral channel history --backbone $BACKBONE",
        "coral channel history --backbone $BACKBONE --channel stable --task 'open the drawer'",
    ),
)
@remote_options
@click.option("--backbone", required=True, help="backbone hash")
@click.option("--channel", "name", help="only this channel")
@click.option("--task", help="only this task")
@click.option("--json", "as_json", is_flag=True, help="print the records as JSON")
def channel_history(
    registry: str | None, token: str | None, backbone: str, name: str | None, task: str | None, as_json: bool
) -> int:
    with _client(registry, token) as client:
        events = list(client.history(backbone, channel=name, task=task))
    if as_json:
        print(json.dumps(events, indent=2))
        return 0
    for ev in events:
        signed = f" signed:{ev['signature_key_id']}" if ev.get("signature_key_id") else ""
        why = f" — {ev['reason']}" if ev.get("reason") else ""
        print(
            f"#{ev['id']:<5} {ev['created_at'][:19]}  {ev['action']:8s} {ev['name']:10s} "
            f"{_expert(ev['from_expert_id'], ev['from_sha256'])} -> {_expert(ev['to_expert_id'], ev['to_sha256'])} "
            f"by {ev['actor']}{signed}  {ev['task_instruction']!r}{why}"
        )
    print(f"{len(events)} move(s)")
    return 0
