"""The CORAL expert file format: the only module that knows tensor names and header keys.

Its header metadata (:class:`ExpertMetadata`, one parser per key) lies in :mod:`manager.format_metadata`;
every name of it is imported from here.

Importable with the standard library and numpy alone: the registry validates
uploads with it (no torch), the robot reads experts with it.

An expert is a `safetensors <https://github.com/huggingface/safetensors>`_ file::

    +----------------+---------------------------+-------------------------------+
    | u64 LE: N      | N bytes of JSON header    | tensor bytes, back to back    |
    +----------------+---------------------------+-------------------------------+

    header = {
      "__metadata__": {                     # every value is a string
        "format": "coral-expert",
        "format_version": "1",
        "task_instruction": "put the bowl on the plate",
        "backbone_hash": "<64 hex: manager.backbone_hash of the frozen backbone>",
        "rank": "16",  "alpha": "32",  "scaling": "standard",   # or "rslora"
        "target_modules": "[\\"q_proj\\", \\"v_proj\\"]",          # JSON list
        "modules_to_save": "[\\"action_head.decoder\\"]",       # JSON list
        "dtype": "bfloat16",  "name": "...", "tags": "[...]"    # optional
      },
      "<module path>.lora_A": {"dtype": "BF16", "shape": [r, in_features],  "data_offsets": [s, e]},
      "<module path>.lora_B": {"dtype": "BF16", "shape": [out_features, r], "data_offsets": [s, e]},
      "<saved module path>.<param>": {...}  # full tensors of modules_to_save
    }

Rules (each broken rule raises a :class:`manager.errors.FormatError` subclass; the first
two and the last are the container's, checked by :mod:`manager.safetensors_file`, the others here):

* the header length is bounded and lies inside the file; the header is a JSON object;
* every tensor has a known dtype, a shape of non-negative ints, and offsets
  ``[s, e]`` with ``e - s == prod(shape) * itemsize``; tensors neither overlap
  nor leave holes, and the last one ends exactly at the end of the file;
* LoRA tensors pair up: ``X.lora_A`` [r, in] with ``X.lora_B`` [out, r], one r
  for the whole expert; any other tensor belongs to a module named in
  ``modules_to_save``;
* values in the header metadata and metadata given beside the file (an
  upload's multipart part) must agree; together they must give the task
  instruction, the backbone hash and alpha;
* no float tensor holds NaN or Inf.

The delta merged into a target's weight is ``scale * B @ A`` with
``scale = alpha / r`` (``standard``) or ``alpha / sqrt(r)`` (``rslora``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from manager.errors import FileTooLargeError, MetadataError, RankMismatchError, TensorSpecError, UnpairedLoraError
from manager.format_metadata import FORMAT_NAME, MAX_INSTRUCTION_CHARS, SCALING_RULES, ExpertMetadata
from manager.fs import atomic_write

# The container's names that callers of the format use (its API); the rest stay in manager.safetensors_file.
from manager.safetensors_file import (
    DEFAULT_MAX_HEADER_BYTES,
    DTYPE_NAMES,
    DTYPES,
    RawTensor,
    SafetensorsHeader,
    TensorInfo,
    check_finite,
    parse_header,
    serialize,
)

__all__ = [
    "DEFAULT_MAX_HEADER_BYTES",
    "FORMAT_NAME",
    "LORA_A_SUFFIX",
    "LORA_B_SUFFIX",
    "MAX_INSTRUCTION_CHARS",
    "SCALING_RULES",
    "ExpertMetadata",
    "ExpertSpec",
    "LoraPair",
    "RawTensor",
    "SafetensorsHeader",
    "TensorInfo",
    "check_finite",
    "inspect_expert",
    "leaf_targets",
    "parse_header",
    "serialize",
    "target_matches",
    "validate_expert_file",
    "write_expert_file",
]

LORA_A_SUFFIX = ".lora_A"
LORA_B_SUFFIX = ".lora_B"


# ============================================================================ expert layout
@dataclass(frozen=True)
class LoraPair:
    module: str
    a: TensorInfo  # [r, in_features]
    b: TensorInfo  # [out_features, r]

    @property
    def rank(self) -> int:
        return self.a.shape[0]

    @property
    def in_features(self) -> int:
        return self.a.shape[1]

    @property
    def out_features(self) -> int:
        return self.b.shape[0]


@dataclass(frozen=True)
class ExpertSpec:
    """A validated expert file: resolved metadata plus where every tensor lies."""

    metadata: ExpertMetadata
    lora: dict[str, LoraPair]
    full: dict[str, dict[str, TensorInfo]] = field(default_factory=dict)
    header: SafetensorsHeader | None = None

    @property
    def rank(self) -> int:
        assert self.metadata.rank is not None
        return self.metadata.rank

    @property
    def target_paths(self) -> tuple[str, ...]:
        return tuple(sorted(self.lora))


def target_matches(module_path: str, target: str) -> bool:
    """PEFT's rule: a target names a module by its full path or by a dotted suffix."""
    return module_path == target or module_path.endswith("." + target)


