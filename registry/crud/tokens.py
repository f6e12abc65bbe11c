"""API tokens: created with a scope, listed, revoked (only their hashes are stored)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from manager.errors import ConflictError, NotFoundError
from registry.auth import expand_scope, generate_token, hash_token
from registry.models import ApiToken, utcnow


def create_token(session: Session, *, name: str, scope: str) -> tuple[ApiToken, str]:
    """A new token row and its secret (returned once, never stored)."""
    if session.scalar(select(ApiToken).where(ApiToken.name == name)) is not None:
        raise ConflictError(
            f"a token named {name!r} already exists",
            field="name",
            fix="Pick another name, or revoke the old token first (`coral token revoke NAME`).",
            status_code=409,
        )
    secret = generate_token()
    row = ApiToken(name=name, scopes=" ".join(expand_scope(scope)), token_hash=hash_token(secret), revoked=False)
    session.add(row)
    session.flush()
    return row, secret


def list_tokens(session: Session) -> list[ApiToken]:
    return list(session.scalars(select(ApiToken).order_by(ApiToken.name)))


def revoke_token(session: Session, *, name: str) -> ApiToken:
    row = session.scalar(select(ApiToken).where(ApiToken.name == name))
    if row is None:
        raise NotFoundError(
            f"no token named {name!r}", field="name", fix="`coral token list` shows the names.", status_code=404
        )
    if not row.revoked:
        row.revoked = True
        row.revoked_at = utcnow()
        session.flush()
    return row
