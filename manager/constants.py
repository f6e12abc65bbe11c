"""Every setting of the robot side, read from the environment in one place.

Robots install little, so this module is stdlib-only (no pydantic). Values are
read when :func:`load` is called, not at import, so tests and long-running
processes can change the environment. ``CORAL_*`` names match the registry's
settings where the two sides share a meaning.

=====================  ==========================================  =====================
variable               meaning                                     default
=====================  ==========================================  =====================
CORAL_REGISTRY_URL     base URL of the registry                    http://127.0.0.1:8000
CORAL_TOKEN            bearer token (else CORAL_CONFIG file)       none
CORAL_CONFIG           JSON file with {"registry_url", "token"}    ~/.config/coral/config.json
CORAL_CACHE_DIR        the robot's expert cache                    ~/.cache/coral
CORAL_CACHE_BUDGET     byte budget of the cache, e.g. ``4GB``      4GB
CORAL_OFFLINE          1: never touch the network                  0
CORAL_TIMEOUT          seconds per HTTP request                    30
CORAL_RETRIES          retries on connection errors and 5xx        4
CORAL_EMBEDDING_MODEL  sentence-transformers model name or path    all-MiniLM-L6-v2 (packaged)
CORAL_ROUTER_THRESHOLD cosine threshold of the embedding fallback  0.6
CORAL_ROUTER_MARGIN    best minus runner-up must exceed this       0.03
CORAL_NUM_THREADS      torch intra-op threads (0: leave as is)     0
CORAL_TRUSTED_KEYS     team .pub files, comma-separated: only      none (unsigned ok)
                       experts they signed are used
=====================  ==========================================  =====================
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

from manager.errors import ConfigError

#: Format version written into every expert file header; readers accept <= this.
FORMAT_VERSION = 1

_SIZE_RE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kmgtp]?i?b?)?\s*$", re.IGNORECASE)
_UNITS = {
    "": 1,
    "b": 1,
    "k": 10**3,
    "kb": 10**3,
    "kib": 2**10,
    "ki": 2**10,
    "m": 10**6,
    "mb": 10**6,
    "mib": 2**20,
    "mi": 2**20,
    "g": 10**9,
    "gb": 10**9,
    "gib": 2**30,
    "gi": 2**30,
    "t": 10**12,
    "tb": 10**12,
    "tib": 2**40,
    "ti": 2**40,
    "p": 10**15,
    "pb": 10**15,
    "pib": 2**50,
    "pi": 2**50,
}


def parse_size(value: str | int, *, name: str = "size") -> int:
    """``"4GB"`` -> 4_000_000_000, ``"512MiB"`` -> 536_870_912, ``1234`` -> 1234."""
    if isinstance(value, int):
        if value < 0:
            raise ConfigError(f"{name} must be >= 0, got {value}", field=name)
        return value
    m = _SIZE_RE.match(str(value))
    unit = (m.group(2) or "").lower() if m else ""
    if not m or unit not in _UNITS:
        raise ConfigError(
            f"{name}={value!r} is not a size",
            field=name,
            fix="Write a number of bytes with an optional unit: 500MB, 4GB, 2GiB, 1073741824.",
        )
    return int(float(m.group(1)) * _UNITS[unit])


def format_size(n: int) -> str:
    """Human-readable decimal size: 26214400 -> '26.2 MB'."""
    value = float(n)
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(value) < 1000 or unit == "TB":
            return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1000
    raise AssertionError("unreachable")


def _bool(name: str, default: bool) -> bool:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    if raw.strip().lower() in {"1", "true", "yes", "on"}:
        return True
    if raw.strip().lower() in {"0", "false", "no", "off"}:
        return False
    raise ConfigError(f"{name}={raw!r} is not a boolean", field=name, fix=f"Set {name} to 1 or 0.")


def _float(name: str, default: float) -> float:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return float(raw)
    except ValueError:
        raise ConfigError(f"{name}={raw!r} is not a number", field=name, fix=f"Set {name} to a number.") from None


def _int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(
            f"{name}={raw!r} is not an integer", field=name, fix=f"Set {name} to a whole number."
        ) from None


def _paths(name: str) -> tuple[Path, ...]:
    """A comma-separated list of files; each must exist (a robot must not run unverified by a typo)."""
    raw = os.environ.get(name) or ""
    paths = tuple(Path(p.strip()).expanduser() for p in raw.split(",") if p.strip())
    for path in paths:
        if not path.is_file():
            raise ConfigError(
                f"{name} names {path}, which is not a file",
                field=name,
                fix=f"Set {name} to existing .pub files (`coral key export TEAM.key`), comma-separated.",
            )
    return paths


@dataclass(frozen=True)
class ManagerSettings:
    registry_url: str
    token: str | None
    cache_dir: Path
    cache_budget: int
    offline: bool
    timeout: float
    retries: int
    embedding_model: str | None
    router_threshold: float
    router_margin: float
    num_threads: int
    #: Public key files (``coral key create``/``export``) whose signatures the robot requires; empty: none required.
    trusted_keys: tuple[Path, ...] = ()


def load() -> ManagerSettings:
    """Read the robot-side settings from the environment (and the config file)."""
    config_path = Path(os.environ.get("CORAL_CONFIG") or Path.home() / ".config" / "coral" / "config.json")
    file_cfg: dict[str, str] = {}
    if config_path.is_file():
        try:
            loaded = json.loads(config_path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(
                f"cannot read config file {config_path}: {exc}",
                field="CORAL_CONFIG",
                fix='Make it a JSON object such as {"registry_url": "http://host:8000", "token": "..."}.',
            ) from None
        if isinstance(loaded, dict):
            file_cfg = {k: str(v) for k, v in loaded.items()}
    return ManagerSettings(
        registry_url=(
            os.environ.get("CORAL_REGISTRY_URL") or file_cfg.get("registry_url") or "http://127.0.0.1:8000"
        ).rstrip("/"),
        token=os.environ.get("CORAL_TOKEN") or file_cfg.get("token") or None,
        cache_dir=Path(os.environ.get("CORAL_CACHE_DIR") or Path.home() / ".cache" / "coral").expanduser(),
        cache_budget=parse_size(os.environ.get("CORAL_CACHE_BUDGET") or "4GB", name="CORAL_CACHE_BUDGET"),
        offline=_bool("CORAL_OFFLINE", False),
        timeout=_float("CORAL_TIMEOUT", 30.0),
        retries=_int("CORAL_RETRIES", 4),
        embedding_model=os.environ.get("CORAL_EMBEDDING_MODEL") or None,
        router_threshold=_float("CORAL_ROUTER_THRESHOLD", 0.5),
        router_margin=_float("CORAL_ROUTER_MARGIN", 0.03),
        num_threads=_int("CORAL_NUM_THREADS", 0),
        trusted_keys=_paths("CORAL_TRUSTED_KEYS"),
    )
