"""The catalog: typed SQLAlchemy 2 ORM tables.

The schema is created only by the Alembic migrations in ``migrations/``; a test
checks that autogenerate finds no difference between these models and the
migrated database, on SQLite and PostgreSQL. Every filter ``GET /experts``
offers has an index (``ix_*`` below, or the left edge of a unique constraint).
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    event,
    false,
    func,
    literal_column,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite stores naive text; we add UTC back)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=timezone.utc)
        value = value.astimezone(timezone.utc)
        # SQLite compares datetimes as text: store one naive UTC form so ordering is right.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: dict[Any, Any] = {datetime: UTCDateTime()}


class Backbone(Base):
    """A frozen VLA backbone, keyed by its content hash (``coral backbone-hash``)."""

    __tablename__ = "backbones"

    hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    architecture: Mapped[str | None] = mapped_column(String(200))
    param_count: Mapped[int | None] = mapped_column(BigInteger)
    size_bytes: Mapped[int | None] = mapped_column(BigInteger)
    #: Storage budget of this backbone's expert library on a robot; None: the settings' default.
    budget_bytes: Mapped[int | None] = mapped_column(BigInteger)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    experts: Mapped[list[Expert]] = relationship(back_populates="backbone", passive_deletes=True)


class Expert(Base):
    """One uploaded LoRA expert file and what it says about itself."""

    __tablename__ = "experts"
    __table_args__ = (
        # One version number per (backbone, task); the left edge serves the exact-instruction lookup.
        UniqueConstraint("backbone_hash", "normalized_instruction", "version"),
        # The same bytes for the same task and backbone are one expert (upload dedupe).
        UniqueConstraint("backbone_hash", "normalized_instruction", "sha256"),
        # Exact-instruction lookups: three equality columns and the default sort, so SQLite's planner (no ANALYZE stats)
        # prefers it to the per-backbone stats index below, which matches only two (migration 0003).
        Index("ix_experts_instruction_lookup", "normalized_instruction", "backbone_hash", "yanked", "created_at"),
        Index("ix_experts_sha256", "sha256"),
        Index("ix_experts_created_at", "created_at"),
        Index("ix_experts_success_rate", "success_rate"),
        Index("ix_experts_name", "name"),
        # /stats and the dashboard: per-backbone live counts, sums and the SQL median (migration 0002).
        Index("ix_experts_backbone_hash_yanked", "backbone_hash", "yanked", "created_at", "size_bytes"),
        # A backbone's list sorted by success (the expression ``crud`` sorts by) or by name, read in index
        # order down to the page's last row instead of sorting every match (migration 0005).
        # The expression must be written as ``crud.experts._sort_spec`` writes it (-1.0 a literal, not a bound
        # parameter), or the planners do not match the two.
        Index(
            "ix_experts_backbone_success",
            "backbone_hash",
            "yanked",
            func.coalesce(literal_column("success_rate"), literal_column("-1.0")),
            "id",
        ),
        Index("ix_experts_backbone_name", "backbone_hash", "yanked", "name", "id"),
        CheckConstraint("rank > 0", name="rank_positive"),
        CheckConstraint("version > 0", name="version_positive"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(200))
    task_instruction: Mapped[str] = mapped_column(Text)
    normalized_instruction: Mapped[str] = mapped_column(String(2000))
    backbone_hash: Mapped[str] = mapped_column(ForeignKey("backbones.hash", ondelete="RESTRICT"))
    rank: Mapped[int] = mapped_column(Integer)
    alpha: Mapped[float] = mapped_column(Float)
    scaling: Mapped[str] = mapped_column(String(16))
    target_modules: Mapped[list[str]] = mapped_column(JSON)
    modules_to_save: Mapped[list[str]] = mapped_column(JSON)
    dtype: Mapped[str] = mapped_column(String(32))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    format_version: Mapped[int] = mapped_column(Integer)
    version: Mapped[int] = mapped_column(Integer)
    #: Also in ``expert_tags`` (indexed, for the filter); this copy keeps reads to one query.
    tags: Mapped[list[str]] = mapped_column(JSON)
    uploader: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    yanked: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    yanked_at: Mapped[datetime | None] = mapped_column()
    #: Success rate of the latest evaluation, kept in step by ``crud.create_evaluation``
    #: so ``min_success_rate`` and the sort by success are one indexed comparison.
    success_rate: Mapped[float | None] = mapped_column(Float)

    backbone: Mapped[Backbone] = relationship(back_populates="experts")
    tag_rows: Mapped[list[ExpertTag]] = relationship(cascade="all, delete-orphan", passive_deletes=True)
    evaluations: Mapped[list[Evaluation]] = relationship(
        back_populates="expert", cascade="all, delete-orphan", passive_deletes=True
    )


class ExpertTag(Base):
    """The tag filter's index: one row per (expert, tag).

    ``backbone_hash`` and ``yanked`` repeat the expert's, so that the ``count`` of a
    tag-filtered list (``?backbone_hash=&tag=``) is a range of one covering index
    instead of a probe per expert of the backbone (migration 0005). The expert's
    backbone never changes; its ``yanked`` flag is copied here whenever it is set
    (the attribute event below), by whatever code sets it.
    """

    __tablename__ = "expert_tags"
    __table_args__ = (Index("ix_expert_tags_tag_backbone", "tag", "backbone_hash", "yanked", "expert_id"),)

    expert_id: Mapped[int] = mapped_column(ForeignKey("experts.id", ondelete="CASCADE"), primary_key=True)
    tag: Mapped[str] = mapped_column(String(100), primary_key=True)
    backbone_hash: Mapped[str] = mapped_column(String(64))
    yanked: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


@event.listens_for(Expert.yanked, "set")
def _tags_follow_yanked(target: Expert, value: bool, _old: Any, _initiator: Any) -> None:
    for row in target.tag_rows:
        row.yanked = bool(value)


class Evaluation(Base):
    """One evaluation run of an expert (usually posted by ``coral-eval``)."""

    __tablename__ = "evaluations"
    __table_args__ = (
        CheckConstraint("episodes > 0", name="episodes_positive"),
        CheckConstraint("successes >= 0 AND successes <= episodes", name="successes_in_range"),
        Index("ix_evaluations_expert_id_id", "expert_id", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    expert_id: Mapped[int] = mapped_column(ForeignKey("experts.id", ondelete="CASCADE"))
    suite: Mapped[str] = mapped_column(String(200))
    task: Mapped[str] = mapped_column(String(2000))
    episodes: Mapped[int] = mapped_column(Integer)
    successes: Mapped[int] = mapped_column(Integer)
    success_rate: Mapped[float] = mapped_column(Float)
    seeds: Mapped[list[int]] = mapped_column(JSON)
    simulator_version: Mapped[str | None] = mapped_column(String(100))
    suite_version: Mapped[str | None] = mapped_column(String(100))
    details: Mapped[dict[str, Any]] = mapped_column(JSON)
    #: Unique: a retried post with the same job id returns the first one instead of duplicating it.
    job_id: Mapped[str] = mapped_column(String(200), unique=True)
    uploader: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    expert: Mapped[Expert] = relationship(back_populates="evaluations")


class ApiToken(Base):
    """A bearer token: only the sha256 of its secret is stored."""

    __tablename__ = "api_tokens"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    #: Space-separated granted scopes, already expanded (an admin token holds "read write admin").
    scopes: Mapped[str] = mapped_column(String(100))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    revoked_at: Mapped[datetime | None] = mapped_column()


class UploadIntent(Base):
    """An upload in flight, so that ``coral gc`` on any host keeps its blob (``registry.intents``).

    Not catalog content: ``coral backup`` does not archive these rows and ``coral restore`` leaves them alone.
    """

    __tablename__ = "upload_intents"
    __table_args__ = (
        Index("ix_upload_intents_sha256", "sha256"),
        Index("ix_upload_intents_expires_at", "expires_at"),
        {"info": {"catalog": False}},
    )

    #: A random upload id, inserted before the first byte is streamed.
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    #: Set once the bytes are hashed, before the blob is stored under its address.
    sha256: Mapped[str | None] = mapped_column(String(64))
    #: Who is uploading (for the operator reading ``coral gc``'s report of stale intents).
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    #: Past this the intent is stale (its uploader crashed): gc deletes it and stops protecting its blob.
    expires_at: Mapped[datetime] = mapped_column()


class CatalogState(Base):
    """One row: the catalog's generation, moved by the database itself on every change (migration 0006).

    Triggers on ``experts``, ``expert_tags``, ``evaluations`` and ``backbones`` add one to
    ``generation`` in the writing transaction, whatever code writes (the API, ``coral fsck --repair``,
    ``coral restore``, a hand-written ``UPDATE``). A reader that sees generation *g* sees the
    catalog as it was at *g*, so what it computed from the catalog can be kept under *g* and served
    again while the generation stands (``registry.catalog_cache``). It only ever grows: not catalog
    content, so ``coral backup`` does not archive it and ``coral restore`` (whose inserts fire the
    triggers) never sets it back.
    """

    __tablename__ = "catalog_state"
    __table_args__ = ({"info": {"catalog": False}},)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    generation: Mapped[int] = mapped_column(BigInteger, default=0, server_default="0")


# --------------------------------------------------------------------------- release channels (migration 0007)
class Channel(Base):
    """A named channel of one task on one backbone (``stable``, ``canary``, ...) and the expert it points at.

    Robots that follow a channel run exactly this expert for the task, whatever is uploaded or evaluated
    meanwhile; only a promotion, a ``set`` or a rollback moves it, and each move appends a
    :class:`ChannelEvent`. ``expert_id`` becomes NULL if the expert is purged (the history keeps its id).
    Every write moves ``channel_state.generation`` (triggers), which watching robots wait on.
    """

    __tablename__ = "channels"
    __table_args__ = (
        UniqueConstraint("backbone_hash", "name", "normalized_instruction"),
        Index("ix_channels_expert_id", "expert_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    backbone_hash: Mapped[str] = mapped_column(ForeignKey("backbones.hash", ondelete="RESTRICT"))
    name: Mapped[str] = mapped_column(String(64))
    normalized_instruction: Mapped[str] = mapped_column(String(2000))
    task_instruction: Mapped[str] = mapped_column(Text)
    expert_id: Mapped[int | None] = mapped_column(ForeignKey("experts.id", ondelete="SET NULL"))
    #: The approval this pointer carries to robots (NULL: the move was not signed).
    signature_id: Mapped[int | None] = mapped_column(ForeignKey("expert_signatures.id", ondelete="SET NULL"))
    #: How many times this channel moved.
    revision: Mapped[int] = mapped_column(Integer, default=1)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_by: Mapped[str | None] = mapped_column(String(200))


class ChannelGate(Base):
    """What a channel requires of an expert before a promotion may point it there (``registry.channels``).

    One per (backbone, channel name), for every task of that channel. A rule left NULL is not checked.
    """

    __tablename__ = "channel_gates"
    __table_args__ = (UniqueConstraint("backbone_hash", "name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    backbone_hash: Mapped[str] = mapped_column(ForeignKey("backbones.hash", ondelete="RESTRICT"))
    name: Mapped[str] = mapped_column(String(64))
    #: The evaluations the rules read: the expert's newest on this suite (NULL: its newest on any suite).
    suite: Mapped[str | None] = mapped_column(String(200))
    min_episodes: Mapped[int | None] = mapped_column(Integer)
    min_success_rate: Mapped[float | None] = mapped_column(Float)
    #: Success rate minus the base's (the evaluation's ``details``), and the interval must exclude zero.
    min_gain: Mapped[float | None] = mapped_column(Float)
    confidence: Mapped[float] = mapped_column(Float, default=0.95)
    require_signature: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_by: Mapped[str | None] = mapped_column(String(200))


class ExpertSignature(Base):
    """An approval signed by a team key (``manager.signing``): stored as sent, served with the expert."""

    __tablename__ = "expert_signatures"
    __table_args__ = (
        UniqueConstraint("signature"),
        Index("ix_expert_signatures_expert_id", "expert_id", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    expert_id: Mapped[int] = mapped_column(ForeignKey("experts.id", ondelete="CASCADE"))
    #: Copies of what the payload says, checked against the expert when it was stored.
    sha256: Mapped[str] = mapped_column(String(64))
    channel: Mapped[str] = mapped_column(String(64))
    signed_at: Mapped[datetime] = mapped_column()
    key_id: Mapped[str] = mapped_column(String(16))
    public_key: Mapped[str] = mapped_column(String(64))
    payload: Mapped[str] = mapped_column(Text)
    signature: Mapped[str] = mapped_column(String(100))
    uploader: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ChannelEvent(Base):
    """The audit log of channel moves: who, when, from which expert to which, why. Append-only.

    The database refuses UPDATE and DELETE on this table (triggers, migration 0007), and it has no
    foreign keys, so purging an expert or anything else never rewrites the history.
    """

    __tablename__ = "channel_events"
    __table_args__ = (
        Index("ix_channel_events_backbone", "backbone_hash", "id"),
        Index("ix_channel_events_channel", "backbone_hash", "name", "normalized_instruction", "id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    backbone_hash: Mapped[str] = mapped_column(String(64))
    name: Mapped[str] = mapped_column(String(64))
    normalized_instruction: Mapped[str] = mapped_column(String(2000))
    task_instruction: Mapped[str] = mapped_column(Text)
    #: ``set`` (no gate), ``promote`` (gate passed) or ``rollback``.
    action: Mapped[str] = mapped_column(String(16))
    from_expert_id: Mapped[int | None] = mapped_column(Integer)
    from_sha256: Mapped[str | None] = mapped_column(String(64))
    to_expert_id: Mapped[int | None] = mapped_column(Integer)
    to_sha256: Mapped[str | None] = mapped_column(String(64))
    #: The token name that moved it.
    actor: Mapped[str] = mapped_column(String(200))
    reason: Mapped[str | None] = mapped_column(Text)
    #: The gate's verdict at that moment, rule by rule (``registry.channels.GateReport``).
    gate: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    signature_key_id: Mapped[str | None] = mapped_column(String(16))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ChannelState(Base):
    """One row: the channels' generation, moved by triggers on every write to ``channels`` or ``channel_gates``.

    Watching robots wait for it to move (``registry.channel_watch``); like ``catalog_state`` it only grows
    and is not catalog content.
    """

    __tablename__ = "channel_state"
    __table_args__ = ({"info": {"catalog": False}},)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    generation: Mapped[int] = mapped_column(BigInteger, default=0, server_default="0")
