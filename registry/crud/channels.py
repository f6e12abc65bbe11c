"""Channels: pointers per (backbone, task, name), their gates, signed approvals and the append-only history.

Every move (``set``, ``promote``, ``rollback``) updates the pointer and appends one
:class:`~registry.models.ChannelEvent` in the caller's transaction, so the history and the
pointers never disagree. A signature is verified (``manager.signing.verify_signature``) and
checked against the expert and the channel before it is stored; whether its key is one a robot
trusts is for the robot to decide. Like the rest of ``registry.crud`` these functions flush but
never commit.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from manager.errors import ConflictError, NotFoundError
from manager.signing import CHANNEL_RE, PublicKey, Signature, verify_signature
from manager.text import normalize_instruction
from registry.channels import EvaluationView, GatePolicy, GateReport, evaluate_gate
from registry.crud.backbones import get_backbone
from registry.crud.experts import get_expert
from registry.crud.pages import DEFAULT_LIMIT, check_limit, decode_cursor, encode_cursor
from registry.errors import RequestError
from registry.models import Channel, ChannelEvent, ChannelGate, Evaluation, Expert, ExpertSignature, utcnow

#: A signature posted with a move must have been made this recently (a replayed old approval is refused)...
SIGNATURE_MAX_AGE = timedelta(hours=1)
#: ... and not in the future by more than a clock may drift.
SIGNATURE_MAX_SKEW = timedelta(minutes=5)
ACTIONS = ("set", "promote", "rollback")


def check_channel_name(name: str) -> str:
    if not CHANNEL_RE.match(name):
        raise RequestError(
            f"{name!r} is not a channel name",
            field="channel",
            fix="Use lowercase letters, digits, '.', '_' or '-', starting with a letter or digit "
            "(e.g. stable, canary).",
        )
    return name


# --------------------------------------------------------------------------- gates
def get_gate(session: Session, *, backbone_hash: str, name: str) -> ChannelGate | None:
    return session.scalar(
        select(ChannelGate).where(ChannelGate.backbone_hash == backbone_hash, ChannelGate.name == name)
    )


def set_gate(session: Session, *, backbone_hash: str, name: str, policy: GatePolicy, actor: str) -> ChannelGate:
    """Create or replace the gate of a channel (every rule as given; unset ones are cleared)."""
    check_channel_name(name)
    get_backbone(session, hash=backbone_hash)
    gate = get_gate(session, backbone_hash=backbone_hash, name=name)
    if gate is None:
        gate = ChannelGate(backbone_hash=backbone_hash, name=name)
        session.add(gate)
    gate.suite = policy.suite
    gate.min_episodes = policy.min_episodes
    gate.min_success_rate = policy.min_success_rate
    gate.min_gain = policy.min_gain
    gate.confidence = policy.confidence
    gate.require_signature = policy.require_signature
    gate.updated_at = utcnow()
    gate.updated_by = actor
    session.flush()
    return gate


def list_gates(session: Session, *, backbone_hash: str) -> list[ChannelGate]:
    return list(
        session.scalars(
            select(ChannelGate).where(ChannelGate.backbone_hash == backbone_hash).order_by(ChannelGate.name)
        )
    )


def evaluations_newest_first(session: Session, *, expert_id: int) -> list[EvaluationView]:
    rows = session.scalars(
        select(Evaluation).where(Evaluation.expert_id == expert_id).order_by(Evaluation.id.desc()).limit(1000)
    )
    return [EvaluationView.of(r) for r in rows]


def check_gate(session: Session, *, expert: Expert, name: str, signed: bool) -> GateReport:
    """The gate of ``name`` on the expert's backbone, checked against the expert now (changes nothing)."""
    policy = GatePolicy.of(get_gate(session, backbone_hash=expert.backbone_hash, name=name))
    return evaluate_gate(
        policy,
        channel=name,
        channel_backbone=expert.backbone_hash,
        expert_id=expert.id,
        expert_backbone=expert.backbone_hash,
        yanked=expert.yanked,
        evaluations=evaluations_newest_first(session, expert_id=expert.id) if policy.reads_evaluation else [],
        signed=signed,
    )


