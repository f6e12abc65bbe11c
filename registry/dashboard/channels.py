"""The dashboard's release page, ``/channels``: per task, its channels, what each points at, the candidates
that pass or fail each channel's gate (and why), and the history; a promote button for signed-in admins.

Sign-in is the dashboard's own (``/dashboard/login``, the token kept in an HttpOnly, SameSite=Strict
cookie): signing in with a token of scope ``admin`` shows the buttons; the server checks the scope
again on every promotion, which it makes exactly as ``POST /api/v1/channels/promote`` does (the
gate checked, one history row, the watchers woken). A promotion from here carries no signature —
the private key never reaches the registry — so each candidate also shows the ``coral channel
promote ... --key`` command that signs it; where the gate requires a signature the button is off.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Annotated, Any
from urllib.parse import quote, urlencode

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from manager.errors import CoralError
from registry.api.deps import DatabaseDep, SessionDep, SessionReleasingRoute, SettingsDep
from registry.auth import Principal, authenticate
from registry.channel_watch import read_generation as read_channel_generation
from registry.channels import GateReport
from registry.crud import channels as channel_crud
from registry.dashboard import experts_table, freshness
from registry.dashboard.routes import TOKEN_COOKIE, _common, _login_needed, _page
from registry.db import Database
from registry.models import Backbone, ChannelEvent, ChannelGate, Expert, ExpertSignature

router = APIRouter(include_in_schema=False, route_class=SessionReleasingRoute)

#: Tasks shown per page, and candidates per task (the newest live experts not on the channel).
MAX_TASKS = 50
MAX_CANDIDATES = 5
HISTORY_ROWS = 50
#: Channels offered on a backbone that has none yet.
DEFAULT_CHANNELS = ("stable", "canary")


@dataclass(frozen=True)
class Pointer:
    name: str
    expert: Expert | None
    signatures: list[ExpertSignature]
    revision: int
    updated_at: Any
    updated_by: str | None


@dataclass(frozen=True)
class Candidate:
    expert: Expert
    channel: str
    report: GateReport
    command: str
    on_it: bool = False


@dataclass
class TaskView:
    task_instruction: str
    normalized_instruction: str
    pointers: dict[str, Pointer] = field(default_factory=dict)
    candidates: list[Candidate] = field(default_factory=list)


@dataclass
class ReleasePage:
    backbone: Backbone | None
    backbones: list[Backbone]
    names: list[str]
    gates: dict[str, ChannelGate]
    tasks: list[TaskView]
    history: list[ChannelEvent]
    history_count: int
    truncated: bool


def _principal(request: Request, db: Database) -> Principal | None:
    """Who is signed in to the dashboard (the cookie, else an Authorization header), or None."""
    header = request.headers.get("authorization")
    cookie = request.cookies.get(TOKEN_COOKIE)
    if not header and cookie:
        header = f"Bearer {cookie}"
    if not header:
        return None
    try:
        with db.read() as session:
            return authenticate(session, header)
    except CoralError:
        return None


def change_token(session: Session) -> str:
    """Moves with the catalog (new experts, evaluations) and with the channels (moves, gates)."""
    return f"{freshness.change_token(session)}-c{read_channel_generation(session)}"


def release_page(session: Session, *, backbone_hash: str, task: str | None, registry: str) -> ReleasePage:
    backbones = experts_table.backbone_choices(session)
    backbone = next((b for b in backbones if b.hash == backbone_hash), None)
    if backbone is None and backbones and not backbone_hash:
        backbone = backbones[0]
    if backbone is None:
        return ReleasePage(None, backbones, [], {}, [], [], 0, False)
    bb = backbone.hash
    entries = channel_crud.list_channels(session, backbone_hash=bb, task=task)
    gates = {g.name: g for g in channel_crud.list_gates(session, backbone_hash=bb)}
    names = sorted({e.channel.name for e in entries} | set(gates)) or list(DEFAULT_CHANNELS)
    tasks: dict[str, TaskView] = {}
    for e in entries:
        c = e.channel
        view = tasks.setdefault(c.normalized_instruction, TaskView(c.task_instruction, c.normalized_instruction))
        view.pointers[c.name] = Pointer(c.name, e.expert, e.signatures, c.revision, c.updated_at, c.updated_by)
    if task is not None:
        from manager.text import normalize_instruction

        norm = normalize_instruction(task)
        if norm not in tasks:
            first = session.scalar(
                select(Expert.task_instruction)
                .where(Expert.backbone_hash == bb, Expert.normalized_instruction == norm)
                .limit(1)
            )
            if first is not None:
                tasks[norm] = TaskView(first, norm)
    ordered = sorted(tasks.values(), key=lambda t: t.normalized_instruction)
    truncated = len(ordered) > MAX_TASKS
    for view in ordered[:MAX_TASKS]:
        live = list(
            session.scalars(
                select(Expert)
                .where(
                    Expert.backbone_hash == bb,
                    Expert.normalized_instruction == view.normalized_instruction,
                    Expert.yanked.is_(False),
                )
                .order_by(Expert.created_at.desc(), Expert.id.desc())
                .limit(MAX_CANDIDATES + len(names))
            )
        )
        for name in names:
            current = view.pointers.get(name)
            shown = 0
            for expert in live:
                if shown >= MAX_CANDIDATES:
                    break
                if current is not None and current.expert is not None and current.expert.id == expert.id:
                    continue
                report = channel_crud.check_gate(session, expert=expert, name=name, signed=False)
                command = f"coral channel promote {expert.id} --channel {name} --key TEAM.key --registry {registry}"
                view.candidates.append(Candidate(expert, name, report, command))
                shown += 1
    history, count, _ = channel_crud.list_events(session, backbone_hash=bb, limit=HISTORY_ROWS)
    return ReleasePage(backbone, backbones, names, gates, ordered[:MAX_TASKS], history, count, truncated)


def _url(backbone: str, task: str | None = None, **extra: str) -> str:
    params = {"backbone": backbone, **({"task": task} if task else {}), **extra}
    return "/channels?" + urlencode(params, quote_via=quote)


@router.get("/channels", response_class=HTMLResponse)
def channels_page(
    request: Request,
    session: SessionDep,
    db: DatabaseDep,
    settings: SettingsDep,
    backbone: str = "",
    task: str = "",
    moved: str = "",
    error: str = "",
) -> Response:
    if (denied := _login_needed(request, db, settings)) is not None:
        return denied
    started = time.perf_counter()
    principal = _principal(request, db)
    registry = str(request.base_url).rstrip("/")
    token = change_token(session)
    page = release_page(session, backbone_hash=backbone.strip().lower(), task=task.strip() or None, registry=registry)
    common = _common(request, session, "channels", started, token)
    common["changes_url"] = "/dashboard/channels/changes"
    return _page(
        "channels.html",
        rel=page,
        admin=principal is not None and principal.has("admin"),
        signed_in_as=principal.name if principal is not None else None,
        task_filter=task,
        moved=moved,
        error=error,
        url=_url,
        history_cmd=f"coral channel history --backbone {page.backbone.hash} --registry {registry}"
        if page.backbone
        else "",
        **common,
    )


@router.get("/dashboard/channels/changes")
def channel_changes(request: Request, session: SessionDep, db: DatabaseDep, settings: SettingsDep) -> Response:
    """``{"token": ...}`` for the release page's live refresh: moves with the catalog and with the channels."""
    if _login_needed(request, db, settings) is not None:
        return JSONResponse({"error": "unauthorized", "detail": "log in to the dashboard first", "field": None}, 401)
    return JSONResponse({"token": change_token(session)}, headers={"Cache-Control": "no-store"})


