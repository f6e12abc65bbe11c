"""``/backbones``: the frozen backbones experts are trained on, and their storage budgets."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Response, status

from registry import crud
from registry.api.deps import AdminDep, ReadDep, SessionDep, SessionReleasingRoute, WriteDep, WriteSessionDep
from registry.api.responses import JSON_BODY_ERRORS, STORAGE_FULL, CursorQuery, responses
from registry.schemas import SHA256_PATTERN, BackboneBudgetUpdate, BackboneCreate, BackboneList, BackbonePublic

router = APIRouter(prefix="/backbones", tags=["backbones"], route_class=SessionReleasingRoute)
HashPath = Annotated[str, Path(pattern=SHA256_PATTERN, description="The backbone's content hash (64 lowercase hex).")]


@router.post(
    "",
    response_model=BackbonePublic,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"model": BackbonePublic, "description": "Already registered, same record"},
        **responses(401, 403, 409, *JSON_BODY_ERRORS, STORAGE_FULL),
    },
)
def create_backbone(body: BackboneCreate, session: WriteSessionDep, _: WriteDep, response: Response) -> BackbonePublic:
    backbone, created = crud.create_backbone(session, data=body)
    session.commit()
    if not created:
        response.status_code = status.HTTP_200_OK
    return BackbonePublic.model_validate(backbone)


@router.get("", response_model=BackboneList, responses=responses(401, 422))
def list_backbones(
    session: SessionDep,
    _: ReadDep,
    limit: Annotated[int, Query(ge=1, le=crud.MAX_LIMIT)] = crud.DEFAULT_LIMIT,
    cursor: CursorQuery = None,
) -> BackboneList:
    rows, count, nxt = crud.list_backbones(session, limit=limit, cursor=cursor)
    return BackboneList(data=[BackbonePublic.model_validate(r) for r in rows], count=count, next=nxt)


@router.get("/{hash}", response_model=BackbonePublic, responses=responses(401, 404, 422))
def get_backbone(hash: HashPath, session: SessionDep, _: ReadDep) -> BackbonePublic:
    return BackbonePublic.model_validate(crud.get_backbone(session, hash=hash))


@router.put(
    "/{hash}/budget", response_model=BackbonePublic, responses=responses(401, 403, 404, *JSON_BODY_ERRORS, STORAGE_FULL)
)
def set_budget(hash: HashPath, body: BackboneBudgetUpdate, session: WriteSessionDep, _: AdminDep) -> BackbonePublic:
    """Set the storage budget of this backbone's expert library (null: back to the registry default)."""
    backbone = crud.set_backbone_budget(session, hash=hash, budget_bytes=body.budget_bytes)
    session.commit()
    return BackbonePublic.model_validate(backbone)
