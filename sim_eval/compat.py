"""The merge engine's entry points as sim_eval uses them (one place, so the calls stay uniform).

``manager.hashing.backbone_hash``, ``manager.merge.ExpertManager`` and
``manager.expert.save_expert`` belong to the merge engine; sim_eval
adds nothing to them, it only adapts its numpy LoRA tensors to ``Expert``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from manager.format import LORA_A_SUFFIX, LORA_B_SUFFIX, ExpertMetadata


def backbone_hash(model: nn.Module | dict[str, torch.Tensor] | str | os.PathLike[str]) -> str:
    """``manager.backbone_hash``: the content hash ``coral backbone-hash`` prints."""
    from manager.hashing import backbone_hash as _hash

    return str(_hash(model))


def expert_manager(model: nn.Module, backbone_hash: str | None, resolver: Any = None) -> Any:
    """``manager.ExpertManager(model, backbone_hash, resolver=...)``."""
    from manager.merge import ExpertManager

    return ExpertManager(model, backbone_hash=backbone_hash, resolver=resolver)


def save_expert_tensors(path: Path, tensors: dict[str, np.ndarray], meta: ExpertMetadata) -> Path:
    """Write LoRA tensors named ``<module>.lora_A`` / ``<module>.lora_B`` with ``manager.save_expert``."""
    from manager.expert import Expert, save_expert

    lora: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    for name, a in tensors.items():
        if name.endswith(LORA_A_SUFFIX):
            module = name[: -len(LORA_A_SUFFIX)]
            lora[module] = (
                torch.from_numpy(np.ascontiguousarray(a)),
                torch.from_numpy(np.ascontiguousarray(tensors[module + LORA_B_SUFFIX])),
            )
    return Path(save_expert(Expert(metadata=meta, lora=lora), path))