# --------------------------------------------------------------------------- signatures
def check_signature(
    expert: Expert, channel: str, sig: Signature, *, now: datetime | None = None, fresh: bool = True
) -> datetime:
    """Verify ``sig`` and that it approves exactly this expert for this channel; its ``signed_at``."""
    try:
        approval = verify_signature(sig)
    except ValueError as exc:
        raise RequestError(
            f"the signature does not verify: {exc}",
            field="signature",
            fix="Sign with `coral channel promote ... --key TEAM.key`, which writes the canonical payload.",
        ) from None
    want = {
        "sha256": expert.sha256,
        "backbone_hash": expert.backbone_hash,
        "task": expert.normalized_instruction,
        "channel": channel,
    }
    got = {
        "sha256": approval.sha256,
        "backbone_hash": approval.backbone_hash,
        "task": approval.task,
        "channel": approval.channel,
    }
    wrong = [f"{k} {got[k]!r} (this move: {want[k]!r})" for k in want if got[k] != want[k]]
    if wrong:
        raise RequestError(
            f"the signature approves something else: {'; '.join(wrong)}",
            field="signature",
            fix="Sign the expert and channel of this very move (`coral channel promote ID --channel NAME --key K`).",
        )
    now = now or datetime.now(timezone.utc)
    if fresh and not now - SIGNATURE_MAX_AGE <= approval.signed_at <= now + SIGNATURE_MAX_SKEW:
        raise RequestError(
            f"the signature was made at {approval.signed_at:%Y-%m-%d %H:%M:%S} UTC; "
            "a move accepts approvals made within "
            f"the last {int(SIGNATURE_MAX_AGE.total_seconds() // 60)} minutes",
            field="signature",
            fix="Sign again now (a stored approval is reused by rollbacks without sending it), and check the clocks.",
        )
    return approval.signed_at


def store_signature(
    session: Session, *, expert: Expert, channel: str, sig: Signature, uploader: str | None, signed_at: datetime
) -> ExpertSignature:
    existing = session.scalar(select(ExpertSignature).where(ExpertSignature.signature == sig.signature))
    if existing is not None:
        return existing
    row = ExpertSignature(
        expert_id=expert.id,
        sha256=expert.sha256,
        channel=channel,
        signed_at=signed_at,
        key_id=sig.key_id or "",
        public_key=sig.public_key,
        payload=sig.payload,
        signature=sig.signature,
        uploader=uploader,
    )
    # The key id is the registry's to compute, not the sender's to claim.
    row.key_id = PublicKey.from_b64(sig.public_key).key_id
    session.add(row)
    session.flush()
    return row


def expert_signatures(session: Session, *, expert_id: int, channel: str | None = None) -> list[ExpertSignature]:
    stmt = select(ExpertSignature).where(ExpertSignature.expert_id == expert_id)
    if channel is not None:
        stmt = stmt.where(ExpertSignature.channel == channel)
    return list(session.scalars(stmt.order_by(ExpertSignature.id)))


# --------------------------------------------------------------------------- pointers
def get_channel(
    session: Session, *, backbone_hash: str, name: str, normalized_instruction: str, for_update: bool = False
) -> Channel | None:
    stmt = select(Channel).where(
        Channel.backbone_hash == backbone_hash,
        Channel.name == name,
        Channel.normalized_instruction == normalized_instruction,
    )
    if for_update:
        stmt = stmt.with_for_update()
    return session.scalar(stmt)


@dataclass(frozen=True)
class Entry:
    """A pointer with what it points at, read in one go (routes build schemas from these while the session is open)."""

    channel: Channel
    expert: Expert | None
    signatures: list[ExpertSignature]


def _entries(session: Session, channels: list[Channel]) -> list[Entry]:
    ids = {c.expert_id for c in channels if c.expert_id is not None}
    experts = {e.id: e for e in session.scalars(select(Expert).where(Expert.id.in_(ids)))} if ids else {}
    sigs: dict[tuple[int, str], list[ExpertSignature]] = {}
    if ids:
        for s in session.scalars(
            select(ExpertSignature).where(ExpertSignature.expert_id.in_(ids)).order_by(ExpertSignature.id)
        ):
            sigs.setdefault((s.expert_id, s.channel), []).append(s)
    return [
        Entry(
            c,
            experts.get(c.expert_id) if c.expert_id is not None else None,
            sigs.get((c.expert_id, c.name), []) if c.expert_id is not None else [],
        )
        for c in channels
    ]


