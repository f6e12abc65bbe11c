"""Page routes: ``/`` overview, ``/experts`` table, ``/experts/{id}``, plus the small
endpoints the enhancing script calls (``/dashboard/changes``, ``/dashboard/what-if``)
and the package's own static files (``/dashboard/static/...``).

Pages are plain server-rendered HTML with a strict Content-Security-Policy
(``'self'`` only), so the browser itself refuses any request that would leave
the registry. When ``CORAL_REQUIRE_READ_TOKEN=1`` the pages ask for a read token
once and keep it in an HttpOnly, SameSite=Strict cookie.
"""

from __future__ import annotations

import time
from datetime import datetime, timezone
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from sqlalchemy.orm import Session

from manager.errors import CoralError, NotFoundError
from registry.api.deps import DatabaseDep, SessionDep, SessionReleasingRoute, SettingsDep, StoreDep
from registry.auth import authenticate
from registry.dashboard import expert_detail, experts_table, freshness, overview
from registry.dashboard.assets import assets
from registry.dashboard.render import render
from registry.dashboard.views import PAGE_SIZES, TableState, parse_budget
from registry.db import Database
from registry.settings import Settings

router = APIRouter(include_in_schema=False, route_class=SessionReleasingRoute)

#: Milliseconds between the page's change-token polls (``CORAL_DASHBOARD_POLL_MS``).
DEFAULT_POLL_MS = 5000
TOKEN_COOKIE = "coral_dashboard_token"
SORT_LABELS = {
    "instruction": "instruction",
    "backbone": "backbone",
    "rank": "rank",
    "size": "size",
    "version": "version",
    "success": "latest success rate",
    "base": "base success rate",
    "gain": "gain over the base",
    "created": "upload time",
}
SECURITY_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
        "form-action 'self'; base-uri 'none'; frame-ancestors 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-store",
}


def poll_ms(request: Request) -> int:
    """``Settings.dashboard_poll_ms`` (``CORAL_DASHBOARD_POLL_MS``, validated when the app starts)."""
    settings: Settings | None = getattr(request.app.state, "settings", None)
    return settings.dashboard_poll_ms if settings is not None else DEFAULT_POLL_MS


def _page(template: str, *, status: int = 200, **context: Any) -> HTMLResponse:
    return HTMLResponse(render(template, **context), status_code=status, headers=SECURITY_HEADERS)


def _common(request: Request, session: Session, page: str, started: float, token: str | None = None) -> dict[str, Any]:
    return {
        "page": page,
        "change_token": token or freshness.change_token(session),
        "changes_url": "/dashboard/changes",
        "poll_ms": poll_ms(request),
        "base_url": str(request.base_url),
        "rendered_at": datetime.now(timezone.utc).strftime("%H:%M:%S"),
        "query_ms": f"{(time.perf_counter() - started) * 1000:.0f}",
    }


def _login_needed(request: Request, db: Database, settings: Settings) -> HTMLResponse | None:
    """None when the caller may read; else the page asking for a token."""
    if not settings.require_read_token:
        return None
    header = request.headers.get("authorization")
    cookie = request.cookies.get(TOKEN_COOKIE)
    if not header and cookie:
        header = f"Bearer {cookie}"
    error = ""
    if header:
        try:
            with db.read() as session:
                principal = authenticate(session, header)
            if principal is not None and principal.has("read"):
                return None
            error = "That token lacks the read scope."
        except CoralError as exc:
            error = exc.message
    return _login_page(request, error)


def _login_page(request: Request, error: str, status: int = 401) -> HTMLResponse:
    html = render(
        "login.html",
        page="login",
        change_token="",
        changes_url="",
        poll_ms=poll_ms(request),
        base_url=str(request.base_url),
        rendered_at=datetime.now(timezone.utc).strftime("%H:%M:%S"),
        query_ms="0",
        error=error,
        next_url=request.url.path if request.url.path.startswith("/") else "/",
    )
    return HTMLResponse(html, status_code=status, headers=SECURITY_HEADERS)


@router.post("/dashboard/login")
def login(
    request: Request,
    db: DatabaseDep,
    settings: SettingsDep,
    token: Annotated[str, Form()],
    next_url: Annotated[str, Form(alias="next")] = "/",
) -> Response:
    """Check a read token once and keep it in a cookie the script cannot read."""
    try:
        with db.read() as session:
            principal = authenticate(session, f"Bearer {token.strip()}")
    except CoralError as exc:
        return _login_page(request, exc.message)
    if principal is None or not principal.has("read"):
        return _login_page(request, "That token lacks the read scope.", status=403)
    target = next_url if next_url.startswith("/") and not next_url.startswith("//") else "/"
    resp = RedirectResponse(target, status_code=303)
    resp.set_cookie(TOKEN_COOKIE, token.strip(), httponly=True, samesite="strict", secure=request.url.scheme == "https")
    return resp


# =========================================================================== pages
@router.get("/", response_class=HTMLResponse)
def overview_page(
    request: Request,
    session: SessionDep,
    db: DatabaseDep,
    settings: SettingsDep,
    whatif_backbone: str = "",
    whatif: str = "",
) -> Response:
    """Library size against the budget, per backbone, and the what-if control (a GET form without JS)."""
    if (denied := _login_needed(request, db, settings)) is not None:
        return denied
    started = time.perf_counter()
    # One token for the whole page: the data below is the catalog as of (or after) it.
    token = freshness.change_token(session)
    ov = overview.overview(
        session,
        default_budget_bytes=settings.storage_budget_bytes,
        whatif=(whatif_backbone, whatif) if whatif_backbone and whatif else None,
        token=token,
    )
    return _page("overview.html", ov=ov, **_common(request, session, "overview", started, token))


