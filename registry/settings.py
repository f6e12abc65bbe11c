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
CORAL_MAX_HTTP_HEADER_BYTES largest HTTP request head (h11) accepted              64KiB
CORAL_REQUIRE_READ_TOKEN    1: reads need a token with scope read                 0
CORAL_STORAGE_BUDGET_BYTES  default storage budget per backbone (stats, pages)    4GB
CORAL_CORS_ORIGINS          comma-separated allowed origins; empty: CORS off      (empty)
CORAL_GC_GRACE_SECONDS      ``coral gc`` keeps blobs/temp files younger than this 3600
CORAL_DB_POOL_SIZE          PostgreSQL pool size per worker                       10
CORAL_DB_MAX_OVERFLOW       PostgreSQL extra connections under load               20
CORAL_LOG_LEVEL             uvicorn log level                                     info
CORAL_MIGRATE_ON_START      apply pending migrations when the app starts          1
==========================  ====================================================  ==============================
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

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
    #: Empty means ``<data_dir>/blobs``. Issue 7 adds ``s3://bucket/prefix``.
    storage_url: str = ""
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    workers: int = Field(default=1, ge=1, le=256)
    max_upload_bytes: int = 4 * GB
    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES
    max_metadata_bytes: int = 64 * 1024
    max_json_bytes: int = 1024 * 1024
    max_http_header_bytes: int = 64 * 1024
    require_read_token: bool = False
    storage_budget_bytes: int = 4 * GB
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    gc_grace_seconds: float = Field(default=3600.0, ge=0)
    db_pool_size: int = Field(default=10, ge=1)
    db_max_overflow: int = Field(default=20, ge=0)
    log_level: str = "info"
    #: Apply pending migrations when the app starts (locked; safe with many workers).
    migrate_on_start: bool = True

    @field_validator(
        "max_upload_bytes",
        "max_header_bytes",
        "max_metadata_bytes",
        "max_json_bytes",
        "max_http_header_bytes",
        "storage_budget_bytes",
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