@router.post("/dashboard/channels/promote")
async def promote_from_dashboard(
    request: Request,
    db: DatabaseDep,
    expert_id: Annotated[int, Form(ge=1, le=2**31 - 1)],
    channel: Annotated[str, Form(max_length=64)],
    backbone: Annotated[str, Form(max_length=64)],
    reason: Annotated[str, Form(max_length=2000)] = "",
    task: Annotated[str, Form(max_length=4000)] = "",
) -> Response:
    """The promote button: an admin's promotion, gate checked, unsigned (see the module docstring)."""
    # The cookie is SameSite=Strict already; a post another site made is refused outright as well. (The pages
    # send no referrer, so a browser's own same-origin form says Origin: null; Sec-Fetch-Site still tells.)
    origin = request.headers.get("origin")
    site = request.headers.get("sec-fetch-site")
    foreign_origin = origin not in (None, "null") and origin.rstrip("/") != str(request.base_url).rstrip("/")
    if foreign_origin or site not in (None, "same-origin", "none"):
        return JSONResponse({"error": "forbidden", "detail": "cross-origin form posts are refused", "field": None}, 403)
    principal = await run_in_threadpool(_principal, request, db)
    if principal is None or not principal.has("admin"):
        return JSONResponse(
            {
                "error": "forbidden",
                "detail": "sign in to the dashboard with a token of scope admin to promote",
                "field": "Authorization",
            },
            403,
        )
    name = principal.name

    def work() -> int:
        with db.write() as session:
            move = channel_crud.promote(
                session,
                expert_id=expert_id,
                name=channel,
                actor=name,
                reason=reason.strip() or "promoted from the dashboard",
                signature=None,
            )
            return move.event.id

    try:
        event_id = await run_in_threadpool(work)
    except CoralError as exc:
        return RedirectResponse(_url(backbone, task or None, error=exc.message), status_code=303)
    from registry.api.routes.channels import channel_hub

    await (await channel_hub(request)).refresh()
    return RedirectResponse(_url(backbone, task or None, moved=str(event_id)), status_code=303)
