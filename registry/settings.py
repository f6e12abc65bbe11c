"""Every setting of the registry, read from ``CORAL_*`` environment variables in one place.

``Settings()`` reads the environment; ``coral serve`` and the other commands pass
their options as keyword arguments, which win over the environment. Sizes
accept units (``4GB``, ``512MiB``) through :func:`manager.constants.parse_size`
so the robot side and the registry read sizes the same way.

==========================  ====================================================  ==============================
variable                    meaning                                               default
==========================  ====================================================  ==============================
CORAL_DATA_DIR              holds ``coral.db`` and ``blobs/``                      ~/.local/share/coral
CORAL_DATABASE_URL          SQLAlchemy URL (``postgresql+psycopg://...``)         sqlite:///<data dir>/coral.db
CORAL_STORAGE_URL           blob store: a folder path or ``file://`` URL          <data dir>/blobs
CORAL_HOST / CORAL_PORT     where ``coral serve`` listens                         127.0.0.1 / 8000
CORAL_WORKERS               uvicorn worker processes                              1
CORAL_MAX_UPLOAD_BYTES      largest expert file accepted (413 above)              4GB
CORAL_MAX_HEADER_BYTES      largest safetensors JSON header accepted              8MiB
CORAL_MAX_METADATA_BYTES    largest multipart ``metadata`` part accepted          64KiB
CORAL_MAX_JSON_BYTES        largest JSON request body (backbones, evaluations)    1MiB
CORAL_MAX_HTTP_HEADER_BYTES largest HTTP request head accepted (431 above)       64KiB
CORAL_REQUIRE_READ_TOKEN    1: reads need a token with scope read                 0
CORAL_STORAGE_BUDGET_BYTES  default storage budget per backbone (stats, pages)    4GB
CORAL_CORS_ORIGINS          comma-separated allowed origins; empty: CORS off      (empty)
CORAL_GC_GRACE_SECONDS      ``coral gc`` keeps blobs/temp files younger than this 3600
CORAL_UPLOAD_INTENT_TTL_SECONDS  an upload's intent protects its blob this long   21600
CORAL_DB_POOL_SIZE          PostgreSQL pool size per worker                       10
CORAL_DB_MAX_OVERFLOW       PostgreSQL extra connections under load               0
CORAL_HTTP_PARSER           httptools (bounded head) or h11                       httptools
CORAL_LIST_CACHE_BYTES      GET /experts pages kept per worker and generation     64MiB
CORAL_THREADS               threads per worker for sync routes and the database   40
CORAL_DB_POOL_TIMEOUT_SECONDS  wait for a pooled connection before answering 503  30
CORAL_SQLITE_BUSY_TIMEOUT_SECONDS  wait for a SQLite lock before answering 503      60
CORAL_LOG_LEVEL             uvicorn log level                                     info
CORAL_MIGRATE_ON_START      apply pending migrations when the app starts          1
CORAL_S3_ENDPOINT_URL       S3-compatible endpoint (else ``AWS_ENDPOINT_URL``)    (AWS default)
CORAL_S3_REGION             region (else ``AWS_REGION``/``AWS_DEFAULT_REGION``)   us-east-1
CORAL_S3_ACCESS_KEY_ID      key id (else ``AWS_ACCESS_KEY_ID``, boto3's chain)    (boto3's chain)
CORAL_S3_SECRET_ACCESS_KEY  secret (else ``AWS_SECRET_ACCESS_KEY``)               (boto3's chain)
CORAL_S3_PRESIGN_ENDPOINT_URL  endpoint put into presigned URLs                  (the S3 endpoint)
CORAL_S3_PART_BYTES         multipart part size for uploads to S3 (>= 5MiB)       16MiB
CORAL_PRESIGN_DOWNLOADS     1: S3 downloads answer 307 to a presigned GET URL     0
CORAL_PRESIGN_EXPIRES_SECONDS  lifetime of a presigned download URL               900
CORAL_ACCEL_REDIRECT_PREFIX nginx internal location for local blobs; empty: off   (empty)
CORAL_ZERO_COPY_DOWNLOADS   1: local blobs go to the socket with sendfile          1
CORAL_DOWNLOAD_STALL_SECONDS  drop a download whose client takes no byte this long 60
CORAL_DASHBOARD_POLL_MS     dashboard change-token poll interval (>= 250)         5000
==========================  ====================================================  ==============================
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from manager.constants import parse_size
from manager.format import DEFAULT_MAX_HEADER_BYTES

DEFAULT_DATA_DIR = Path("~/.local/share/coral")
GB = 10**9


class Settings(BaseSettings):
    """The registry's configuration; one instance per process, passed to :func:`registry.app.create_app`."""

    model_config = SettingsConfigDict(env_prefix="CORAL_", extra="ignore", validate_default=True)

    data_dir: Path = DEFAULT_DATA_DIR
    #: Empty means the embedded default, ``sqlite:///<data_dir>/coral.db`` (filled in after validation).
    database_url: str = ""
    #: Empty means ``<data_dir>/blobs``; ``s3://bucket/prefix`` selects :mod:`registry.store.s3`.
    storage_url: str = ""
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    workers: int = Field(default=1, ge=1, le=256)
    max_upload_bytes: int = 4 * GB
    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES
    max_metadata_bytes: int = 64 * 1024
    max_json_bytes: int = 1024 * 1024
    max_http_header_bytes: int = 64 * 1024
    #: HTTP/1.1 parser of ``coral serve``: httptools (C, bounded by ``registry.api.uvicorn_adapter``) or h11
    #: (pure Python).
    http_parser: Literal["httptools", "h11"] = "httptools"
    require_read_token: bool = False
    storage_budget_bytes: int = 4 * GB
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    gc_grace_seconds: float = Field(default=3600.0, ge=0)
    #: How long an upload's intent (``registry.intents``) keeps gc on every host off its blob; past it, the
    #: intent counts as a crashed uploader's and gc removes it. Storing the blob and committing the row must fit.
    upload_intent_ttl_seconds: float = Field(default=6 * 3600.0, gt=0)
    db_pool_size: int = Field(default=10, ge=1)
    #: 0: an overflow connection is closed when it is returned, so under steady load every request past
    #: the pool opened a PostgreSQL connection (a backend process) and closed it: measured with
    #: benchmarks/lookup_scale.py, PostgreSQL's CPU went to forking. Requests wait for a pooled one instead.
    db_max_overflow: int = Field(default=0, ge=0)
    #: How long a request waits for a pooled PostgreSQL connection before it is answered 503.
    db_pool_timeout_seconds: float = Field(default=30.0, gt=0)
    #: How long a request waits for a SQLite lock another process holds before it is answered 503.
    sqlite_busy_timeout_seconds: float = Field(default=60.0, gt=0)
    log_level: str = "info"
    #: Apply pending migrations when the app starts (locked; safe with many workers).
    migrate_on_start: bool = True
    #: S3 backend: empty values fall back to boto3's own chain (``AWS_*`` variables, config files).
    s3_endpoint_url: str = ""
    s3_region: str = ""
    s3_access_key_id: str = ""
    s3_secret_access_key: str = ""
    #: Endpoint written into presigned URLs when robots reach the store by another address (compose: MinIO's
    #: public port).
    s3_presign_endpoint_url: str = ""
    #: S3 requires parts of at least 5 MiB (except the last); 16 MiB keeps a 4 GB upload under 10,000 parts.
    s3_part_bytes: int = Field(default=16 * 1024 * 1024, ge=5 * 1024 * 1024)
    #: Answer S3 downloads with a 307 to a presigned URL instead of proxying the bytes.
    presign_downloads: bool = False
    presign_expires_seconds: int = Field(default=900, ge=1, le=7 * 24 * 3600)
    #: Local blobs behind nginx: answer GETs with ``X-Accel-Redirect: <prefix>ab/cd/<sha256>`` and let
    #: nginx send the file (sendfile, Range) after the registry did auth, ETag and 304. Empty: off.
    accel_redirect_prefix: str = ""
    #: Local blobs go from the page cache to the socket with ``os.sendfile`` (registry.api.zerocopy);
    #: 0 streams them through Python in chunks instead.
    zero_copy_downloads: bool = True
    #: A download whose client accepts no byte for this long is dropped (frees its thread and file).
    download_stall_seconds: float = Field(default=60.0, gt=0)
    #: Bytes of ``GET /experts`` pages each worker process keeps for the current catalog generation
    #: (``registry.catalog_cache``); 0 turns the cache off.
    list_cache_bytes: int = 64 * 1024 * 1024
    #: Threads per worker process for sync routes and database work (anyio's pool; SQLite keeps this many
    #: connections open so none is opened per request).
    threads: int = Field(default=40, ge=1, le=1024)
    #: Milliseconds between the dashboard's change-token polls.
    dashboard_poll_ms: int = Field(default=5000, ge=250)

    @field_validator(
        "max_upload_bytes",
        "max_header_bytes",
        "max_metadata_bytes",
        "max_json_bytes",
        "max_http_header_bytes",
        "storage_budget_bytes",
        "s3_part_bytes",
        "list_cache_bytes",
        mode="before",
    )
    @classmethod
    def _size(cls, value: Any, info: Any) -> int:
        return parse_size(value if isinstance(value, int) else str(value), name=f"CORAL_{info.field_name.upper()}")

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _origins(cls, value: Any) -> list[str]:
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        return list(value or [])

    @field_validator("data_dir", mode="after")
    @classmethod
    def _expand(cls, value: Path) -> Path:
        return value.expanduser().absolute()

    @model_validator(mode="after")
    def _defaults(self) -> Settings:
        if not self.database_url:
            self.database_url = f"sqlite:///{self.data_dir / 'coral.db'}"
        if not self.storage_url:
            self.storage_url = str(self.data_dir / "blobs")
        return self

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")

    def child_env(self) -> dict[str, str]:
        """These settings as ``CORAL_*`` variables, for worker processes that rebuild them."""
        out: dict[str, str] = {}
        for name, value in self.model_dump().items():
            if isinstance(value, list):
                text = ",".join(value)
            elif isinstance(value, bool):
                text = "1" if value else "0"
            else:
                text = str(value)
            out[f"CORAL_{name.upper()}"] = text
        return out