def leaf_targets(module_paths: Iterable[str]) -> tuple[str, ...]:
    """The PEFT-style short target names (last path component) of a set of modules."""
    return tuple(sorted({p.rsplit(".", 1)[-1] for p in module_paths}))


def inspect_expert(
    header: SafetensorsHeader,
    declared: ExpertMetadata | Mapping[str, Any] | None = None,
    *,
    require: Iterable[str] = ("task_instruction", "backbone_hash", "alpha"),
) -> ExpertSpec:
    """Check an expert's tensors and metadata against each other (no tensor data read)."""
    meta = _header_and_declared(header, declared)
    a_tensors, b_tensors, others = _split_lora_names(header.tensors)
    pairs = _pair_up(a_tensors, b_tensors)
    rank = _one_rank(pairs, meta)
    file_dtype = _one_lora_dtype(pairs, meta)
    targets = _resolve_targets(pairs, meta)
    full = _saved_modules(others, meta.modules_to_save)
    meta = replace(meta, rank=rank, target_modules=tuple(targets), dtype=file_dtype)
    for key in require:
        if getattr(meta, key) is None:
            raise MetadataError(
                f"{key} is missing: give it in the upload's metadata or the file header",
                field=key,
            )
    return ExpertSpec(metadata=meta, lora=pairs, full=full, header=header)


def _header_and_declared(
    header: SafetensorsHeader, declared: ExpertMetadata | Mapping[str, Any] | None
) -> ExpertMetadata:
    """The file header's metadata, merged with what was declared beside the file (they must agree)."""
    file_meta = ExpertMetadata.from_mapping(header.metadata, source="file header")
    if header.metadata.get("format") not in (None, "", FORMAT_NAME, "pt"):
        raise MetadataError(
            f"file header says format {header.metadata['format']!r}, expected {FORMAT_NAME!r}", field="format"
        )
    if declared is None:
        return file_meta
    if not isinstance(declared, ExpertMetadata):
        declared = ExpertMetadata.from_mapping(declared, source="metadata")
    return file_meta.merged_with(declared)


def _split_lora_names(
    tensors: Mapping[str, TensorInfo],
) -> tuple[dict[str, TensorInfo], dict[str, TensorInfo], dict[str, TensorInfo]]:
    """(A factors by module, B factors by module, every other tensor by name)."""
    a_tensors: dict[str, TensorInfo] = {}
    b_tensors: dict[str, TensorInfo] = {}
    others: dict[str, TensorInfo] = {}
    for name, info in tensors.items():
        if name.endswith(LORA_A_SUFFIX):
            a_tensors[name[: -len(LORA_A_SUFFIX)]] = info
        elif name.endswith(LORA_B_SUFFIX):
            b_tensors[name[: -len(LORA_B_SUFFIX)]] = info
        else:
            others[name] = info
    return a_tensors, b_tensors, others


def _pair_up(a_tensors: Mapping[str, TensorInfo], b_tensors: Mapping[str, TensorInfo]) -> dict[str, LoraPair]:
    """One LoRA pair per module (in module order), each 2-D float factors of one rank."""
    for module in sorted(set(a_tensors) ^ set(b_tensors)):
        have, missing = ("lora_A", "lora_B") if module in a_tensors else ("lora_B", "lora_A")
        raise UnpairedLoraError(f"module {module!r} has {have} but no {missing}", field=f"{module}.{missing}")
    if not a_tensors:
        raise UnpairedLoraError(
            "the file holds no LoRA pair ('<module>.lora_A' and '<module>.lora_B')",
            field="file",
            fix="An expert needs at least one LoRA target; check the tensor names of the export.",
        )
    pairs: dict[str, LoraPair] = {}
    for module in sorted(a_tensors):
        a, b = a_tensors[module], b_tensors[module]
        if len(a.shape) != 2 or len(b.shape) != 2:
            raise TensorSpecError(
                f"module {module!r}: lora_A {list(a.shape)} and lora_B {list(b.shape)} must both be 2-D",
                field=module,
            )
        if a.shape[0] != b.shape[1] or a.shape[0] == 0:
            raise RankMismatchError(
                f"module {module!r}: lora_A {list(a.shape)} has rank {a.shape[0]} "
                f"but lora_B {list(b.shape)} has {b.shape[1]}",
                field=module,
            )
        for info in (a, b):
            if DTYPES[info.dtype][2] != "float":
                raise TensorSpecError(
                    f"tensor {info.name!r}: LoRA weights must be floats, not {info.dtype}", field=info.name
                )
        pairs[module] = LoraPair(module=module, a=a, b=b)
    return pairs


