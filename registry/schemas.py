"""API schemas per entity: ``Create`` (input), ``Update``, ``Public`` (output), ``List`` ``{data, count, next}``.

Field names are part of the interface robots and other services rely on
(issue 2, "The interface"): change them only together with ``manager.client``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from datetime import datetime
from typing import Annotated, Any, Generic, Literal, TypeVar

import pydantic_core
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    computed_field,
    field_validator,
    model_validator,
)

API_PREFIX = "/api/v1"
#: A sha256 as stored and as it appears in paths: 64 lowercase hex digits.
SHA256_PATTERN = r"^[0-9a-f]{64}$"
#: A sha256 as the API accepts it in bodies and filters: either case (stored lowercase).
SHA256_INPUT_PATTERN = r"^[0-9a-fA-F]{64}$"

# The constraint sits on the type itself (not behind a before-validator, whose input pydantic cannot
# describe), so the published JSON schema carries the very pattern that is checked.
Sha256 = Annotated[str, StringConstraints(pattern=SHA256_INPUT_PATTERN), AfterValidator(str.lower)]
Scope = Literal["read", "write", "admin"]
#: Names end up in file names (downloads, robot caches): no path separators, no leading dot.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+=@-]{0,199}$")
TAG_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:+/=@-]{0,99}$")
MAX_TAGS = 32
MAX_DETAILS_CHARS = 64 * 1024
#: A backbone's display name: no whitespace at either end, so what is stored is what was sent.
BACKBONE_NAME_PATTERN = r"^\S(?:[\s\S]*\S)?$"
#: JSON request bodies: unknown fields refused, and strict types, so a body is accepted exactly when
#: its published JSON schema says so (lax mode took `false` or `"5"` for an integer).
BODY_CONFIG = ConfigDict(extra="forbid", strict=True)


def _whole_number(value: Any) -> Any:
    return int(value) if isinstance(value, float) and value.is_integer() else value


#: An integer as JSON Schema means it: 3 and 3.0 are both integers, which strict mode alone would
#: not take. Constraints go before it in ``Annotated`` so that they stay in the published schema.
WholeNumber = BeforeValidator(_whole_number)
#: The largest integer every JSON client reads exactly (JavaScript's Number.MAX_SAFE_INTEGER, and a
#: float's 53-bit mantissa), well within the BIGINT columns that store it: 8 PiB as a byte count.
JSON_SAFE_INT_MAX = 2**53 - 1
#: Sizes and counts: the bound is in the schema, so no client sends what the database cannot store.
Count = Annotated[int, Field(ge=0, le=JSON_SAFE_INT_MAX), WholeNumber]
T = TypeVar("T")


class ListPage(BaseModel, Generic[T]):
    """A page of a list: ``next`` is the cursor of the following page (``?cursor=``), null on the last."""

    data: list[T]
    count: int = Field(description="Number of items matching the filters, over all pages.")
    next: str | None = None


class ErrorPublic(BaseModel):
    """Every 4xx/5xx body."""

    error: str = Field(description="Stable machine-readable code, e.g. 'unpaired_lora'.")
    detail: str = Field(description="What is wrong and how to fix it.")
    field: str | None = Field(None, description="The input at fault, where there is one.")


# --------------------------------------------------------------------------- backbones
class BackboneCreate(BaseModel):
    model_config = BODY_CONFIG

    hash: Sha256 = Field(description="manager.backbone_hash of the frozen backbone (64 hex).")
    name: Annotated[str, StringConstraints(min_length=1, max_length=200, pattern=BACKBONE_NAME_PATTERN)]
    architecture: Annotated[str, StringConstraints(max_length=200)] | None = None
    param_count: Count | None = None
    size_bytes: Count | None = Field(None, description="Size of a full checkpoint of the backbone.")
    budget_bytes: Count | None = Field(None, description="Storage budget of its expert library; null: the default.")


class BackboneBudgetUpdate(BaseModel):
    model_config = BODY_CONFIG

    budget_bytes: Count | None = Field(..., description="Bytes; null resets to the registry's default budget.")


class BackbonePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    hash: str
    name: str
    architecture: str | None
    param_count: int | None
    size_bytes: int | None
    budget_bytes: int | None
    created_at: datetime


BackboneList = ListPage[BackbonePublic]


# --------------------------------------------------------------------------- experts
class ExpertUploadMetadata(BaseModel):
    """The multipart ``metadata`` part. Values the file header also gives must agree with it."""

    model_config = ConfigDict(extra="forbid")

    task_instruction: str | None = None
    backbone_hash: str | None = None
    alpha: float | None = None
    rank: int | None = None
    scaling: str | None = None
    target_modules: list[str] | None = None
    modules_to_save: list[str] | None = None
    dtype: str | None = None
    name: str | None = None
    tags: list[str] | None = None
    format_version: int | None = None


class ExpertPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    task_instruction: str
    normalized_instruction: str
    backbone_hash: str
    rank: int
    alpha: float
    scaling: str
    target_modules: list[str]
    modules_to_save: list[str]
    dtype: str
    size_bytes: int
    sha256: str
    format_version: int
    version: int
    tags: list[str]
    uploader: str | None
    created_at: datetime
    yanked: bool
    yanked_at: datetime | None
    success_rate: float | None = Field(description="Success rate of the latest evaluation; null if never evaluated.")

    @computed_field  # type: ignore[prop-decorator]
    @property
    def file_url(self) -> str:
        return f"{API_PREFIX}/experts/{self.id}/file"


ExpertList = ListPage[ExpertPublic]
#: ExpertPublic's fields that are columns of ``experts`` (all but the computed ``file_url``), in order.
_EXPERT_COLUMN_FIELDS = tuple(ExpertPublic.model_fields)


def expert_page_json(rows: Sequence[Any], count: int, next_cursor: str | None) -> bytes:
    """The JSON of ``ExpertList`` for Core rows of every ``experts`` column (``crud.list_expert_rows``), whose
    order is ExpertPublic's field order.

    The same bytes as ``ExpertList(...).model_dump_json()`` (``tests/registry/test_catalog_cache.py``
    compares them), without validating each row again: the rows come from our own typed columns, and
    validating a page of 500 cost more than reading it.
    """
    data = []
    for row in rows:
        item = dict(zip(_EXPERT_COLUMN_FIELDS, row, strict=True))
        item["file_url"] = f"{API_PREFIX}/experts/{item['id']}/file"
        data.append(item)
    return pydantic_core.to_json({"data": data, "count": count, "next": next_cursor})
ExpertSort = Literal[
    "created_at", "-created_at", "name", "-name", "instruction", "-instruction", "size_bytes", "-size_bytes",
    "version", "-version", "success_rate", "-success_rate", "id", "-id",
]


# --------------------------------------------------------------------------- evaluations
class EvaluationCreate(BaseModel):
    """One evaluation run of an expert.

    Rules a JSON schema cannot state, checked by the server (422): `successes` is at most
    `episodes`; `success_rate`, if given, equals `successes / episodes`; `details` stays
    within the size its description gives, once serialized.
    """

    model_config = BODY_CONFIG

    suite: Annotated[str, StringConstraints(min_length=1, max_length=200)]
    task: Annotated[str, StringConstraints(min_length=1, max_length=2000)]
    episodes: Annotated[int, Field(ge=1, le=10**9), WholeNumber]
    successes: Annotated[int, Field(ge=0, le=10**9), WholeNumber] = Field(description="At most `episodes`.")
    success_rate: float | None = Field(
        None, ge=0, le=1, description="Optional, computed by the server; if given it must equal successes / episodes."
    )
    seeds: list[Annotated[int, WholeNumber]] = Field(default_factory=list, max_length=100_000)
    simulator_version: Annotated[str, StringConstraints(max_length=100)] | None = None
    suite_version: Annotated[str, StringConstraints(max_length=100)] | None = None
    details: dict[str, Any] = Field(
        default_factory=dict, description=f"Free-form; at most {MAX_DETAILS_CHARS} characters once serialized to JSON."
    )
    job_id: Annotated[str, StringConstraints(min_length=1, max_length=200, pattern=r"^[\x21-\x7e]+$")] | None = Field(
        None, description="Unique per evaluation run: a retried post with the same job_id returns the first (200)."
    )

    @model_validator(mode="after")
    def _consistent(self) -> EvaluationCreate:
        if self.successes > self.episodes:
            raise ValueError(f"successes ({self.successes}) cannot exceed episodes ({self.episodes})")
        if self.success_rate is not None and not math.isclose(
            self.success_rate, self.successes / self.episodes, abs_tol=1e-9
        ):
            raise ValueError(
                f"success_rate {self.success_rate} disagrees with successes/episodes = {self.successes / self.episodes}; leave it out"
            )
        return self

    @field_validator("details")
    @classmethod
    def _small(cls, value: dict[str, Any]) -> dict[str, Any]:
        import json

        if len(json.dumps(value, default=str)) > MAX_DETAILS_CHARS:
            raise ValueError(f"details must serialize to at most {MAX_DETAILS_CHARS} characters")
        return value


class EvaluationPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    expert_id: int
    suite: str
    task: str
    episodes: int
    successes: int
    success_rate: float
    seeds: list[int]
    simulator_version: str | None
    suite_version: str | None
    details: dict[str, Any]
    job_id: str
    uploader: str | None
    created_at: datetime


EvaluationList = ListPage[EvaluationPublic]


# --------------------------------------------------------------------------- tokens
class TokenCreate(BaseModel):
    model_config = BODY_CONFIG

    name: Annotated[str, StringConstraints(pattern=NAME_RE.pattern)]
    scope: Scope = "read"


class TokenPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    name: str
    scopes: list[str]
    created_at: datetime
    revoked: bool
    revoked_at: datetime | None

    @field_validator("scopes", mode="before")
    @classmethod
    def _split(cls, value: Any) -> Any:
        return value.split() if isinstance(value, str) else value


class TokenCreated(TokenPublic):
    token: str = Field(description="The secret, shown once; only its sha256 is stored.")


TokenList = ListPage[TokenPublic]


# --------------------------------------------------------------------------- stats / health
class BackboneStats(BaseModel):
    hash: str
    name: str
    expert_count: int
    task_count: int = Field(description="Distinct normalized instructions with a live expert.")
    total_bytes: int
    median_expert_bytes: int | None
    budget_bytes: int
    budget_source: Literal["backbone", "default"]
    used_fraction: float
    experts_that_fit: int | None = Field(description="How many more experts of the median size fit the budget.")
    backbone_size_bytes: int | None
    full_checkpoint_bytes: int | None = Field(description="backbone size x tasks: the same library as full checkpoints.")


class StatsPublic(BaseModel):
    expert_count: int
    yanked_count: int
    evaluation_count: int
    total_bytes: int = Field(description="Sum of the sizes of live (not yanked) experts.")
    stored_bytes: int = Field(description="Bytes in the blob store: distinct files, yanked ones included.")
    budget_bytes: int = Field(description="The registry's default storage budget per backbone.")
    bytes_per_backbone: dict[str, int]
    backbones: list[BackboneStats]


class HealthPublic(BaseModel):
    status: Literal["ok"]
    version: str
    database: str
    storage: str


# --------------------------------------------------------------------------- release channels
#: A channel's name (``stable``, ``canary``, ...): lowercase, as ``manager.signing.CHANNEL_RE`` checks it.
CHANNEL_NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
ChannelName = Annotated[str, StringConstraints(pattern=CHANNEL_NAME_PATTERN)]
Reason = Annotated[str, StringConstraints(min_length=1, max_length=2000)]


class SignatureIn(BaseModel):
    """An approval signed by a team key (``manager.signing``): the canonical payload and the Ed25519 signature."""

    model_config = BODY_CONFIG

    public_key: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9+/]{43}=$")] = Field(
        description="Base64 of the signer's 32 raw public key bytes.")
    payload: Annotated[str, StringConstraints(min_length=2, max_length=4000)] = Field(
        description="The canonical JSON the key signed: backbone_hash, channel, format, sha256, signed_at, task.")
    signature: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9+/]{86}==$")] = Field(
        description="Base64 of the 64-byte Ed25519 signature over the payload's bytes.")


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
        None, description="A fresh approval of the expert rolled back to; without one, the one it was promoted with.")


class GatePolicyIn(BaseModel):
    """What a promotion to this channel requires (a rule left null is not checked)."""

    model_config = BODY_CONFIG

    suite: Annotated[str, StringConstraints(min_length=1, max_length=200)] | None = Field(
        None, description="The rules read the expert's newest evaluation on this suite (null: on any suite).")
    min_episodes: Annotated[int, Field(ge=1, le=10**9), WholeNumber] | None = None
    min_success_rate: Annotated[float, Field(ge=0, le=1)] | None = None
    min_gain: Annotated[float, Field(ge=-1, le=1)] | None = Field(
        None, description="Success rate minus the base's (the evaluation's details), and the interval of the "
                          "difference at `confidence` must lie above zero.")
    confidence: Annotated[float, Field(ge=0.5, le=0.999)] = 0.95
    require_signature: bool = Field(False, description="A promotion must carry a valid signed approval.")


class GatePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    backbone_hash: str
    name: str
    suite: str | None
    min_episodes: int | None
    min_success_rate: float | None
    min_gain: float | None
    confidence: float
    require_signature: bool
    updated_at: datetime
    updated_by: str | None


class GateRulePublic(BaseModel):
    rule: str
    passed: bool
    detail: str = Field(description="The rule and the numbers it was checked with.")


class GateReportPublic(BaseModel):
    passed: bool
    backbone_hash: str
    channel: str
    expert_id: int
    evaluation_id: int | None = Field(description="The evaluation the rules read; null if none was needed or found.")
    rules: list[GateRulePublic]
    summary: str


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