def list_channels(
    session: Session, *, backbone_hash: str, name: str | None = None, task: str | None = None
) -> list[Entry]:
    """Every pointer of the backbone (filtered by channel name and task), by task then name."""
    get_backbone(session, hash=backbone_hash)
    stmt = select(Channel).where(Channel.backbone_hash == backbone_hash)
    if name is not None:
        stmt = stmt.where(Channel.name == name)
    if task is not None:
        stmt = stmt.where(Channel.normalized_instruction == normalize_instruction(task))
    return _entries(session, list(session.scalars(stmt.order_by(Channel.normalized_instruction, Channel.name))))


def channel_entry(session: Session, channel: Channel) -> Entry:
    return _entries(session, [channel])[0]


@dataclass(frozen=True)
class Move:
    entry: Entry
    event: ChannelEvent
    gate: GateReport | None


def _move(
    session: Session,
    *,
    action: str,
    expert: Expert,
    name: str,
    actor: str,
    reason: str | None,
    signature: ExpertSignature | None,
    gate: GateReport | None,
) -> Move:
    assert action in ACTIONS
    channel = get_channel(
        session,
        backbone_hash=expert.backbone_hash,
        name=name,
        normalized_instruction=expert.normalized_instruction,
        for_update=True,
    )
    before_id: int | None = None
    before_sha: str | None = None
    if channel is None:
        channel = Channel(
            backbone_hash=expert.backbone_hash,
            name=name,
            normalized_instruction=expert.normalized_instruction,
            task_instruction=expert.task_instruction,
            revision=0,
        )
        session.add(channel)
    else:
        before_id = channel.expert_id
        if before_id is not None:
            before_sha = session.scalar(select(Expert.sha256).where(Expert.id == before_id))
    channel.expert_id = expert.id
    channel.signature_id = signature.id if signature is not None else None
    channel.revision = (channel.revision or 0) + 1
    channel.updated_at = utcnow()
    channel.updated_by = actor
    event = ChannelEvent(
        backbone_hash=expert.backbone_hash,
        name=name,
        normalized_instruction=expert.normalized_instruction,
        task_instruction=channel.task_instruction,
        action=action,
        from_expert_id=before_id,
        from_sha256=before_sha,
        to_expert_id=expert.id,
        to_sha256=expert.sha256,
        actor=actor,
        reason=reason,
        gate=gate.to_dict() if gate is not None else None,
        signature_key_id=signature.key_id if signature is not None else None,
    )
    session.add(event)
    session.flush()
    return Move(channel_entry(session, channel), event, gate)


def _signature_for(
    session: Session, expert: Expert, name: str, sig: Signature | None, uploader: str
) -> ExpertSignature | None:
    if sig is None:
        return None
    signed_at = check_signature(expert, name, sig)
    return store_signature(session, expert=expert, channel=name, sig=sig, uploader=uploader, signed_at=signed_at)


def promote(
    session: Session,
    *,
    expert_id: int,
    name: str,
    actor: str,
    reason: str | None,
    signature: Signature | None,
    check: bool = True,
) -> Move:
    """Point channel ``name`` of the expert's task at it; ``check``: the gate must pass (``promote``), else ``set``."""
    check_channel_name(name)
    expert = get_expert(session, expert_id=expert_id)
    stored = _signature_for(session, expert, name, signature, actor)
    if check:
        report = check_gate(session, expert=expert, name=name, signed=stored is not None)
        report.raise_if_failed()
    else:
        if expert.yanked:
            raise ConflictError(
                f"expert {expert.id} is yanked; a channel never points at a yanked expert",
                field="expert_id",
                fix="Promote or set another expert of the task.",
                status_code=409,
            )
        # Recorded with the move: what the gate would have said, so the history shows what was bypassed.
        report = check_gate(session, expert=expert, name=name, signed=stored is not None)
    current = get_channel(
        session, backbone_hash=expert.backbone_hash, name=name, normalized_instruction=expert.normalized_instruction
    )
    if current is not None and current.expert_id == expert.id:
        raise ConflictError(
            f"channel {name!r} of {expert.task_instruction!r} already points at expert {expert.id}",
            field="expert_id",
            fix="Nothing to do; `coral channel history` shows how it got there.",
            status_code=409,
        )
    return _move(
        session,
        action="promote" if check else "set",
        expert=expert,
        name=name,
        actor=actor,
        reason=reason,
        signature=stored,
        gate=report,
    )


