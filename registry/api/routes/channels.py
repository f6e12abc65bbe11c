"""Release channels: pointers per (backbone, task, name), gates, promotions, rollbacks, history, signatures.

=======================================================  =====  =================================================
route                                                    scope  what
=======================================================  =====  =================================================
``GET  /backbones/{hash}/channels``                      read   every pointer of the backbone (``?channel=&task=``)
``GET  /backbones/{hash}/channels/{name}``               read   one channel's state over all tasks; a long poll with
                                                                ``If-None-Match`` + ``?wait=S``
                                                                (``registry.channel_watch``)
``GET|PUT /backbones/{hash}/channels/{name}/gate``       read / admin   the gate (``registry.channels``)
``GET  /backbones/{hash}/channel-history``               read   the audit log, newest first
``GET  /experts/{id}/gate?channel=NAME``                 read   would a promotion pass? (changes nothing)
``GET  /experts/{id}/signatures``                        read   the signed approvals stored for the expert
``POST /channels/promote`` / ``set`` / ``rollback``      admin  move a pointer (one history row each)
=======================================================  =====  =================================================

Writes run in a worker thread in one write transaction, then wake this process's watchers before
answering, so a robot long-polling this process sees the move as soon as the promoter does.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request, Response, status
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from manager.signing import Signature
from registry import crud
from registry.api.deps import AdminDep, DatabaseDep, ReadDep, SessionDep, SessionReleasingRoute
from registry.api.responses import JSON_BODY_ERRORS, STORAGE_FULL, CursorQuery, responses
from registry.catalog_cache import etag_matches
from registry.channel_watch import MAX_WAIT_SECONDS, ChannelWatchHub
from registry.channels import GatePolicy, GateReport
from registry.crud import channels as channel_crud
from registry.db import Database
from registry.schemas import (
    CHANNEL_NAME_PATTERN,
    SHA256_PATTERN,
    ChannelEntryPublic,
    ChannelEventList,
    ChannelEventPublic,
    ChannelList,
    ChannelMove,
    ChannelMovePublic,
    ChannelRollback,
    ChannelSet,
    ChannelStatePublic,
    ExpertRef,
    GatePolicyIn,
    GatePublic,
    GateReportPublic,
    GateRulePublic,
    SignatureIn,
    SignatureList,
    SignaturePublic,
)

router = APIRouter(tags=["channels"], route_class=SessionReleasingRoute)
HashPath = Annotated[str, Path(pattern=SHA256_PATTERN, description="The backbone's content hash (64 lowercase hex).")]
NamePath = Annotated[str, Path(pattern=CHANNEL_NAME_PATTERN, description="The channel's name, e.g. stable or canary.")]
ExpertId = Annotated[int, Path(ge=1, le=2**31 - 1, description="The expert's id.")]
ChannelQuery = Annotated[str | None, Query(pattern=CHANNEL_NAME_PATTERN, description="Only this channel name.")]
TaskQuery = Annotated[
    str | None, Query(min_length=1, max_length=4000, description="Only this task (compared normalized).")
]


# --------------------------------------------------------------------------- schemas from rows
def entry_public(entry: channel_crud.Entry) -> ChannelEntryPublic:
    c = entry.channel
    return ChannelEntryPublic(
        backbone_hash=c.backbone_hash,
        channel=c.name,
        task_instruction=c.task_instruction,
        normalized_instruction=c.normalized_instruction,
        expert=ExpertRef.model_validate(entry.expert) if entry.expert is not None else None,
        signatures=[SignaturePublic.model_validate(s) for s in entry.signatures],
        revision=c.revision,
        updated_at=c.updated_at,
        updated_by=c.updated_by,
    )


def report_public(report: GateReport) -> GateReportPublic:
    return GateReportPublic(
        passed=report.passed,
        backbone_hash=report.backbone_hash,
        channel=report.channel,
        expert_id=report.expert_id,
        evaluation_id=report.evaluation_id,
        summary=report.summary,
        rules=[GateRulePublic(rule=r.rule, passed=r.passed, detail=r.detail) for r in report.rules],
    )


def move_public(move: channel_crud.Move) -> ChannelMovePublic:
    return ChannelMovePublic(
        event=ChannelEventPublic.model_validate(move.event),
        entry=entry_public(move.entry),
        gate=report_public(move.gate) if move.gate is not None else None,
    )


def build_state(session: object, backbone_hash: str, name: str) -> bytes:
    """The body of ``GET /backbones/{hash}/channels/{name}`` (the bytes its ETag hashes)."""
    assert isinstance(session, Session)
    entries = channel_crud.list_channels(session, backbone_hash=backbone_hash, name=name)
    state = ChannelStatePublic(backbone_hash=backbone_hash, channel=name, entries=[entry_public(e) for e in entries])
    return state.model_dump_json().encode()


async def channel_hub(request: Request) -> ChannelWatchHub:
    """This process's hub, made on first use (the event loop is single-threaded: no race)."""
    hub: ChannelWatchHub | None = getattr(request.app.state, "channel_hub", None)
    if hub is None:
        hub = ChannelWatchHub(request.app.state.db, build_state)
        request.app.state.channel_hub = hub
    return hub


