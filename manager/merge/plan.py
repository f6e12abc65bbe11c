"""Validation of an expert against a model, before any tensor is touched, and the plan it yields.

:func:`validate` checks all of an expert first (backbone hash; every target exists and is an
``nn.Linear``, transformers' ``Conv1D`` or an ``nn.MultiheadAttention``; factor shapes, one
rank, finite values; saved modules and their shapes; no target inside a saved module) and
raises a :mod:`manager.errors` class on the first problem; a :class:`Plan` holds what a
switch needs. :func:`check_mergeable` is the part that needs no model: ``import_peft`` runs
it too, so an adapter that ``activate`` would refuse for its own content is refused on import.

``nn.MultiheadAttention`` is adapted as PEFT's ``lora.MultiheadAttention`` does: the LoRA pair
at the module's own path applies to its packed ``in_proj_weight`` (``[3E, E]``: q, k, v), and
``<path>.out_proj`` (an ``nn.Linear``) is a target of its own.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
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

__all__ = [
    "Plan",
    "Saved",
    "Target",
    "amx_rank",
    "bf16_exact",
    "check_mergeable",
    "is_conv1d",
    "layer_of",
    "missing_target_error",
    "unsupported_layer_error",
    "validate",
    "vnni",
]

SUPPORTED = "CORAL merges nn.Linear, transformers' Conv1D and nn.MultiheadAttention (its packed in_proj_weight)"

#: ``factors(path, kind, weight, a, b, shared, scale) -> Target``: the engine lays the factors out for its kernel.
Factors = Callable[[str, str, nn.Parameter, torch.Tensor, torch.Tensor, bool, float], "Target"]


@dataclass(eq=False)
class Target:
    """One LoRA target, validated, with its factors in the layout the engine wants.

    The weight (as stored, ``[M, N]``) becomes ``W0 + scale * L @ R``: ``L = B``, ``R = A``
    for ``nn.Linear`` and a MultiheadAttention's ``in_proj_weight``; ``L = A^T``, ``R = B^T``
    for ``Conv1D`` (weight ``[in, out]``). ``layout`` says how the engine stored them:
    ``"rows"`` (fp32 ``L [M, r]``, ``R [r, N]``: the AVX-512 kernel), ``"panels"`` (``L`` already
    times the scale, ``R`` in panels of 16 columns: AVX2/NEON), ``"vnni"`` (bf16, AMX) or
    ``"torch"`` (the torch path, on the weight's device).
    """

    path: str
    param: nn.Parameter
    kind: str  # "linear", "conv1d" or "mha" (the in_proj_weight of an nn.MultiheadAttention)
    L: torch.Tensor
    R: torch.Tensor
    layout: str
    rank: int  # the (padded) inner size the kernel sees
    shared: bool  # the weight's storage is shared with another parameter (no pointer swaps)
    delta_bound: float  # >= max |scale * (L @ R)|: with max |W0| it proves that no result overflows

    @property
    def amx(self) -> bool:
        return self.layout == "vnni"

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


def is_conv1d(module: nn.Module) -> bool:
    # transformers.pytorch_utils.Conv1D, recognized without importing transformers (slow to import).
    return (
        type(module).__name__ == "Conv1D"
        and hasattr(module, "nf")
        and isinstance(getattr(module, "weight", None), torch.Tensor)
    )


def layer_of(module: nn.Module) -> tuple[str, torch.Tensor | None] | None:
    """(kind, the weight a LoRA pair at this module adapts) for the layers CORAL merges, else None."""
    if isinstance(module, nn.MultiheadAttention):
        return "mha", module.in_proj_weight  # None where q, k, v have their own sizes (kdim/vdim)
    if is_conv1d(module):
        weight = module.weight
        return "conv1d", weight if isinstance(weight, torch.Tensor) else None
    if isinstance(module, nn.Linear):
        return "linear", module.weight
    return None


def unsupported_layer_error(path: str, what: str, fix: str | None = None) -> UnsupportedLayerError:
    return UnsupportedLayerError(f"LoRA target {path!r} {what}; {SUPPORTED}", field=path, fix=fix)


def check_mergeable(
    label: str, lora: Mapping[str, tuple[torch.Tensor, torch.Tensor]], full: Mapping[str, Mapping[str, torch.Tensor]]
) -> None:
    """The checks of :func:`validate` that need no model (``import_peft`` runs them before it writes anything)."""
    for path in sorted(lora):
        a, b = lora[path]
        if a.dim() != 2 or b.dim() != 2:
            raise unsupported_layer_error(
                path,
                f"of {label!r} has factors A {list(a.shape)} and B {list(b.shape)}, not 2-D matrices: it adapts a "
                "convolution (PEFT's lora.Conv1d/Conv2d/Conv3d)",
                fix="Leave convolutions out of target_modules (or list them in modules_to_save) and train again.",
            )
        if not (a.is_floating_point() and b.is_floating_point()):
            raise ExpertValidationError(f"LoRA target {path!r}: factors must be floating point", field=path)
        if not (bool(torch.isfinite(a).all()) and bool(torch.isfinite(b).all())):
            raise NonFiniteError(f"LoRA target {path!r}: A or B holds NaN or Inf", field=path)
    ranks = {a.shape[0] for a, _ in lora.values()}
    if len(ranks) > 1:
        raise RankMismatchError(f"expert {label!r}: ranks {sorted(ranks)} disagree (one rank per expert)", field="rank")
    saved_paths = sorted(full)
    for path in lora:
        inside = [s for s in saved_paths if path == s or path.startswith(s + ".")]
        if inside:
            raise ExpertValidationError(
                f"expert {label!r}: LoRA target {path!r} lies inside saved module {inside[0]!r}",
                field=path,
                fix="A module is either adapted by LoRA or saved whole, not both.",
            )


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


def validate(
    expert: Expert,
    *,
    model: nn.Module,
    module_of: Callable[[str], nn.Module | None],
    backbone_hash: str | None,
    factors: Factors,
) -> Plan:
    """Validate all of ``expert`` against ``model`` and build its plan; raises before anything is written."""
    _check_expert(expert, backbone_hash)
    _check_matches_model(expert, model, module_of)
    storages = _storage_users(model)
    device: torch.device | None = None
    targets: list[Target] = []
    for path in sorted(expert.lora):
        a, b = expert.lora[path]
        kind, weight = _target_weight(path, a, b, model, module_of)
        if device is None:
            device = weight.device
        shared = storages.get(weight.untyped_storage().data_ptr(), 0) > 1
        targets.append(factors(path, kind, weight, a, b, shared, float(expert.scale)))
    saved = [s for module_path in sorted(expert.full) for s in _saved_values(expert, module_path, model, module_of)]
    assert device is not None
    return Plan(expert=expert, device=device, targets=targets, saved=saved, scale=float(expert.scale))


def _check_expert(expert: Expert, backbone_hash: str | None) -> None:
    """What needs no model beyond its backbone hash: the backbone, LoRA present, alpha, one rank, mergeable factors."""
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
        raise ExpertValidationError(
            f"expert {label!r} has no alpha, so its scale is unknown",
            field="alpha",
            fix="Give alpha in the expert's metadata (PEFT's lora_alpha).",
        )
    ranks = {a.shape[0] for a, _ in expert.lora.values()}
    if len(ranks) != 1 or (meta.rank is not None and ranks != {meta.rank}):
        raise RankMismatchError(
            f"expert {label!r}: ranks {sorted(ranks)} disagree with its rank {meta.rank}", field="rank"
        )
    check_mergeable(label, expert.lora, expert.full)


def _check_matches_model(expert: Expert, model: nn.Module, module_of: Callable[[str], nn.Module | None]) -> None:
    # Said once for the whole expert: listing every missing target of another architecture would help nobody.
    if not any(module_of(path) is not None for path in expert.lora):
        example = sorted(expert.lora)[0]
        raise TargetNotFoundError(
            f"expert {expert.label!r} matches no module of this {type(model).__name__}: none of its "
            f"{len(expert.lora)} targets exist (e.g. {example!r})",
            field="lora",
            fix="The expert was trained on another architecture; check its backbone hash and target module paths.",
        )


def _storage_users(model: nn.Module) -> dict[int, int]:
    """Storage pointer -> how many of the model's parameters live in it (tied weights share one)."""
    storages: dict[int, int] = {}
    for p in model.parameters():
        ptr = p.untyped_storage().data_ptr()
        storages[ptr] = storages.get(ptr, 0) + 1
    return storages


def _target_weight(
    path: str, a: torch.Tensor, b: torch.Tensor, model: nn.Module, module_of: Callable[[str], nn.Module | None]
) -> tuple[str, nn.Parameter]:
    """(kind, the weight the LoRA pair at ``path`` adapts), once the module and the factors' shapes fit."""
    module = module_of(path)
    if module is None:
        raise missing_target_error(model, path, "LoRA target")
    layer = layer_of(module)
    if layer is None:
        raise unsupported_layer_error(
            path,
            f"is a {type(module).__module__}.{type(module).__name__}",
            fix=(
                "The model already carries PEFT layers: pass the base model (or merge_and_unload() first)."
                if hasattr(module, "base_layer")
                else None
            ),
        )
    kind, weight = layer
    if kind == "mha" and weight is None:
        raise unsupported_layer_error(
            path,
            "is an nn.MultiheadAttention whose query, key and value have their own sizes (kdim/vdim), so it "
            "has no packed in_proj_weight (PEFT adapts only the packed form)",
        )
    if not isinstance(weight, nn.Parameter) or weight.dim() != 2 or not weight.is_floating_point():
        raise UnsupportedLayerError(
            f"LoRA target {path!r} has a weight of dtype {getattr(weight, 'dtype', None)}; "
            "merging needs a floating-point 2-D weight",
            field=path,
        )
    out_f, in_f = (weight.shape[1], weight.shape[0]) if kind == "conv1d" else (weight.shape[0], weight.shape[1])
    if tuple(a.shape) != (a.shape[0], in_f) or tuple(b.shape) != (out_f, a.shape[0]):
        what = "an nn.MultiheadAttention's in_proj_weight (q, k, v stacked) with" if kind == "mha" else "a layer with"
        raise ShapeMismatchError(
            f"LoRA target {path!r}: A {list(a.shape)} and B {list(b.shape)} do not fit {what} "
            f"in_features={in_f}, out_features={out_f} (expected A [r, {in_f}], B [{out_f}, r])",
            field=path,
            fix="The expert was trained on another architecture or size: check its backbone hash.",
        )
    return kind, weight


def _saved_values(
    expert: Expert, module_path: str, model: nn.Module, module_of: Callable[[str], nn.Module | None]
) -> list[Saved]:
    """The expert's tensors of one saved module, checked against the model's and cast to their dtype/device."""
    module = module_of(module_path)
    if module is None:
        raise missing_target_error(model, module_path, "saved module")
    state: dict[str, torch.Tensor] = dict(module.named_parameters(recurse=True))
    state.update(dict(module.named_buffers(recurse=True)))
    saved: list[Saved] = []
    for name, value in sorted(expert.full[module_path].items()):
        current = state.get(name)
        if current is None:
            raise TargetNotFoundError(
                f"saved module {module_path!r} has no parameter {name!r} (it has {sorted(state)[:8]})",
                field=f"{module_path}.{name}",
            )
        if tuple(current.shape) != tuple(value.shape):
            raise ShapeMismatchError(
                f"saved module {module_path!r}: {name!r} is {list(value.shape)} in the expert"
                f" but {list(current.shape)} in the model",
                field=f"{module_path}.{name}",
            )
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise NonFiniteError(
                f"saved module {module_path!r}: {name!r} holds NaN or Inf", field=f"{module_path}.{name}"
            )
        owner_path, _, attr = f"{module_path}.{name}".rpartition(".")
        owner = module_of(owner_path)
        assert owner is not None
        cast = value.detach().to(device=current.device, dtype=current.dtype).contiguous()
        saved.append(Saved(module_path=module_path, name=name, owner=owner, attr=attr, value=cast))
    return saved
