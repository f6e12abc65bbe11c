"""The header metadata of a CORAL expert file: :class:`ExpertMetadata` and one parser per key.

Part of the expert file format (:mod:`manager.format` re-exports every public name here and is the
one import for callers). Standard library and numpy-free: the registry parses upload metadata with it.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from manager.constants import FORMAT_VERSION
from manager.errors import MetadataError
from manager.safetensors_file import DTYPE_NAMES

FORMAT_NAME = "coral-expert"

MAX_INSTRUCTION_CHARS = 2000

_NAME_TO_DTYPE = {v: k for k, v in DTYPE_NAMES.items()}

SCALING_RULES = ("standard", "rslora")

_HASH_RE = re.compile(r"^[0-9a-f]{64}$")


def _json_list(value: Any, key: str) -> tuple[str, ...]:
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            # A comma-separated string is a common hand-written form.
            value = [v.strip() for v in value.split(",") if v.strip()]
    if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise MetadataError(f"{key} must be a list of strings, got {value!r}", field=key)
    return tuple(value)


@dataclass(frozen=True)
class ExpertMetadata:
    """What an expert says about itself. ``None`` means 'not given'."""

    task_instruction: str | None = None
    backbone_hash: str | None = None
    rank: int | None = None
    alpha: float | None = None
    scaling: str = "standard"
    target_modules: tuple[str, ...] | None = None
    modules_to_save: tuple[str, ...] = ()
    dtype: str | None = None
    name: str | None = None
    tags: tuple[str, ...] = ()
    format_version: int = FORMAT_VERSION

    @property
    def scale(self) -> float:
        if self.rank is None or self.alpha is None:
            raise MetadataError("scale needs both rank and alpha", field="alpha")
        return self.alpha / (math.sqrt(self.rank) if self.scaling == "rslora" else self.rank)

    def to_header(self) -> dict[str, str]:
        out = {"format": FORMAT_NAME, "format_version": str(self.format_version), "scaling": self.scaling}
        if self.task_instruction is not None:
            out["task_instruction"] = self.task_instruction
        if self.backbone_hash is not None:
            out["backbone_hash"] = self.backbone_hash
        if self.rank is not None:
            out["rank"] = str(self.rank)
        if self.alpha is not None:
            out["alpha"] = repr(float(self.alpha))
        if self.target_modules is not None:
            out["target_modules"] = json.dumps(list(self.target_modules))
        out["modules_to_save"] = json.dumps(list(self.modules_to_save))
        if self.dtype is not None:
            out["dtype"] = self.dtype
        if self.name is not None:
            out["name"] = self.name
        if self.tags:
            out["tags"] = json.dumps(list(self.tags))
        return out

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, source: str = "metadata") -> ExpertMetadata:
        """Parse header metadata (all strings) or an upload's metadata JSON (typed values)."""
        kw: dict[str, Any] = {}
        try:
            for key, parse in _FIELD_PARSERS.items():
                if data.get(key) not in (None, ""):
                    kw[key] = parse(data[key], source)
        except MetadataError:
            raise
        except (TypeError, ValueError) as exc:
            bad = next(
                (k for k in ("rank", "alpha", "format_version") if k in data and not _is_number(data[k])),
                "metadata",
            )
            raise MetadataError(f"{source}: {bad} is malformed ({exc})", field=bad) from None
        return cls(**kw)

    def merged_with(
        self, other: ExpertMetadata, *, names: tuple[str, str] = ("file header", "metadata")
    ) -> ExpertMetadata:
        """Combine two sources; a field both give must agree."""
        kw: dict[str, Any] = {}
        for f in ("task_instruction", "backbone_hash", "rank", "alpha", "target_modules", "dtype", "name"):
            a, b = getattr(self, f), getattr(other, f)
            if a is not None and b is not None and a != b:
                if f == "task_instruction" and a.strip() == b.strip():
                    continue
                raise MetadataError(f"{f} disagrees: the {names[0]} says {a!r}, the {names[1]} says {b!r}", field=f)
            kw[f] = a if a is not None else b
        for f, default in (("scaling", "standard"), ("modules_to_save", ())):
            a, b = getattr(self, f), getattr(other, f)
            if a != default and b != default and a != b:
                raise MetadataError(f"{f} disagrees: the {names[0]} says {a!r}, the {names[1]} says {b!r}", field=f)
            kw[f] = a if a != default else b
        kw["tags"] = tuple(dict.fromkeys(self.tags + other.tags))
        kw["format_version"] = min(self.format_version, other.format_version)
        return ExpertMetadata(**kw)


def _is_number(value: Any) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True


# One parser per metadata key: (the given value, where it came from) -> the field's value.
# A TypeError or ValueError from one becomes a MetadataError naming the malformed key.
def _parse_format_version(value: Any, source: str) -> int:
    version = int(value)
    if version > FORMAT_VERSION or version < 1:
        raise MetadataError(
            f"{source}: format_version {version} is not supported (this reader knows 1..{FORMAT_VERSION})",
            field="format_version",
            fix="Upgrade the coral package on this machine.",
        )
    return version


def _parse_task_instruction(value: Any, source: str) -> str:
    if not isinstance(value, str) or not value.strip() or len(value) > MAX_INSTRUCTION_CHARS:
        raise MetadataError(
            f"{source}: task_instruction must be non-empty text of at most {MAX_INSTRUCTION_CHARS} characters",
            field="task_instruction",
        )
    return value.strip()


def _parse_backbone_hash(value: Any, source: str) -> str:
    h = str(value).strip().lower()
    if not _HASH_RE.match(h):
        raise MetadataError(
            f"{source}: backbone_hash {value!r} is not 64 hex digits",
            field="backbone_hash",
            fix="Compute it with `coral backbone-hash MODEL`.",
        )
    return h


def _parse_rank(value: Any, source: str) -> int:
    if isinstance(value, bool) or not _is_number(value) or int(float(value)) != float(value) or float(value) <= 0:
        raise MetadataError(f"{source}: rank must be a positive whole number, got {value!r}", field="rank")
    return int(float(value))


def _parse_alpha(value: Any, source: str) -> float:
    alpha = float(value)
    if not math.isfinite(alpha) or alpha <= 0:
        raise MetadataError(f"{source}: alpha must be a positive number, got {value!r}", field="alpha")
    return alpha


def _parse_scaling(value: Any, source: str) -> str:
    if value not in SCALING_RULES:
        raise MetadataError(f"{source}: scaling {value!r} is not one of {SCALING_RULES}", field="scaling")
    return value


def _parse_dtype(value: Any, source: str) -> str:
    dtype = DTYPE_NAMES.get(str(value), str(value))
    if dtype not in _NAME_TO_DTYPE:
        raise MetadataError(f"{source}: dtype {value!r} is not a float dtype", field="dtype")
    return dtype


_FIELD_PARSERS: dict[str, Callable[[Any, str], Any]] = {  # in the order the keys are checked
    "format_version": _parse_format_version,
    "task_instruction": _parse_task_instruction,
    "backbone_hash": _parse_backbone_hash,
    "rank": _parse_rank,
    "alpha": _parse_alpha,
    "scaling": _parse_scaling,
    "target_modules": lambda value, _: tuple(sorted(set(_json_list(value, "target_modules")))),
    "modules_to_save": lambda value, _: tuple(sorted(set(_json_list(value, "modules_to_save")))),
    "dtype": _parse_dtype,
    "name": lambda value, _: str(value),
    "tags": lambda value, _: tuple(_json_list(value, "tags")),
}
