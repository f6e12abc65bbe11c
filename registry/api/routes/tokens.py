"""``/tokens`` (admin): create, list and revoke API tokens over HTTP.

The first admin token comes from the CLI on the server's machine
(``coral token create --name admin --scope admin``); after that an admin can
manage tokens remotely here.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, status

from registry import crud
from registry.api.deps import AdminDep, SessionDep, SessionReleasingRoute, WriteSessionDep
from registry.api.responses import JSON_BODY_ERRORS, STORAGE_FULL, responses
from registry.schemas import NAME_RE, TokenCreate, TokenCreated, TokenList, TokenPublic

router = APIRouter(prefix="/tokens", tags=["tokens"], route_class=SessionReleasingRoute)
TokenName = Annotated[str, Path(pattern=NAME_RE.pattern)]


@router.post(
    "",
    response_model=TokenCreated,
    status_code=status.HTTP_201_CREATED,
    responses=responses(401, 403, 409, *JSON_BODY_ERRORS, STORAGE_FULL),
)
def create_token(body: TokenCreate, session: WriteSessionDep, _: AdminDep) -> TokenCreated:
    """The secret is in this response only; the registry keeps its sha256."""
    row, secret = crud.create_token(session, name=body.name, scope=body.scope)
    session.commit()
    return TokenCreated(**TokenPublic.model_validate(row).model_dump(), token=secret)


@router.get("", response_model=TokenList, responses=responses(401, 403))
def list_tokens(session: SessionDep, _: AdminDep) -> TokenList:
    rows = crud.list_tokens(session)
    return TokenList(data=[TokenPublic.model_validate(r) for r in rows], count=len(rows), next=None)


@router.delete("/{name}", response_model=TokenPublic, responses=responses(401, 403, 404, 422, STORAGE_FULL))
def revoke_token(name: TokenName, session: WriteSessionDep, _: AdminDep) -> TokenPublic:
    row = crud.revoke_token(session, name=name)
    session.commit()
    return TokenPublic.model_validate(row)
