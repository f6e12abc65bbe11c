"""The base model's values that experts replace, kept so that the base comes back bit for bit.

Pristine copies of merged weights (``W0``, copied from the base weights the first time an expert
touches a target and never written after) with their largest magnitude, and the original tensors
of the saved modules an active expert replaced.
"""

from __future__ import annotations

import torch
from torch import nn

from manager.merge.plan import Plan, Target


class Originals:
    """What the model held before any expert: ``pristine[path]`` (W0) and the active expert's replaced tensors."""

    def __init__(self) -> None:
        self.pristine: dict[str, torch.Tensor] = {}  # target path -> W0 (never written after creation)
        self._pristine_absmax: dict[str, float] = {}  # target path -> max |W0| (NaN where W0 has NaN)
        self._saved_originals: dict[tuple[str, str], torch.Tensor] = {}

    @property
    def nbytes(self) -> int:
        """Memory held by the pristine copies (only the tensors experts touched so far) and saved originals."""
        return sum(t.numel() * t.element_size() for t in self.pristine.values()) + sum(
            t.numel() * t.element_size() for t in self._saved_originals.values()
        )

    def pristine_of(self, target: Target) -> torch.Tensor:
        w0 = self.pristine.get(target.path)
        if w0 is None:
            w0 = target.param.detach().clone(memory_format=torch.contiguous_format)
            self.pristine[target.path] = w0
        return w0

    def absmax(self, target: Target) -> float:
        value = self._pristine_absmax.get(target.path)
        if value is None:
            lo, hi = torch.aminmax(self.pristine_of(target))  # one read, no temporary; NaN propagates
            value = float(torch.maximum(hi.abs(), lo.abs()).double())
            self._pristine_absmax[target.path] = value
        return value

    def put_saved(self, plan: Plan) -> None:
        """Set the plan's saved-module values, keeping the tensors they replace to restore later."""
        for s in plan.saved:
            self._saved_originals[(s.module_path, s.name)] = _get(s.owner, s.attr)
            _set(s.owner, s.attr, s.value)

    def restore_saved(self, plan: Plan) -> None:
        """Put back the tensors that :meth:`put_saved` replaced for ``plan``."""
        for s in plan.saved:
            _set(s.owner, s.attr, self._saved_originals.pop((s.module_path, s.name)))


def _get(owner: nn.Module, attr: str) -> torch.Tensor:
    value = getattr(owner, attr)
    return value.data if isinstance(value, nn.Parameter) else value


def _set(owner: nn.Module, attr: str, value: torch.Tensor) -> None:
    current = getattr(owner, attr)
    if isinstance(current, nn.Parameter):
        current.data = value
    else:
        owner._buffers[attr] = value
