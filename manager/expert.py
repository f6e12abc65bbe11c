"""Experts in memory: the decoded form of a CORAL expert file (or a PEFT adapter folder).

:func:`read_expert_file` validates the file with :mod:`manager.format` first (header, LoRA
pairing, one rank, NaN/Inf scan) and only then decodes tensors; :func:`save_expert`
validates the bytes it is about to write the same way, writes atomically and checks the
file it wrote. Tensor names and header keys come from :mod:`manager.format` only.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch

from manager.errors import MetadataError, RankMismatchError, TensorSpecError
from manager.format import (
    LORA_A_SUFFIX,
    LORA_B_SUFFIX,
    ExpertMetadata,
    inspect_expert,
    leaf_targets,
    validate_expert_file,
)
from manager.fs import atomic_write
from manager.safetensors_file import DTYPE_NAMES, RawTensor, parse_header, serialize

__all__ = ["Expert", "read_expert_file", "save_expert", "torch_dtype_name"]

_TORCH_TO_ST = {
    torch.float64: "F64",
    torch.float32: "F32",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.float8_e4m3fn: "F8_E4M3",
    torch.float8_e5m2: "F8_E5M2",
}


_INT_TO_ST = {
    torch.int64: "I64",
    torch.int32: "I32",
    torch.int16: "I16",
    torch.int8: "I8",
    torch.uint8: "U8",
    torch.bool: "BOOL",
}


def torch_dtype_name(dtype: torch.dtype) -> str:
    """The metadata name of a float dtype (``torch.bfloat16`` -> ``"bfloat16"``)."""
    try:
        return DTYPE_NAMES[_TORCH_TO_ST[dtype]]
    except KeyError:
        raise TensorSpecError(f"LoRA weights must be floating point, not {dtype}", field="dtype") from None


@dataclass(eq=False)
class Expert:
    """One LoRA expert: ``W' = W + scale * B @ A`` per target, plus whole saved modules.

    ``lora`` maps a module path to ``(A [r, in], B [out, r])``; ``full`` maps a saved module
    path (PEFT's ``modules_to_save``) to its parameters by name. ``metadata`` is resolved:
    rank, targets and dtype always agree with the tensors. Experts compare by identity
    (``eq=False``): the merge engine caches per object.
    """

    metadata: ExpertMetadata
    lora: dict[str, tuple[torch.Tensor, torch.Tensor]]
    full: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    sha256: str | None = None
    source: Path | None = None

    def __post_init__(self) -> None:
        self.metadata = _resolve_metadata(self.metadata, self.lora, self.full)

    @property
    def nbytes(self) -> int:
        """Bytes of all tensors (what the decoded expert costs in RAM)."""
        n = sum(a.numel() * a.element_size() + b.numel() * b.element_size() for a, b in self.lora.values())
        return n + sum(t.numel() * t.element_size() for params in self.full.values() for t in params.values())

    @property
    def rank(self) -> int:
        assert self.metadata.rank is not None
        return self.metadata.rank

    @property
    def scale(self) -> float:
        """``alpha / r`` (standard) or ``alpha / sqrt(r)`` (rsLoRA)."""
        return self.metadata.scale

    @property
    def label(self) -> str:
        """A short human name for reports: the name, else the instruction, else the file."""
        m = self.metadata
        return m.name or m.task_instruction or (self.source.name if self.source else f"expert@{id(self):x}")

    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensors under their file names (``<module>.lora_A`` ... ``<saved module>.<param>``)."""
        out: dict[str, torch.Tensor] = {}
        for module, (a, b) in self.lora.items():
            out[module + LORA_A_SUFFIX] = a
            out[module + LORA_B_SUFFIX] = b
        for module, params in self.full.items():
            for name, t in params.items():
                out[f"{module}.{name}"] = t
        return out


def _resolve_metadata(
    meta: ExpertMetadata, lora: dict[str, tuple[torch.Tensor, torch.Tensor]], full: dict[str, dict[str, torch.Tensor]]
) -> ExpertMetadata:
    """Fill rank/targets/dtype/modules_to_save from the tensors; refuse what contradicts them."""
    if not lora:
        raise TensorSpecError(
            "an expert needs at least one LoRA pair",
            field="lora",
            fix="Give each target module its (A [r, in], B [out, r]) pair.",
        )
    ranks = {a.shape[0] for a, _ in lora.values()}
    for module, (a, b) in lora.items():
        if a.dim() != 2 or b.dim() != 2:
            raise TensorSpecError(
                f"module {module!r}: A {list(a.shape)} and B {list(b.shape)} must both be 2-D", field=module
            )
        if a.shape[0] != b.shape[1] or a.shape[0] == 0:
            raise RankMismatchError(
                f"module {module!r}: A {list(a.shape)} has rank {a.shape[0]} but B {list(b.shape)} has {b.shape[1]}",
                field=module,
            )
    if len(ranks) > 1:
        raise RankMismatchError(f"the expert mixes ranks {sorted(ranks)}", field="rank")
    rank = ranks.pop()
    if meta.rank is not None and meta.rank != rank:
        raise RankMismatchError(f"metadata says rank {meta.rank} but the LoRA tensors have rank {rank}", field="rank")
    dtypes = {t.dtype for pair in lora.values() for t in pair}
    if len(dtypes) > 1:
        raise TensorSpecError(
            f"LoRA tensors mix dtypes {sorted(map(str, dtypes))}",
            field="dtype",
            fix="Cast all A and B tensors to one dtype.",
        )
    dtype = torch_dtype_name(dtypes.pop())
    if meta.dtype is not None and meta.dtype != dtype:
        raise MetadataError(f"metadata says dtype {meta.dtype!r} but the LoRA tensors are {dtype}", field="dtype")
    saved = tuple(sorted(full))
    if meta.modules_to_save and tuple(sorted(meta.modules_to_save)) != saved:
        raise MetadataError(
            f"metadata lists modules_to_save {list(meta.modules_to_save)} but the expert holds {list(saved)}",
            field="modules_to_save",
        )
    targets = meta.target_modules if meta.target_modules is not None else leaf_targets(lora)
    return replace(meta, rank=rank, dtype=dtype, modules_to_save=saved, target_modules=tuple(targets))


def read_expert_file(
    path: str | os.PathLike[str], *, sha256: str | None = None, compute_sha256: bool = False
) -> Expert:
    """Read an expert file in the CORAL format (validated first) into an :class:`Expert`.

    ``sha256`` records a digest the caller already verified (the cache does, at download);
    ``compute_sha256`` hashes the file here instead (~30 ms per 26 MB, so not by default).
    :func:`manager.loading.load_expert` also takes PEFT adapter folders.
    """
    p = Path(path)
    spec = validate_expert_file(p, require=("alpha",))
    data = p.read_bytes()  # one read; safetensors decodes from memory (no mmap kept open)
    if compute_sha256:
        sha256 = hashlib.sha256(data).hexdigest()
    from safetensors.torch import load as st_load

    tensors = st_load(data)
    lora = {m: (tensors[pair.a.name], tensors[pair.b.name]) for m, pair in spec.lora.items()}
    full = {m: {name: tensors[info.name] for name, info in params.items()} for m, params in spec.full.items()}
    return Expert(metadata=spec.metadata, lora=lora, full=full, sha256=sha256, source=p.resolve())


def save_expert(expert: Expert, path: str | os.PathLike[str]) -> Path:
    """Write ``expert`` in the CORAL format, atomically; the bytes are validated before and after.

    The bytes are reproducible (tensors in name order, header keys in a fixed order), so
    one expert always has one sha256: the registry and the cache address files by it.
    ``safetensors.torch.save`` is not used because it writes the header metadata in hash-map
    order, which changes from run to run.
    """
    raw = {name: _raw(t) for name, t in expert.tensors().items()}
    data = serialize(raw, expert.metadata.to_header())
    inspect_expert(parse_header(data), require=())  # nothing invalid reaches the disk
    target = atomic_write(path, data)
    validate_expert_file(target, require=())
    return target


def _raw(t: torch.Tensor) -> RawTensor:
    try:
        st_dtype = _TORCH_TO_ST[t.dtype]
    except KeyError:
        st_dtype = _INT_TO_ST.get(t.dtype, "")
        if not st_dtype:
            raise TensorSpecError(f"tensors of dtype {t.dtype} cannot be written", field="dtype") from None
    c = t.detach().to("cpu").contiguous()
    data = c.reshape(-1).view(torch.uint8).numpy().tobytes() if c.numel() else b""
    return RawTensor(dtype=st_dtype, shape=tuple(c.shape), data=data)
