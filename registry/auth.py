"""Bearer tokens: generation, hashing, scopes, and checking a request's ``Authorization`` header.

* A token is ``coral_`` + 43 url-safe random characters (256 bits from :mod:`secrets`).
* Only its sha256 is stored. A presented token is hashed and looked up by that
  hash (an indexed, unique column), then compared with :func:`hmac.compare_digest`,
  so neither the lookup nor the comparison leaks the secret through timing.
* Scopes are ordered: ``admin`` implies ``write`` implies ``read``; a token's row
  stores the expanded set.
* The FastAPI dependencies that apply this live in ``registry.api.deps``.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from manager.errors import AuthenticationError, PermissionDeniedError
from registry.models import ApiToken

TOKEN_PREFIX = "coral_"
SCOPES = ("read", "write", "admin")


def expand_scope(scope: str) -> tuple[str, ...]:
    """``"write"`` -> ``("read", "write")``."""
    if scope not in SCOPES:
        raise ValueError(f"unknown scope {scope!r}; use one of {SCOPES}")
    return SCOPES[: SCOPES.index(scope) + 1]


def generate_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class Principal:
    """Who is calling: a token's name and its (expanded) scopes."""

    name: str
    scopes: frozenset[str]

    def has(self, scope: str) -> bool:
        return scope in self.scopes


def parse_bearer(header: str) -> str:
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise AuthenticationError(
            "the Authorization header must be 'Bearer <token>'", field="Authorization", status_code=401
        )
    token = value.strip()
    if not token.startswith(TOKEN_PREFIX) or len(token) > 200:
        raise AuthenticationError(
            f"that is not a CORAL token (they start with {TOKEN_PREFIX!r})", field="Authorization", status_code=401
        )
    return token


def authenticate(session: Session, header: str | None) -> Principal | None:
    """The caller named by an ``Authorization`` header; None without one; 401 for a bad one."""
    if header is None or header == "":
        return None
    token = parse_bearer(header)
    digest = hash_token(token)
    row = session.scalar(select(ApiToken).where(ApiToken.token_hash == digest))
    if row is None or not hmac.compare_digest(row.token_hash, digest):
        raise AuthenticationError("the token is not valid", field="Authorization", status_code=401)
    if row.revoked:
        raise AuthenticationError(
            f"the token {row.name!r} has been revoked",
            field="Authorization",
            status_code=401,
            fix="Ask an admin for a new token (`coral token create`).",
        )
    return Principal(name=row.name, scopes=frozenset(row.scopes.split()))


def require_scope(principal: Principal | None, scope: str) -> Principal:
    if principal is None:
        raise AuthenticationError(
            f"this needs a token with scope {scope!r}: send 'Authorization: Bearer <token>'",
            field="Authorization",
            status_code=401,
        )
    if not principal.has(scope):
        raise PermissionDeniedError(
            f"the token {principal.name!r} has scopes {sorted(principal.scopes)}; this needs {scope!r}",
            field="Authorization",
            status_code=403,
            fix=f"Use a token with scope {scope!r}: `coral token create --name N --scope {scope}`.",
        )
    return principal
