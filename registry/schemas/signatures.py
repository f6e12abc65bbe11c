"""Signed approvals of an expert for a channel: ``SignatureIn``, ``SignaturePublic``, ``SignatureList``."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from registry.schemas.common import BODY_CONFIG, ListPage


class SignatureIn(BaseModel):
    """An approval signed by a team key (``manager.signing``): the canonical payload and the Ed25519 signature."""

    model_config = BODY_CONFIG

    public_key: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9+/]{43}=$")] = Field(
        description="Base64 of the signer's 32 raw public key bytes."
    )
    payload: Annotated[str, StringConstraints(min_length=2, max_length=4000)] = Field(
        description="The canonical JSON the key signed: backbone_hash, channel, format, sha256, signed_at, task."
    )
    signature: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9+/]{86}==$")] = Field(
        description="Base64 of the 64-byte Ed25519 signature over the payload's bytes."
    )


class SignaturePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    expert_id: int
    sha256: str
    channel: str
    signed_at: datetime
    key_id: str
    public_key: str
    payload: str
    signature: str
    uploader: str | None
    created_at: datetime


SignatureList = ListPage[SignaturePublic]
