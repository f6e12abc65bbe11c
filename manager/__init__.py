"""CORAL Manager: the robot side of CORAL Registry.

Public names are imported lazily, so ``import manager.format`` (numpy only) and
``import manager`` never pull torch, httpx or sentence-transformers until a name
that needs them is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from manager.errors import *  # noqa: F403  (the error hierarchy is part of the public API)
from manager.errors import CoralError

__all__ = [
    "CoralError",
    "Expert",
    "ExpertCache",
    "ExpertManager",
    "InstructionRouter",
    "RegistryClient",
    "backbone_hash",
    "export_peft",
    "import_peft",
    "load_expert",
    "save_expert",
]

_LAZY = {
    "Expert": "manager.expert",
    "load_expert": "manager.loading",
    "save_expert": "manager.expert",
    "export_peft": "manager.peft",
    "import_peft": "manager.peft",
    "ExpertManager": "manager.merge",
    "backbone_hash": "manager.hashing",
    "InstructionRouter": "manager.router",
    "RegistryClient": "manager.client",
    "ExpertCache": "manager.cache",
}

if TYPE_CHECKING:  # pragma: no cover
    from manager.cache import ExpertCache
    from manager.client import RegistryClient
    from manager.expert import Expert, save_expert
    from manager.hashing import backbone_hash
    from manager.loading import load_expert
    from manager.merge import ExpertManager
    from manager.peft import export_peft, import_peft
    from manager.router import InstructionRouter


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'manager' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