@router.get("/experts", response_class=HTMLResponse)
def experts_page(request: Request, session: SessionDep, db: DatabaseDep, settings: SettingsDep) -> Response:
    """The experts table: sort, filters and page all in the query string, so links and the back button work."""
    if (denied := _login_needed(request, db, settings)) is not None:
        return denied
    started = time.perf_counter()
    state = TableState.from_query(dict(request.query_params))
    table = experts_table.experts_page(session, state=state)
    if table.total and state.page > table.pages:
        # Past the end (the catalog shrank, or a hand-edited URL): show the last page instead.
        state = TableState.from_query({**dict(request.query_params), "page": str(table.pages)})
        table = experts_table.experts_page(session, state=state)
    return _page(
        "experts.html",
        table=table,
        backbones=experts_table.backbone_choices(session),
        page_sizes=PAGE_SIZES,
        sort_labels=SORT_LABELS,
        **_common(request, session, "experts", started),
    )


@router.get("/experts/{expert_id}", response_class=HTMLResponse)
def expert_page(
    expert_id: str, request: Request, session: SessionDep, db: DatabaseDep, settings: SettingsDep
) -> Response:
    """Metadata, sha256, download link, the exact ``coral-pull`` commands, evaluation history."""
    if (denied := _login_needed(request, db, settings)) is not None:
        return denied
    started = time.perf_counter()
    try:
        detail = expert_detail.expert_detail(session, expert_id=int(expert_id))
    except (ValueError, NotFoundError):
        return _page(
            "error.html",
            status=404,
            title="No such expert",
            message=f"There is no expert with id {expert_id!r}. It may have been purged.",
            **_common(request, session, "expert", started),
        )
    x = detail.expert
    registry = str(request.base_url).rstrip("/")
    return _page(
        "expert.html",
        x=x,
        backbone_name=detail.backbone_name,
        evals=detail.evaluations,
        latest=detail.latest,
        base=detail.base_success_rate,
        chart=expert_detail.evaluation_history_chart(detail),
        siblings=detail.siblings,
        pull_exact=f"coral-pull expert {x.sha256} --backbone {x.backbone_hash} --registry {registry}",
        pull_route=f"coral-pull expert {_shell_quote(x.task_instruction)} --backbone {x.backbone_hash} "
        f"--registry {registry}",
        curl=f"curl -fLo {x.name}.safetensors {registry}/api/v1/experts/{x.id}/file",
        **_common(request, session, "expert", started),
    )


@router.get("/experts/{expert_id}/download")
def download(
    expert_id: int, request: Request, session: SessionDep, db: DatabaseDep, store: StoreDep, settings: SettingsDep
) -> Response:
    """The file for the page's Download button: the API's download, authorised by the dashboard's cookie.

    A link cannot send an ``Authorization`` header, so with ``CORAL_REQUIRE_READ_TOKEN=1`` the
    API's own URL answered the signed-in user 401. The cookie is SameSite=strict and HttpOnly.
    """
    if (denied := _login_needed(request, db, settings)) is not None:
        return denied
    from registry.api.routes.experts import download_expert

    return download_expert(expert_id, request, session, store, settings, None)


def _shell_quote(text: str) -> str:
    """Single-quote for POSIX shells (instructions are free text)."""
    return "'" + text.replace("'", "'\"'\"'") + "'"


# =========================================================================== enhancement endpoints
@router.get("/dashboard/changes")
def changes(request: Request, session: SessionDep, db: DatabaseDep, settings: SettingsDep) -> Response:
    """``{"token": ...}``: moves when experts, evaluations or budgets change. Polled by the pages."""
    if _login_needed(request, db, settings) is not None:
        return JSONResponse({"error": "unauthorized", "detail": "log in to the dashboard first", "field": None}, 401)
    return JSONResponse({"token": freshness.change_token(session)}, headers={"Cache-Control": "no-store"})


@router.get("/dashboard/what-if")
def what_if(
    request: Request,
    session: SessionDep,
    db: DatabaseDep,
    settings: SettingsDep,
    backbone: str = "",
    budget: str = "",
    format: str = "",
) -> Response:
    """The what-if answer as an HTML fragment (for the page) or JSON (``?format=json``, for scripts)."""
    if _login_needed(request, db, settings) is not None:
        return JSONResponse({"error": "unauthorized", "detail": "log in to the dashboard first", "field": None}, 401)
    want_json = format == "json" or "application/json" in request.headers.get("accept", "")
    try:
        budget_bytes = parse_budget(budget)
        w = overview.what_if(session, backbone_hash=backbone.strip().lower(), budget_bytes=budget_bytes)
    except CoralError as exc:
        if want_json:
            return JSONResponse(exc.to_dict(), status_code=exc.http_status if exc.http_status < 500 else 422)
        return HTMLResponse(
            render("_whatif_error.html", message=exc.message), status_code=200, headers=SECURITY_HEADERS
        )
    if want_json:
        return JSONResponse(w.to_json(), headers={"Cache-Control": "no-store"})
    return HTMLResponse(render("_whatif.html", w=w), headers=SECURITY_HEADERS)


@router.get("/dashboard/static/{name:path}")
def static_file(name: str, request: Request) -> Response:
    """A file of ``static/`` by exact name; the URL's content hash lets browsers cache it for a year."""
    asset = assets().get(name)
    if asset is None:
        return Response("not found", status_code=404, media_type="text/plain")
    etag = f'"{asset.digest[:32]}"'
    headers = {
        "ETag": etag,
        "Cache-Control": "public, max-age=31536000, immutable",
        "X-Content-Type-Options": "nosniff",
    }
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(asset.body, media_type=asset.media_type, headers=headers)
