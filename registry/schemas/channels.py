"""Release channels: the moves (``ChannelMove``, ``ChannelSet``, ``ChannelCheck``, ``ChannelRollback``),
the pointers a robot follows (``ChannelEntryPublic`` with its ``ExpertRef``, ``ChannelStatePublic``,
``ChannelList``) and their history (``ChannelEventPublic``, ``ChannelEventList``, ``ChannelMovePublic``)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, computed_field

from registry.schemas.common import API_PREFIX, BODY_CONFIG, ListPage, Sha256, WholeNumber
from registry.schemas.gates import GateReportPublic
from registry.schemas.signatures import SignatureIn, SignaturePublic

#: A channel's name (``stable``, ``canary``, ...): lowercase, as ``manager.signing.CHANNEL_RE`` checks it.
CHANNEL_NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
ChannelName = Annotated[str, StringConstraints(pattern=CHANNEL_NAME_PATTERN)]
Reason = Annotated[str, StringConstraints(min_length=1, max_length=2000)]


class ChannelMove(BaseModel):
    """Point a channel of the expert's task at the expert (``promote``: the gate must pass; ``set``: no gate)."""

    model_config = BODY_CONFIG

    expert_id: Annotated[int, Field(ge=1, le=2**31 - 1), WholeNumber]
    channel: ChannelName
    reason: Reason | None = None
    signature: SignatureIn | None = Field(None, description="The team key's approval of this expert for this channel.")


class ChannelSet(BaseModel):
    """Point a channel at the expert without its gate: an admin's decision, so the history needs the reason."""

    model_config = BODY_CONFIG

    expert_id: Annotated[int, Field(ge=1, le=2**31 - 1), WholeNumber]
    channel: ChannelName
    reason: Reason
    signature: SignatureIn | None = Field(None, description="The team key's approval of this expert for this channel.")


class ChannelCheck(BaseModel):
    """Would a promotion of this expert to this channel pass the gate? (Nothing is changed.)"""

    model_config = BODY_CONFIG

    expert_id: Annotated[int, Field(ge=1, le=2**31 - 1), WholeNumber]
    channel: ChannelName


class ChannelRollback(BaseModel):
    """Point a channel back at the expert it ran before its latest promotion that was not rolled back yet."""

    model_config = BODY_CONFIG

    backbone_hash: Sha256
    task_instruction: Annotated[str, StringConstraints(min_length=1, max_length=4000)]
    channel: ChannelName
    reason: Reason | None = None
    signature: SignatureIn | None = Field(
        None, description="A fresh approval of the expert rolled back to; without one, the one it was promoted with."
    )


class ExpertRef(BaseModel):
    """The parts of an expert a robot needs to fetch and check it; none of them ever changes."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    version: int
    task_instruction: str
    normalized_instruction: str
    backbone_hash: str
    sha256: str
    size_bytes: int
    rank: int
    alpha: float
    created_at: datetime

    @computed_field  # type: ignore[prop-decorator]
    @property
    def file_url(self) -> str:
        return f"{API_PREFIX}/experts/{self.id}/file"


class ChannelEntryPublic(BaseModel):
    """One task's pointer in a channel: the expert it runs and the approvals of that expert for this channel."""

    backbone_hash: str
    channel: str
    task_instruction: str
    normalized_instruction: str
    expert: ExpertRef | None = Field(description="Null if the expert was purged.")
    signatures: list[SignaturePublic]
    revision: int = Field(description="How many times this pointer moved.")
    updated_at: datetime
    updated_by: str | None


ChannelList = ListPage[ChannelEntryPublic]


class ChannelStatePublic(BaseModel):
    """Every task's pointer of one channel on one backbone: what a robot following the channel runs."""

    backbone_hash: str
    channel: str
    entries: list[ChannelEntryPublic]


class ChannelEventPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    backbone_hash: str
    name: str
    task_instruction: str
    normalized_instruction: str
    action: Literal["set", "promote", "rollback"]
    from_expert_id: int | None
    from_sha256: str | None
    to_expert_id: int | None
    to_sha256: str | None
    actor: str = Field(description="The name of the token that moved the channel.")
    reason: str | None
    gate: dict[str, Any] | None
    signature_key_id: str | None
    created_at: datetime


ChannelEventList = ListPage[ChannelEventPublic]


class ChannelMovePublic(BaseModel):
    event: ChannelEventPublic
    entry: ChannelEntryPublic
    gate: GateReportPublic | None