def _one_rank(pairs: Mapping[str, LoraPair], meta: ExpertMetadata) -> int:
    ranks: dict[int, str] = {}  # rank -> the first module with it
    for module, pair in pairs.items():
        ranks.setdefault(pair.rank, module)
    if len(ranks) > 1:
        detail = ", ".join(f"{m!r} has rank {r}" for r, m in sorted(ranks.items()))
        raise RankMismatchError(f"the expert mixes ranks: {detail}", field="rank")
    rank = next(iter(ranks))
    if meta.rank is not None and meta.rank != rank:
        raise RankMismatchError(f"metadata says rank {meta.rank} but the LoRA tensors have rank {rank}", field="rank")
    return rank


def _one_lora_dtype(pairs: Mapping[str, LoraPair], meta: ExpertMetadata) -> str:
    """The metadata name of the one dtype all LoRA factors share."""
    dtypes = list(dict.fromkeys(info.dtype for pair in pairs.values() for info in (pair.a, pair.b)))
    if len(dtypes) > 1:
        raise TensorSpecError(
            f"LoRA tensors mix dtypes {sorted(dtypes)}", field="dtype", fix="Save all LoRA weights in one dtype."
        )
    file_dtype = DTYPE_NAMES[dtypes[0]]
    if meta.dtype is not None and meta.dtype != file_dtype:
        raise MetadataError(f"metadata says dtype {meta.dtype!r} but the LoRA tensors are {file_dtype}", field="dtype")
    return file_dtype


def _resolve_targets(pairs: Mapping[str, LoraPair], meta: ExpertMetadata) -> tuple[str, ...]:
    """The declared target_modules, which must match the LoRA modules both ways; else the modules' leaf names."""
    if meta.target_modules is None:
        return leaf_targets(pairs)
    for module in pairs:
        if not any(target_matches(module, t) for t in meta.target_modules):
            raise MetadataError(
                f"LoRA module {module!r} matches none of target_modules {list(meta.target_modules)}",
                field="target_modules",
            )
    for t in meta.target_modules:
        if not any(target_matches(m, t) for m in pairs):
            raise MetadataError(f"target {t!r} in target_modules has no LoRA pair in the file", field="target_modules")
    return meta.target_modules


def _saved_modules(
    others: Mapping[str, TensorInfo], modules_to_save: tuple[str, ...]
) -> dict[str, dict[str, TensorInfo]]:
    """Every non-LoRA tensor, by the modules_to_save entry that owns it (the longest prefix); each entry must
    own one."""
    full: dict[str, dict[str, TensorInfo]] = {}
    saved = sorted(modules_to_save, key=len, reverse=True)
    for name, info in sorted(others.items()):
        owner = next((m for m in saved if name.startswith(m + ".")), None)
        if owner is None:
            raise MetadataError(
                f"tensor {name!r} is neither a LoRA weight nor a parameter of a module in "
                f"modules_to_save {list(modules_to_save)}",
                field="modules_to_save",
                fix="Name the module in the metadata's modules_to_save, or drop the tensor.",
            )
        full.setdefault(owner, {})[name[len(owner) + 1 :]] = info
    for module in modules_to_save:
        if module not in full:
            raise MetadataError(
                f"modules_to_save names {module!r} but the file holds none of its parameters", field="modules_to_save"
            )
    return full


def validate_expert_file(
    path: str | os.PathLike[str],
    declared: ExpertMetadata | Mapping[str, Any] | None = None,
    *,
    max_bytes: int | None = None,
    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
    require: Iterable[str] = ("task_instruction", "backbone_hash", "alpha"),
) -> ExpertSpec:
    """Everything the registry checks before accepting an upload; reads the file once for finiteness."""
    size = os.path.getsize(path)
    if max_bytes is not None and size > max_bytes:
        raise FileTooLargeError(f"the file is {size} bytes, over the limit of {max_bytes}", field="file")
    header = parse_header(path, max_header_bytes=max_header_bytes)
    spec = inspect_expert(header, declared, require=require)
    check_finite(path, header)
    return spec


def write_expert_file(
    path: str | os.PathLike[str],
    tensors: Mapping[str, np.ndarray | RawTensor],
    metadata: ExpertMetadata,
) -> Path:
    """Write an expert (numpy tensors) after validating it the way the registry will."""
    data = serialize(tensors, metadata.to_header())
    inspect_expert(parse_header(data), require=())
    return atomic_write(path, data)
