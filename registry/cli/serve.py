"""``coral serve``: the registry under uvicorn, on the catalog migrated to the head revision first."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import click

from manager.cli_support import Command, examples
from registry.cli_common import load_settings, local_options, redact


def _http_protocol(parser: str) -> Any:
    """httptools with the head bounded (registry.api.uvicorn_adapter), or h11 where asked or httptools is missing."""
    if parser == "httptools":
        try:
            from registry.api.uvicorn_adapter import BoundedHttpToolsProtocol
        except ImportError:  # uvicorn without its [standard] extra
            return "h11"
        return BoundedHttpToolsProtocol
    return "h11"


@click.command(
    "serve",
    cls=Command,
    help="Run the registry (applies migrations first).",
    epilog=examples(
        "coral serve --data-dir /srv/coral",
        "coral serve --host 0.0.0.0 --port 8000 --workers 4 --database-url postgresql+psycopg://coral@db/coral",
        "CORAL_DATA_DIR=/srv/coral CORAL_PORT=9000 coral serve",
    ),
)
@local_options
@click.option("--host", help="CORAL_HOST (default 127.0.0.1)")
@click.option("--port", type=int, help="CORAL_PORT (default 8000)")
@click.option("--workers", type=int, help="uvicorn worker processes (CORAL_WORKERS, default 1)")
@click.option("--log-level", help="CORAL_LOG_LEVEL (default info)")
def serve_command(
    data_dir: Path | None,
    database_url: str | None,
    host: str | None,
    port: int | None,
    workers: int | None,
    log_level: str | None,
) -> int:
    import uvicorn

    from registry import migrate

    settings = load_settings(data_dir, database_url, host=host, port=port, workers=workers, log_level=log_level)
    # Worker processes rebuild Settings from the environment: hand them exactly ours.
    os.environ.update(settings.child_env())
    _, revision = migrate.upgrade(settings.database_url)
    print(
        f"coral: catalog {redact(settings.database_url)} at revision {revision}; blobs in {settings.storage_url}",
        flush=True,
    )
    # uvicorn's logging setup plus our "registry.*" loggers on the same handler.
    from uvicorn.config import LOGGING_CONFIG

    log_config = copy.deepcopy(LOGGING_CONFIG)
    log_config["loggers"]["registry"] = {
        "handlers": ["default"],
        "level": settings.log_level.upper(),
        "propagate": False,
    }
    uvicorn.run(
        "registry.app:create_app_from_env",
        log_config=log_config,
        factory=True,
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_level=settings.log_level,
        http=_http_protocol(settings.http_parser),
        h11_max_incomplete_event_size=settings.max_http_header_bytes,
        timeout_graceful_shutdown=10,
        server_header=False,
    )
    return 0
