"""A minimal LoRA wrapper for training experts, written out in the CORAL expert format.

Why not PEFT's ``get_peft_model`` here: the policy is tiny and training runs
hundreds of short jobs on two CPU cores, where PEFT's wrapping and state-dict
plumbing cost more than the model; the maths is the same (PEFT's defaults:
``A`` Kaiming-uniform, ``B`` zero, ``scale = alpha / r``), and the file written
is our format, read back by ``manager.load_expert`` and merged by
``manager.ExpertManager`` exactly like an expert imported from PEFT.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from manager.errors import TargetNotFoundError
from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX, ExpertMetadata, target_matches

DEFAULT_RANK = 16
DEFAULT_ALPHA = 32.0


class LoraLinear(nn.Module):
    """``base(x) + scale * x A^T B^T`` with the base frozen."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float) -> None:
        super().__init__()
        self.base = base
        base.requires_grad_(False)
        self.rank = rank
        self.scale = alpha / rank
        self.lora_A = nn.Parameter(torch.empty(rank, base.in_features))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, rank))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + F.linear(F.linear(x, self.lora_A), self.lora_B) * self.scale


def inject_lora(
    model: nn.Module, targets: Sequence[str], *, rank: int = DEFAULT_RANK, alpha: float = DEFAULT_ALPHA
) -> dict[str, LoraLinear]:
    """Replace every ``nn.Linear`` whose path matches a target (PEFT's suffix rule); freeze the rest."""
    model.requires_grad_(False)
    paths = [
        n for n, m in model.named_modules() if isinstance(m, nn.Linear) and any(target_matches(n, t) for t in targets)
    ]
    if not paths:
        raise TargetNotFoundError(f"no nn.Linear in the model matches targets {list(targets)}", field="target_modules")
    wrapped: dict[str, LoraLinear] = {}
    for path in paths:
        parent_path, _, leaf = path.rpartition(".")
        parent = model.get_submodule(parent_path) if parent_path else model
        layer = LoraLinear(getattr(parent, leaf), rank, alpha)
        setattr(parent, leaf, layer)
        wrapped[path] = layer
    return wrapped


def lora_parameters(wrapped: dict[str, LoraLinear]) -> Iterator[nn.Parameter]:
    for layer in wrapped.values():
        yield layer.lora_A
        yield layer.lora_B


def lora_tensors(wrapped: dict[str, LoraLinear]) -> dict[str, np.ndarray]:
    """The expert's tensors, named by the format module's rule (``<path>.lora_A`` / ``<path>.lora_B``)."""
    out: dict[str, np.ndarray] = {}
    for path, layer in wrapped.items():
        out[path + LORA_A_SUFFIX] = layer.lora_A.detach().cpu().float().numpy().copy()
        out[path + LORA_B_SUFFIX] = layer.lora_B.detach().cpu().float().numpy().copy()
    return out


def write_lora_expert(
    path: str | os.PathLike[str],
    tensors: dict[str, np.ndarray],
    *,
    task_instruction: str,
    backbone_hash: str,
    rank: int,
    alpha: float,
    targets: Sequence[str],
    name: str | None = None,
    tags: Sequence[str] = (),
) -> Path:
    """Write the expert in the CORAL format (validated like an upload, atomic); see :mod:`sim_eval.compat`."""
    meta = ExpertMetadata(
        task_instruction=task_instruction,
        backbone_hash=backbone_hash,
        rank=rank,
        alpha=float(alpha),
        target_modules=tuple(sorted(set(targets))),
        dtype="float32",
        name=name,
        tags=tuple(tags),
    )
    return _save(path, tensors, meta)


def _save(path: str | os.PathLike[str], tensors: dict[str, np.ndarray], meta: ExpertMetadata) -> Path:
    from sim_eval.compat import save_expert_tensors

    return save_expert_tensors(Path(path), tensors, meta)
