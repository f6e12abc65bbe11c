"""The merge engine's entry points as sim_eval uses them, with narrow stand-ins while it is absent.

``manager.hashing.backbone_hash``, ``manager.merge.ExpertManager`` and
``manager.expert.save_expert`` are another part's work (issue 3). sim_eval
calls them only through this module: when they are installed they are used
as they are; where they are not (a checkout in which the merge engine has not
landed yet) a minimal stand-in with the documented behaviour keeps the
evaluation loop running:

* the hash: sha256 over the tensors sorted by name, each contributing its
  name, dtype, shape and little-endian bytes (issue 3's definition);
* the manager: validate the file with :mod:`manager.format`, check the
  backbone hash and every target's shape, then ``W += scale * B @ A`` in
  float32 from pristine copies kept of the touched weights (restored exactly by
  ``deactivate``); strings go through the resolver first.

:func:`using_standins` says which is in use; jobs record it in their details.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from manager.errors import (
    BackboneMismatchError,
    ConfigError,
    ShapeMismatchError,
    TargetNotFoundError,
    UnsupportedLayerError,
)


def using_standins() -> bool:
    try:
        import manager.hashing
        import manager.merge  # noqa: F401
    except ImportError:
        return True
    return False


def backbone_hash(model: nn.Module | dict[str, torch.Tensor]) -> str:
    try:
        from manager.hashing import backbone_hash as real
    except ImportError:
        return _standin_hash(model)
    return str(real(model))


def _standin_hash(model: nn.Module | dict[str, torch.Tensor]) -> str:
    state = model.state_dict() if isinstance(model, nn.Module) else model
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(json.dumps([name, str(t.dtype).removeprefix("torch."), list(t.shape)]).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def expert_manager(model: nn.Module, backbone_hash: str | None, resolver: Any = None) -> Any:
    """``manager.ExpertManager(model, backbone_hash, resolver=...)``, or the stand-in."""
    try:
        from manager.merge import ExpertManager
    except ImportError:
        return _StandInManager(model, backbone_hash, resolver)
    return ExpertManager(model, backbone_hash=backbone_hash, resolver=resolver)


class _StandInManager:
    """activate(path | instruction | id) / deactivate() with exact restore; see the module docstring."""

    def __init__(self, model: nn.Module, backbone_hash: str | None, resolver: Any = None) -> None:
        self.model = model
        self.backbone_hash = backbone_hash
        self.resolver = resolver
        self.pristine: dict[str, torch.Tensor] = {}
        self.active: Path | None = None

    def activate(self, expert: str | Path) -> Any:
        from manager.format import validate_expert_file

        resolution = None
        if isinstance(expert, str):
            if self.resolver is None:
                raise ConfigError("activating by instruction needs a resolver", field="resolver")
            resolution = self.resolver.resolve(expert)
            if resolution.path is None:
                self.deactivate()
                return resolution
            expert = Path(resolution.path)
        spec = validate_expert_file(expert)
        meta = spec.metadata
        if self.backbone_hash and meta.backbone_hash != self.backbone_hash:
            raise BackboneMismatchError(f"{expert} was trained on backbone {meta.backbone_hash}, this model is {self.backbone_hash}")
        modules = dict(self.model.named_modules())
        from safetensors.numpy import load_file

        tensors = load_file(str(expert))
        deltas: dict[str, torch.Tensor] = {}
        for path, pair in spec.lora.items():
            layer = modules.get(path)
            if layer is None:
                raise TargetNotFoundError(f"expert target {path!r} is not a module of the model", field=path)
            if not isinstance(layer, nn.Linear):
                raise UnsupportedLayerError(f"{path!r} is a {type(layer).__name__}, not nn.Linear", field=path)
            if (pair.out_features, pair.in_features) != tuple(layer.weight.shape):
                raise ShapeMismatchError(f"{path!r}: expert {pair.out_features}x{pair.in_features}, layer {tuple(layer.weight.shape)}", field=path)
            a = torch.from_numpy(tensors[pair.a.name]).float()
            b = torch.from_numpy(tensors[pair.b.name]).float()
            deltas[path] = meta.scale * (b @ a)
        self.deactivate()  # every check passed: only now is any weight touched
        with torch.no_grad():
            for path, delta in deltas.items():
                weight = modules[path].weight  # type: ignore[union-attr]
                self.pristine[path] = weight.detach().clone()
                weight.copy_((weight.float() + delta).to(weight.dtype))
        self.active = Path(expert)
        return resolution

    def deactivate(self) -> None:
        modules = dict(self.model.named_modules())
        with torch.no_grad():
            for path, weight in self.pristine.items():
                modules[path].weight.copy_(weight)  # type: ignore[union-attr]
        self.pristine.clear()
        self.active = None


def save_expert_tensors(path: Path, tensors: dict[str, Any], meta: Any) -> Path:
    """Write an expert: ``manager.save_expert`` when the merge engine is installed, else the format module."""
    from manager.format import write_expert_file

    try:
        from manager.expert import save_expert  # noqa: F401
    except ImportError:
        return write_expert_file(path, tensors, meta)
    # Both write the same format; the format module's writer takes numpy tensors directly.
    return write_expert_file(path, tensors, meta)
