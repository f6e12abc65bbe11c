"""Factories for test data: real expert files in our format, built with numpy only."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from manager.format import ExpertMetadata, write_expert_file


def fake_backbone_hash(label: str = "backbone") -> str:
    """A well-formed backbone hash (64 hex) for catalog tests that need no real model."""
    return hashlib.sha256(label.encode()).hexdigest()


def make_expert_file(
    path: Path,
    *,
    instruction: str = "put the bowl on the plate",
    backbone_hash: str | None = None,
    rank: int = 4,
    alpha: float = 8.0,
    targets: Sequence[str] = ("encoder.layers.0.attn.q_proj", "encoder.layers.0.attn.v_proj"),
    in_features: int = 32,
    out_features: int = 32,
    modules_to_save: Sequence[str] = (),
    seed: int = 0,
    header_metadata: bool = True,
    extra_bytes: int = 0,
) -> Path:
    """Write a valid expert file; ``extra_bytes`` pads it with one more saved tensor."""
    rng = np.random.default_rng(seed)
    tensors: dict[str, np.ndarray] = {}
    for t in targets:
        tensors[f"{t}.lora_A"] = rng.standard_normal((rank, in_features)).astype(np.float32) * 0.01
        tensors[f"{t}.lora_B"] = rng.standard_normal((out_features, rank)).astype(np.float32) * 0.01
    saved = list(modules_to_save)
    for m in saved:
        tensors[f"{m}.weight"] = rng.standard_normal((out_features, in_features)).astype(np.float32)
    if extra_bytes:
        saved.append("padding")
        tensors["padding.weight"] = np.zeros(max(1, extra_bytes // 4), dtype=np.float32)
    meta = ExpertMetadata(
        task_instruction=instruction if header_metadata else None,
        backbone_hash=(backbone_hash or fake_backbone_hash()) if header_metadata else None,
        rank=rank if header_metadata else None,
        alpha=alpha if header_metadata else None,
        modules_to_save=tuple(saved),
    )
    return write_expert_file(path, tensors, meta)
