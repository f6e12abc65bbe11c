"""The options every ``coral-pull`` command takes, and the cache and registry client they open."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from manager import constants
from manager.constants import parse_size
from manager.errors import ConfigError


@dataclass(frozen=True)
class Common:
    """The options every command takes (they override the ``CORAL_*`` settings)."""

    registry: str | None
    token: str | None
    cache_dir: Path | None
    cache_budget: str | None
    offline: bool
    quiet: bool


_COMMON_OPTIONS = (
    click.option("--registry", metavar="URL", help="registry base URL (CORAL_REGISTRY_URL)"),
    click.option("--token", help="bearer token (CORAL_TOKEN)"),
    click.option("--cache-dir", type=click.Path(path_type=Path), metavar="DIR", help="cache folder (CORAL_CACHE_DIR)"),
    click.option("--cache-budget", metavar="SIZE", help="cache byte budget, e.g. 4GB (CORAL_CACHE_BUDGET)"),
    click.option("--offline", is_flag=True, help="never touch the network (CORAL_OFFLINE=1)"),
    click.option("-q", "--quiet", is_flag=True, help="no progress bar"),
)


def common_options(f: Callable[..., int]) -> Callable[..., int]:
    """Add the common options; the command receives them as one ``common: Common`` argument."""

    @functools.wraps(f)
    def command(
        *,
        registry: str | None,
        token: str | None,
        cache_dir: Path | None,
        cache_budget: str | None,
        offline: bool,
        quiet: bool,
        **kwargs: Any,
    ) -> int:
        return f(common=Common(registry, token, cache_dir, cache_budget, offline, quiet), **kwargs)

    for option in reversed(_COMMON_OPTIONS):
        command = option(command)
    return command


class SizeType(click.ParamType):
    """A byte count with units (``2MB``, ``512KiB``), read as :func:`manager.constants.parse_size` reads it."""

    name = "size"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> int:
        if isinstance(value, int):
            return value
        try:
            return parse_size(str(value), name="size")
        except ConfigError as exc:
            self.fail(exc.message, param, ctx)


def settings_offline(common: Common) -> bool:
    return common.offline or constants.load().offline


def open_cache(common: Common) -> Any:
    from manager.cache import ExpertCache

    return ExpertCache(common.cache_dir, common.cache_budget)


def open_client(common: Common) -> Any:
    if settings_offline(common):
        return None
    from manager.client import RegistryClient

    return RegistryClient(common.registry, common.token)


__all__ = ["Common", "SizeType", "common_options", "open_cache", "open_client", "settings_offline"]
