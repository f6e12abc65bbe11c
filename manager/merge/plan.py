"""Validation of an expert against a model, before any tensor is touched, and the plan it yields.

:func:`validate` checks all of an expert first (backbone hash, every target exists and is an
``nn.Linear`` or transformers' ``Conv1D``, factor shapes, one rank, finite values, saved
modules and their shapes, no target inside a saved module) and raises a
:mod:`manager.errors` class on the first problem; a :class:`Plan` holds what a switch needs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from manager.errors import (
    BackboneMismatchError,
    ExpertValidationError,
    NonFiniteError,
    RankMismatchError,
    ShapeMismatchError,
    TargetNotFoundError,
    UnsupportedLayerError,
)
from manager.expert import Expert

__all__ = ["Plan", "Saved", "Target", "amx_rank", "bf16_exact", "is_conv1d", "missing_target_error", "validate", "vnni"]

#: ``factors(path, module, conv1d, a, b, shared) -> Target``: the engine lays the factors out for its kernel.
Factors = Callable[[str, nn.Module, bool, torch.Tensor, torch.Tensor, bool], "Target"]


@dataclass(eq=False)
class Target:
    """One LoRA target, validated, with its factors in the layout the kernel wants.

    The weight (as stored, ``[M, N]``) becomes ``W0 + scale * L @ R``: ``L = B``, ``R = A``
    for ``nn.Linear``; ``L = A^T``, ``R = B^T`` for ``Conv1D`` (weight ``[in, out]``).
    """

    path: str
    param: nn.Parameter
    conv1d: bool
    L: torch.Tensor
    R: torch.Tensor
    amx: bool  # L, R are bf16 (R in VNNI pairs) for the AMX path
    rank: int  # the (padded) inner size the kernel sees
    shared: bool  # the weight's storage is shared with another parameter (no pointer swaps)

    @property
    def nbytes(self) -> int:
        return self.param.numel() * self.param.element_size()


@dataclass(eq=False)
class Saved:
    """One parameter of a saved module, with the expert's value cast to the model's dtype/device."""

    module_path: str
    name: str
    owner: nn.Module
    attr: str
    value: torch.Tensor


@dataclass(eq=False)
class Plan:
    expert: Expert
    device: torch.device
    targets: list[Target]
    saved: list[Saved]
    scale: float

    @property
    def nbytes(self) -> int:
        """Bytes of the device-ready factors and saved values this plan holds."""
        n = sum(t.L.numel() * t.L.element_size() + t.R.numel() * t.R.element_size() for t in self.targets)
        return n + sum(s.value.numel() * s.value.element_size() for s in self.saved)

    @property
    def touched_bytes(self) -> int:
        return sum(t.nbytes for t in self.targets)


def is_conv1d(module: nn.Module) -> bool:
    # transformers.pytorch_utils.Conv1D, recognized without importing transformers (slow to import).
    return type(module).__name__ == "Conv1D" and hasattr(module, "nf") and isinstance(getattr(module, "weight", None), torch.Tensor)


def bf16_exact(t: torch.Tensor) -> bool:
    return t.dtype == torch.bfloat16 or bool(torch.equal(t.to(torch.bfloat16).to(t.dtype), t))


def vnni(r_factor: torch.Tensor, kp: int) -> torch.Tensor:
    """``R [k, N]`` -> bf16 ``[kp/2, N, 2]`` (pairs of k interleaved), zero padded to kp."""
    k, n = r_factor.shape
    padded = torch.zeros(kp, n, dtype=torch.bfloat16, device=r_factor.device)
    padded[:k] = r_factor.to(torch.bfloat16)
    return padded.t().reshape(n, kp // 2, 2).transpose(0, 1).contiguous()


def amx_rank(r: int) -> int:
    return r + (r % 2) if r <= 32 else -(-r // 32) * 32


def missing_target_error(model: nn.Module, path: str, what: str) -> TargetNotFoundError:
    leaf = path.rsplit(".", 1)[-1]
    near = sorted(n for n, _ in model.named_modules() if n.endswith("." + leaf) or n == leaf)[:3]
    hint = f"; modules named like it: {near}" if near else ""
    if path.startswith("base_model.model."):
        hint += " (the path still has PEFT's 'base_model.model.' prefix)"
    return TargetNotFoundError(f"{what} {path!r} is not a module of this {type(model).__name__}{hint}", field=path)


def validate(expert: Expert, *, model: nn.Module, module_of: Callable[[str], nn.Module | None], backbone_hash: str | None,
             factors: Factors) -> Plan:
    """Validate all of ``expert`` against ``model`` and build its plan; raises before anything is written."""
    meta = expert.metadata
    label = expert.label
    if backbone_hash and meta.backbone_hash and meta.backbone_hash != backbone_hash:
        raise BackboneMismatchError(
            f"expert {label!r} was trained on backbone {meta.backbone_hash[:16]}…, this model is {backbone_hash[:16]}…",
            field="backbone_hash",
        )
    if not expert.lora:
        raise TargetNotFoundError(f"expert {label!r} has no LoRA target, so it matches no module", field="lora")
    if meta.alpha is None:
        raise ExpertValidationError(f"expert {label!r} has no alpha, so its scale is unknown", field="alpha",
                                    fix="Give alpha in the expert's metadata (PEFT's lora_alpha).")
    ranks = {a.shape[0] for a, _ in expert.lora.values()}
    if len(ranks) != 1 or (meta.rank is not None and ranks != {meta.rank}):
        raise RankMismatchError(f"expert {label!r}: ranks {sorted(ranks)} disagree with its rank {meta.rank}", field="rank")
    saved_paths = sorted(expert.full)
    for path in expert.lora:
        inside = [s for s in saved_paths if path == s or path.startswith(s + ".")]
        if inside:
            raise ExpertValidationError(
                f"expert {label!r}: LoRA target {path!r} lies inside saved module {inside[0]!r}", field=path,
                fix="A module is either adapted by LoRA or saved whole, not both.",
            )
    if not any(module_of(path) is not None for path in expert.lora):
        example = sorted(expert.lora)[0]
        raise TargetNotFoundError(
            f"expert {label!r} matches no module of this {type(model).__name__}: none of its "
            f"{len(expert.lora)} targets exist (e.g. {example!r})",
            field="lora",
            fix="The expert was trained on another architecture; check its backbone hash and target module paths.",
        )
    storages: dict[int, int] = {}
    for p in model.parameters():
        ptr = p.untyped_storage().data_ptr()
        storages[ptr] = storages.get(ptr, 0) + 1
    device: torch.device | None = None
    targets: list[Target] = []
    for path in sorted(expert.lora):
        a, b = expert.lora[path]
        module = module_of(path)
        if module is None:
            raise missing_target_error(model, path, "LoRA target")
        conv1d = is_conv1d(module)
        if not (isinstance(module, nn.Linear) or conv1d):
            raise UnsupportedLayerError(
                f"LoRA target {path!r} is a {type(module).__module__}.{type(module).__name__}, not an nn.Linear or Conv1D",
                field=path,
                fix=("The model already carries PEFT layers: pass the base model (or merge_and_unload() first)."
                     if hasattr(module, "base_layer") else None),
            )
        weight = module.weight
        if not isinstance(weight, torch.Tensor) or weight.dim() != 2 or not weight.is_floating_point():
            raise UnsupportedLayerError(f"LoRA target {path!r} has a weight of dtype {getattr(weight, 'dtype', None)}; "
                                        "merging needs a floating-point 2-D weight", field=path)
        out_f, in_f = (weight.shape[1], weight.shape[0]) if conv1d else (weight.shape[0], weight.shape[1])
        if a.dim() != 2 or b.dim() != 2 or tuple(a.shape) != (a.shape[0], in_f) or tuple(b.shape) != (out_f, a.shape[0]):
            raise ShapeMismatchError(
                f"LoRA target {path!r}: A {list(a.shape)} and B {list(b.shape)} do not fit a layer with "
                f"in_features={in_f}, out_features={out_f} (expected A [r, {in_f}], B [{out_f}, r])",
                field=path,
                fix="The expert was trained on another architecture or size: check its backbone hash.",
            )
        if not (a.is_floating_point() and b.is_floating_point()):
            raise ExpertValidationError(f"LoRA target {path!r}: factors must be floating point", field=path)
        if not (bool(torch.isfinite(a).all()) and bool(torch.isfinite(b).all())):
            raise NonFiniteError(f"LoRA target {path!r}: A or B holds NaN or Inf", field=path)
        if device is None:
            device = weight.device
        targets.append(factors(path, module, conv1d, a, b, storages.get(weight.untyped_storage().data_ptr(), 0) > 1))
    saved: list[Saved] = []
    for module_path in saved_paths:
        module = module_of(module_path)
        if module is None:
            raise missing_target_error(model, module_path, "saved module")
        state: dict[str, torch.Tensor] = dict(module.named_parameters(recurse=True))
        state.update(dict(module.named_buffers(recurse=True)))
        for name, value in sorted(expert.full[module_path].items()):
            current = state.get(name)
            if current is None:
                raise TargetNotFoundError(
                    f"saved module {module_path!r} has no parameter {name!r} (it has {sorted(state)[:8]})",
                    field=f"{module_path}.{name}",
                )
            if tuple(current.shape) != tuple(value.shape):
                raise ShapeMismatchError(
                    f"saved module {module_path!r}: {name!r} is {list(value.shape)} in the expert but {list(current.shape)} in the model",
                    field=f"{module_path}.{name}",
                )
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise NonFiniteError(f"saved module {module_path!r}: {name!r} holds NaN or Inf", field=f"{module_path}.{name}")
            owner_path, _, attr = f"{module_path}.{name}".rpartition(".")
            owner = module_of(owner_path)
            assert owner is not None
            cast = value.detach().to(device=current.device, dtype=current.dtype).contiguous()
            saved.append(Saved(module_path=module_path, name=name, owner=owner, attr=attr, value=cast))
    assert device is not None
    return Plan(expert=expert, device=device, targets=targets, saved=saved, scale=float(expert.scale))