def _signature(body: SignatureIn | None) -> Signature | None:
    if body is None:
        return None
    return Signature(key_id="", public_key=body.public_key, payload=body.payload, signature=body.signature)


async def _write(request: Request, db: Database, work: Any) -> Any:
    """``work(session)`` in one write transaction (retried once if a concurrent first move created the same
    pointer), then the local watchers woken before the answer goes out."""

    def run() -> Any:
        for attempt in (1, 2):
            try:
                with db.write() as session:
                    return work(session)
            except IntegrityError:
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    result = await run_in_threadpool(run)
    await (await channel_hub(request)).refresh()
    return result


# --------------------------------------------------------------------------- reads
@router.get("/backbones/{hash}/channels", response_model=ChannelList, responses=responses(401, 404, 422))
def list_channels(
    hash: HashPath, session: SessionDep, _: ReadDep, channel: ChannelQuery = None, task: TaskQuery = None
) -> ChannelList:
    """Every task's pointers on the backbone, by task then channel name."""
    entries = channel_crud.list_channels(session, backbone_hash=hash, name=channel, task=task)
    data = [entry_public(e) for e in entries]
    return ChannelList(data=data, count=len(data), next=None)


@router.get(
    "/backbones/{hash}/channels/{name}",
    response_model=ChannelStatePublic,
    responses={
        **responses(401, 404, 422),
        304: {"description": "If-None-Match matched the state's ETag (and, with `wait`, it did not change in time)."},
    },
)
async def get_channel_state(
    hash: HashPath,
    name: NamePath,
    request: Request,
    _: ReadDep,
    wait: Annotated[
        float,
        Query(
            ge=0,
            le=MAX_WAIT_SECONDS,
            description=(
                "With If-None-Match: seconds to wait for the state to change before answering 304 (a long poll)."
            ),
        ),
    ] = 0,
) -> Response:
    """What a robot following this channel runs: every task's expert and its approvals for the channel.

    The ETag is the sha256 of the body. With ``If-None-Match`` set to it and ``wait`` > 0 the answer comes
    as soon as the channel moves (200), or after ``wait`` seconds unchanged (304).
    """
    hub = await channel_hub(request)
    inm = request.headers.get("if-none-match")
    key = (hash, name)
    if inm is None or wait <= 0:
        page = await hub.state(key)
        if inm is not None and etag_matches(inm, page.etag):
            return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers={"ETag": page.etag})
    else:
        got = await hub.wait(key, inm.strip(), wait)
        if got is None:
            return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers={"ETag": inm.strip()})
        page = got
    return Response(page.body, media_type="application/json", headers={"ETag": page.etag, "Cache-Control": "no-cache"})


@router.get("/backbones/{hash}/channels/{name}/gate", response_model=GatePublic, responses=responses(401, 404, 422))
def get_gate(hash: HashPath, name: NamePath, session: SessionDep, _: ReadDep) -> GatePublic:
    gate = channel_crud.get_gate(session, backbone_hash=hash, name=name)
    if gate is None:
        from manager.errors import NotFoundError

        raise NotFoundError(
            f"channel {name!r} on backbone {hash[:12]}… has no gate: any live expert may be promoted",
            field="name",
            fix="Set one with `coral channel gate --backbone H --channel NAME ...`.",
            status_code=404,
        )
    return GatePublic.model_validate(gate)


@router.put(
    "/backbones/{hash}/channels/{name}/gate",
    response_model=GatePublic,
    responses=responses(401, 403, 404, *JSON_BODY_ERRORS, STORAGE_FULL),
)
async def set_gate(
    hash: HashPath, name: NamePath, body: GatePolicyIn, request: Request, db: DatabaseDep, principal: AdminDep
) -> GatePublic:
    """Set what a promotion to this channel (every task of it, on this backbone) requires; unset rules are cleared."""
    policy = GatePolicy(
        body.suite, body.min_episodes, body.min_success_rate, body.min_gain, body.confidence, body.require_signature
    )

    def work(session: Session) -> GatePublic:
        gate = channel_crud.set_gate(session, backbone_hash=hash, name=name, policy=policy, actor=principal.name)
        return GatePublic.model_validate(gate)

    result: GatePublic = await _write(request, db, work)
    return result