def rollback_target(session: Session, *, backbone_hash: str, name: str, normalized_instruction: str) -> int | None:
    """The expert a rollback returns to: undo the newest forward move (set/promote) not already undone.

    Read from the history: forward moves push their target, rollbacks pop, so repeated rollbacks walk
    back through the promotions instead of toggling between two experts.
    """
    stack: list[int | None] = []
    events = session.scalars(
        select(ChannelEvent)
        .where(
            ChannelEvent.backbone_hash == backbone_hash,
            ChannelEvent.name == name,
            ChannelEvent.normalized_instruction == normalized_instruction,
        )
        .order_by(ChannelEvent.id)
    )
    for ev in events:
        if ev.action == "rollback":
            if stack:
                stack.pop()
        else:
            if not stack and ev.from_expert_id is not None:
                stack.append(ev.from_expert_id)
            stack.append(ev.to_expert_id)
    return stack[-2] if len(stack) >= 2 else None


def rollback(
    session: Session,
    *,
    backbone_hash: str,
    task: str,
    name: str,
    actor: str,
    reason: str | None,
    signature: Signature | None,
) -> Move:
    check_channel_name(name)
    get_backbone(session, hash=backbone_hash)
    norm = normalize_instruction(task)
    current = get_channel(session, backbone_hash=backbone_hash, name=name, normalized_instruction=norm, for_update=True)
    if current is None:
        raise NotFoundError(
            f"task {task!r} has no channel {name!r} on backbone {backbone_hash[:12]}…",
            field="channel",
            fix="`coral channel history --backbone H` lists the channels that exist.",
            status_code=404,
        )
    target_id = rollback_target(session, backbone_hash=backbone_hash, name=name, normalized_instruction=norm)
    if target_id is None:
        raise ConflictError(
            f"channel {name!r} of {current.task_instruction!r} has no earlier expert to roll back to",
            field="channel",
            fix="Promote or set another expert instead.",
            status_code=409,
        )
    target = session.get(Expert, target_id)
    if target is None:
        raise ConflictError(
            f"channel {name!r} would roll back to expert {target_id}, which was purged",
            field="channel",
            fix="Promote or `coral channel set` an expert that exists.",
            status_code=409,
        )
    stored = _signature_for(session, target, name, signature, actor)
    if stored is None:
        # The approval it was promoted with, if any: the team approved exactly this expert for this channel then.
        earlier = expert_signatures(session, expert_id=target.id, channel=name)
        stored = earlier[-1] if earlier else None
    gate = get_gate(session, backbone_hash=backbone_hash, name=name)
    if gate is not None and gate.require_signature and stored is None:
        raise ConflictError(
            f"channel {name!r} requires a signed approval and expert {target.id} has none for it",
            field="signature",
            fix="Roll back with --key TEAM.key to sign it now.",
            status_code=409,
        )
    return _move(
        session, action="rollback", expert=target, name=name, actor=actor, reason=reason, signature=stored, gate=None
    )


# --------------------------------------------------------------------------- history
def list_events(
    session: Session,
    *,
    backbone_hash: str,
    name: str | None = None,
    task: str | None = None,
    limit: int = DEFAULT_LIMIT,
    cursor: str | None = None,
) -> tuple[list[ChannelEvent], int, str | None]:
    """The history of the backbone's channels, newest first."""
    check_limit(limit)
    get_backbone(session, hash=backbone_hash)
    conds: list[Any] = [ChannelEvent.backbone_hash == backbone_hash]
    if name is not None:
        conds.append(ChannelEvent.name == name)
    if task is not None:
        conds.append(ChannelEvent.normalized_instruction == normalize_instruction(task))
    stmt = select(ChannelEvent).where(*conds)
    if cursor:
        (before,) = decode_cursor(cursor, ["int"])
        stmt = stmt.where(ChannelEvent.id < before)
    rows = list(session.scalars(stmt.order_by(ChannelEvent.id.desc()).limit(limit + 1)))
    count = session.scalar(select(func.count(ChannelEvent.id)).where(*conds)) or 0
    nxt = encode_cursor([rows[limit - 1].id]) if len(rows) > limit else None
    return rows[:limit], count, nxt


def channel_names(session: Session, *, backbone_hash: str) -> list[str]:
    names = set(session.scalars(select(Channel.name).where(Channel.backbone_hash == backbone_hash).distinct()))
    names |= set(session.scalars(select(ChannelGate.name).where(ChannelGate.backbone_hash == backbone_hash)))
    return sorted(names)
