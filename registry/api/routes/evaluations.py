"""``/experts/{id}/evaluations``: success rates posted by evaluation jobs, idempotent per ``job_id``."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import APIRouter, Path, Query, Response, status
from sqlalchemy.exc import IntegrityError

from registry import crud
from registry.api.deps import ReadDep, SessionDep, SessionReleasingRoute, WriteDep, WriteSessionDep
from registry.api.responses import JSON_BODY_ERRORS, STORAGE_FULL, CursorQuery, responses
from registry.schemas import EvaluationCreate, EvaluationList, EvaluationPublic

router = APIRouter(prefix="/experts/{expert_id}/evaluations", tags=["evaluations"], route_class=SessionReleasingRoute)
ExpertId = Annotated[int, Path(ge=1, le=2**31 - 1)]


@router.post(
    "",
    response_model=EvaluationPublic,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"model": EvaluationPublic, "description": "This job_id was already recorded: the first record."},
        **responses(401, 403, 404, 409, *JSON_BODY_ERRORS, STORAGE_FULL),
    },
)
def create_evaluation(
    expert_id: ExpertId, body: EvaluationCreate, session: WriteSessionDep, principal: WriteDep, response: Response
) -> EvaluationPublic:
    """Record an evaluation; ``success_rate`` is computed here from successes / episodes."""
    job_id = body.job_id or f"auto-{uuid.uuid4().hex}"
    try:
        evaluation, created = crud.create_evaluation(
            session, expert_id=expert_id, data=body, job_id=job_id, uploader=principal.name
        )
        session.commit()
    except IntegrityError:
        # The same job_id raced in from a retry on another connection: answer with the winner.
        session.rollback()
        evaluation, created = crud.create_evaluation(
            session, expert_id=expert_id, data=body, job_id=job_id, uploader=principal.name
        )
        session.commit()
    if not created:
        response.status_code = status.HTTP_200_OK
    return EvaluationPublic.model_validate(evaluation)


@router.get("", response_model=EvaluationList, responses=responses(401, 404, 422))
def list_evaluations(
    expert_id: ExpertId,
    session: SessionDep,
    _: ReadDep,
    limit: Annotated[int, Query(ge=1, le=crud.MAX_LIMIT)] = crud.DEFAULT_LIMIT,
    cursor: CursorQuery = None,
) -> EvaluationList:
    """Newest first."""
    rows, count, nxt = crud.list_evaluations(session, expert_id=expert_id, limit=limit, cursor=cursor)
    return EvaluationList(data=[EvaluationPublic.model_validate(r) for r in rows], count=count, next=nxt)