@router.get("/backbones/{hash}/channel-history", response_model=ChannelEventList, responses=responses(401, 404, 422))
def channel_history(
    hash: HashPath,
    session: SessionDep,
    _: ReadDep,
    channel: ChannelQuery = None,
    task: TaskQuery = None,
    limit: Annotated[int, Query(ge=1, le=crud.MAX_LIMIT)] = crud.DEFAULT_LIMIT,
    cursor: CursorQuery = None,
) -> ChannelEventList:
    """Every move of the backbone's channels, newest first: who, when, from which expert to which, why."""
    rows, count, nxt = channel_crud.list_events(
        session, backbone_hash=hash, name=channel, task=task, limit=limit, cursor=cursor
    )
    return ChannelEventList(data=[ChannelEventPublic.model_validate(r) for r in rows], count=count, next=nxt)


@router.get("/experts/{expert_id}/gate", response_model=GateReportPublic, responses=responses(401, 404, 422))
def check_gate(
    expert_id: ExpertId,
    session: SessionDep,
    _: ReadDep,
    channel: Annotated[str, Query(pattern=CHANNEL_NAME_PATTERN, description="The channel to check against.")],
) -> GateReportPublic:
    """The gate's verdict, rule by rule, if this expert were promoted to ``channel`` now (a signature
    counted as missing)."""
    expert = crud.get_expert(session, expert_id=expert_id)
    return report_public(channel_crud.check_gate(session, expert=expert, name=channel, signed=False))


@router.get("/experts/{expert_id}/signatures", response_model=SignatureList, responses=responses(401, 404, 422))
def list_signatures(expert_id: ExpertId, session: SessionDep, _: ReadDep) -> SignatureList:
    """Every signed approval stored for the expert (a robot checks them against its own trusted keys)."""
    crud.get_expert(session, expert_id=expert_id)
    rows = channel_crud.expert_signatures(session, expert_id=expert_id)
    return SignatureList(data=[SignaturePublic.model_validate(r) for r in rows], count=len(rows), next=None)


# --------------------------------------------------------------------------- moves
_MOVE_RESPONSES = responses(401, 403, 404, 409, *JSON_BODY_ERRORS, STORAGE_FULL)


async def _point(
    body: ChannelMove | ChannelSet, request: Request, db: DatabaseDep, *, actor: str, check: bool
) -> ChannelMovePublic:
    """Promote and set differ only in whether the gate may refuse the move."""
    sig = _signature(body.signature)

    def work(session: Session) -> ChannelMovePublic:
        return move_public(
            channel_crud.promote(
                session,
                expert_id=body.expert_id,
                name=body.channel,
                actor=actor,
                reason=body.reason,
                signature=sig,
                check=check,
            )
        )

    result: ChannelMovePublic = await _write(request, db, work)
    return result


@router.post("/channels/promote", response_model=ChannelMovePublic, responses=_MOVE_RESPONSES)
async def promote(body: ChannelMove, request: Request, db: DatabaseDep, principal: AdminDep) -> ChannelMovePublic:
    """Point the channel of the expert's task at it, if it passes the channel's gate (else 409 ``gate_failed``
    naming each failed rule and its numbers). Recorded in the history with the gate's verdict."""
    return await _point(body, request, db, actor=principal.name, check=True)


@router.post("/channels/set", response_model=ChannelMovePublic, responses=_MOVE_RESPONSES)
async def set_channel(body: ChannelSet, request: Request, db: DatabaseDep, principal: AdminDep) -> ChannelMovePublic:
    """Point the channel at the expert without checking the gate (an admin's decision; a ``reason`` is required).
    The gate's verdict is still recorded in the history, so what was bypassed stays visible."""
    return await _point(body, request, db, actor=principal.name, check=False)


@router.post("/channels/rollback", response_model=ChannelMovePublic, responses=_MOVE_RESPONSES)
async def rollback(body: ChannelRollback, request: Request, db: DatabaseDep, principal: AdminDep) -> ChannelMovePublic:
    """Undo the channel's newest promotion (or set) not yet rolled back: back to the expert it ran before."""
    sig = _signature(body.signature)

    def work(session: Session) -> ChannelMovePublic:
        return move_public(
            channel_crud.rollback(
                session,
                backbone_hash=body.backbone_hash,
                task=body.task_instruction,
                name=body.channel,
                actor=principal.name,
                reason=body.reason,
                signature=sig,
            )
        )

    result: ChannelMovePublic = await _write(request, db, work)
    return result
