"""What the ``coral`` commands share: their common options, and Settings and the catalog opened from them.

The modules of ``registry.cli``, ``registry.fsck`` and ``registry.backup`` all import this module and
none of them imports another's CLI, so there is no import cycle. It lies beside the ``registry.cli``
package, not in it: importing a module of that package runs its ``__init__``, which imports
``registry.fsck`` and ``registry.backup``. SQLAlchemy and pydantic-settings are imported inside the
functions: ``coral --help`` stays light.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

F = TypeVar("F", bound=Callable[..., Any])

if TYPE_CHECKING:
    from registry.db import Database
    from registry.settings import Settings


def load_settings(data_dir: Path | str | None = None, database_url: str | None = None, **extra: Any) -> Settings:
    """``Settings`` from the environment, with the options given (None: not given) winning over it."""
    from registry.settings import Settings

    overrides: dict[str, Any] = {k: v for k, v in extra.items() if v is not None}
    if data_dir:
        overrides["data_dir"] = data_dir
    if database_url:
        overrides["database_url"] = database_url
    return Settings(**overrides)


def open_db(data_dir: Path | str | None = None, database_url: str | None = None) -> tuple[Settings, Database]:
    """The settings and the catalog, migrated to the head revision first (commands run on a fresh data dir too)."""
    from registry import migrate
    from registry.db import Database

    settings = load_settings(data_dir, database_url)
    migrate.upgrade(settings.database_url)
    return settings, Database(settings)


def redact(url: str) -> str:
    """A database URL safe to print: the password hidden."""
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


# =========================================================================== click options
def local_options(f: F) -> F:
    """``--data-dir`` and ``--database-url``: the commands that open the catalog on the server's machine."""
    f = click.option(
        "--database-url", metavar="URL", help="SQLAlchemy URL, overrides the data dir's SQLite (CORAL_DATABASE_URL)"
    )(f)
    return click.option(
        "--data-dir",
        type=click.Path(path_type=Path),
        metavar="DIR",
        help="holds coral.db and blobs/ (CORAL_DATA_DIR; default ~/.local/share/coral)",
    )(f)


def remote_options(f: F) -> F:
    """``--registry`` and ``--token``: the commands that are clients of the API (they have no local state)."""
    # --data-dir is accepted and ignored, so one test helper can run every command against a registry's data.
    f = click.option("--data-dir", hidden=True, expose_value=False)(f)
    f = click.option("--token", help="bearer token (CORAL_TOKEN)")(f)
    return click.option(
        "--registry", metavar="URL", help="registry base URL (CORAL_REGISTRY_URL; default http://127.0.0.1:8000)"
    )(f)
