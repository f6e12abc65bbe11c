"""``coral-pull``'s exit statuses, the one each error maps to, and its stderr line."""

from __future__ import annotations

import sys

from manager.errors import (
    AuthenticationError,
    CacheError,
    ConfigError,
    CoralError,
    NotFoundError,
    OfflineError,
    PermissionDeniedError,
    RegistryError,
    RegistryUnavailableError,
    RoutingError,
)

EXIT_OK, EXIT_NO_MATCH, EXIT_USAGE, EXIT_OFFLINE, EXIT_REFUSED, EXIT_CACHE = 0, 1, 2, 3, 4, 5


def exit_code(exc: CoralError) -> int:
    if isinstance(exc, (OfflineError, RegistryUnavailableError)):
        return EXIT_OFFLINE
    if isinstance(exc, CacheError):
        return EXIT_CACHE
    if isinstance(exc, RoutingError):
        return EXIT_NO_MATCH
    if isinstance(exc, (AuthenticationError, PermissionDeniedError, NotFoundError, RegistryError)):
        return EXIT_REFUSED
    if isinstance(exc, ConfigError):
        return EXIT_USAGE
    return EXIT_CACHE


def err(msg: str) -> None:
    print(f"coral-pull: {msg}", file=sys.stderr)


__all__ = ["EXIT_CACHE", "EXIT_NO_MATCH", "EXIT_OFFLINE", "EXIT_OK", "EXIT_REFUSED", "EXIT_USAGE", "err", "exit_code"]
