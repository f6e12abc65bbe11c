"""A small policy in the shape of the paper's VLA: a "VLM" encoder plus an attention action head.

::

    instruction words ──tokenizer──► token_embed + pos ─┐
                                                        ├─► encoder.layers[i] (self-attention, MLP) ─► context
    state ──split per object──► obs_proj + slot_embed ──┘
    action_head.queries (one per chunk step) ─► action_head.layers[i] (attention over [context; queries], MLP)
                                              ─► action_head.out ─► action chunk [chunk, action_dim]

Every attention projection is an ``nn.Linear`` at a stable path, so LoRA targets
in both parts are addressable the way CORAL experts name them:
``encoder.layers.0.attn.q_proj`` ... ``action_head.layers.1.attn.o_proj``
(:data:`LORA_TARGETS` are their short names, matched as path suffixes).

The whole model is ~0.5M parameters with the default config, which trains on
two shared CPU cores in minutes. Checkpoints are safetensors files whose header
metadata holds the :class:`PolicyConfig`, so a file alone rebuilds the model;
their tensors are the model's state dict, so ``manager.backbone_hash`` of the
file and of the loaded model agree.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from manager.errors import ConfigError, FormatError
from manager.text import normalize_instruction

CONFIG_KEY = "coral_policy_config"
PAD, UNK = "<pad>", "<unk>"
#: Short names of the LoRA targets (PEFT-style suffix match): q, k, v, o of every attention layer.
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj")


# ============================================================================ tokenizer
class Tokenizer:
    """Word-level tokenizer over a fixed vocabulary (the suite's instructions).

    Instructions are normalized with :func:`manager.text.normalize_instruction`
    (the registry's and router's rule) and split on spaces; unknown words map
    to ``<unk>`` so a paraphrase never crashes the policy.
    """

    def __init__(self, vocab: Sequence[str], max_tokens: int) -> None:
        if not vocab or vocab[0] != PAD or UNK not in vocab:
            raise ConfigError("a vocabulary must start with '<pad>' and contain '<unk>'", field="vocab")
        self.vocab = list(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}
        self.max_tokens = max_tokens

    @staticmethod
    def build_vocab(instructions: Sequence[str]) -> list[str]:
        words = sorted({w for text in instructions for w in normalize_instruction(text).split()})
        return [PAD, UNK, *words]

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(ids [B, T], pad_mask [B, T])`` with ``pad_mask`` True at padding."""
        ids = torch.zeros((len(texts), self.max_tokens), dtype=torch.long)
        for row, text in enumerate(texts):
            words = normalize_instruction(text).split()[: self.max_tokens]
            if not words:
                raise ConfigError("an instruction must contain at least one word", field="instruction")
            ids[row, : len(words)] = torch.tensor([self.index.get(w, 1) for w in words])
        return ids, ids == 0


# ============================================================================ config
@dataclass
class PolicyConfig:
    """Everything needed to rebuild the architecture (stored in every checkpoint)."""

    vocab: list[str] = field(default_factory=lambda: [PAD, UNK])
    max_tokens: int = 16
    obs_tokens: int = 4
    obs_token_dim: int = 4
    obs_scale: float = 1.0 / 0.3  # positions and velocities are ~0.3 at most: scale to ~1
    #: Add each object's (x, y) relative to the first object (the agent) to its token: pushing is
    #: relative geometry, and giving it directly saves the tiny model most of its training.
    relative_features: bool = True
    action_dim: int = 2
    chunk: int = 8
    d_model: int = 128
    n_heads: int = 4
    encoder_layers: int = 2
    head_layers: int = 2
    mlp_ratio: int = 2

    @property
    def state_dim(self) -> int:
        return self.obs_tokens * self.obs_token_dim

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        data = json.loads(text)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise FormatError(f"policy config has unknown keys {unknown}", field=CONFIG_KEY, fix="Upgrade sim_eval.")
        return cls(**data)


# ============================================================================ modules
class Attention(nn.Module):
    """Multi-head attention with separate q/k/v/o ``nn.Linear`` projections (LoRA-addressable)."""

    def __init__(self, d_model: int, n_heads: int) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ConfigError(f"d_model {d_model} is not divisible by n_heads {n_heads}", field="n_heads")
        self.n_heads = n_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.o_proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, key_padding: torch.Tensor | None = None) -> torch.Tensor:
        b, t, d = x.shape
        s = memory.shape[1]
        h = self.n_heads
        q = self.q_proj(x).view(b, t, h, d // h).transpose(1, 2)
        k = self.k_proj(memory).view(b, s, h, d // h).transpose(1, 2)
        v = self.v_proj(memory).view(b, s, h, d // h).transpose(1, 2)
        mask = None
        if key_padding is not None:
            mask = (~key_padding)[:, None, None, :]  # True = attend
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.o_proj(out.transpose(1, 2).reshape(b, t, d))


class MLP(nn.Module):
    def __init__(self, d_model: int, ratio: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(d_model, d_model * ratio)
        self.fc2 = nn.Linear(d_model * ratio, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block; ``memory=None`` is self-attention."""

    def __init__(self, d_model: int, n_heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = Attention(d_model, n_heads)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = MLP(d_model, mlp_ratio)

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor | None = None, key_padding: torch.Tensor | None = None
    ) -> torch.Tensor:
        h = self.norm1(x)
        mem = h if memory is None else torch.cat([memory, h], dim=1)
        x = x + self.attn(h, mem, key_padding)
        return x + self.mlp(self.norm2(x))


class Encoder(nn.Module):
    """The "VLM": attention over instruction tokens and observation tokens together."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.token_embed = nn.Embedding(len(cfg.vocab), d, padding_idx=0)
        self.pos_embed = nn.Parameter(torch.randn(cfg.max_tokens, d) * 0.02)
        self.obs_proj = nn.Linear(cfg.obs_token_dim + (2 if cfg.relative_features else 0), d)
        self.slot_embed = nn.Parameter(torch.randn(cfg.obs_tokens, d) * 0.02)
        self.layers = nn.ModuleList(Block(d, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.encoder_layers))
        self.norm = nn.LayerNorm(d)

    def forward(self, ids: torch.Tensor, pad: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = ids.shape[0]
        words = self.token_embed(ids) + self.pos_embed[: ids.shape[1]]
        objs = state.view(b, self.cfg.obs_tokens, self.cfg.obs_token_dim) * self.cfg.obs_scale
        if self.cfg.relative_features:
            objs = torch.cat([objs, objs[:, :, :2] - objs[:, :1, :2]], dim=-1)
        obs = self.obs_proj(objs) + self.slot_embed
        x = torch.cat([words, obs], dim=1)
        key_padding = torch.cat(
            [pad, torch.zeros((b, self.cfg.obs_tokens), dtype=torch.bool, device=pad.device)], dim=1
        )
        for layer in self.layers:
            x = layer(x, None, key_padding)
        return self.norm(x), key_padding


class ActionHead(nn.Module):
    """Action-chunk decoder: learned queries attend to the encoder's context and to each other."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.queries = nn.Parameter(torch.randn(cfg.chunk, d) * 0.02)
        self.layers = nn.ModuleList(Block(d, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.head_layers))
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, cfg.action_dim)

    def forward(self, context: torch.Tensor, key_padding: torch.Tensor) -> torch.Tensor:
        b = context.shape[0]
        x = self.queries.unsqueeze(0).expand(b, -1, -1)
        padding = torch.cat(
            [key_padding, torch.zeros((b, self.cfg.chunk), dtype=torch.bool, device=key_padding.device)], dim=1
        )
        for layer in self.layers:
            x = layer(x, context, padding)
        return self.out(self.norm(x))


class CoralPolicy(nn.Module):
    """``encoder`` + ``action_head``; ``forward(ids, pad, state) -> actions [B, chunk, action_dim]``."""

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.tokenizer = Tokenizer(cfg.vocab, cfg.max_tokens)
        self.encoder = Encoder(cfg)
        self.action_head = ActionHead(cfg)

    def forward(self, ids: torch.Tensor, pad: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        context, key_padding = self.encoder(ids, pad, state)
        return self.action_head(context, key_padding)

    @torch.no_grad()
    def act(self, instructions: Sequence[str], states: np.ndarray) -> np.ndarray:
        """Action chunks ``[B, chunk, action_dim]`` for a batch of (instruction, state)."""
        ids, pad = self.tokenizer.encode(instructions)
        device = next(self.parameters()).device
        state = torch.as_tensor(np.asarray(states, dtype=np.float32), device=device)
        if state.ndim != 2 or state.shape[1] != self.cfg.state_dim:
            raise ValueError(f"states must be [B, {self.cfg.state_dim}], got {list(state.shape)}")
        out = self(ids.to(device), pad.to(device), state)
        return np.clip(out.float().cpu().numpy(), -1.0, 1.0)

    def lora_target_paths(self) -> list[str]:
        """Full paths of every LoRA target in both parts (what an expert's tensors are named after)."""
        return [n for n, m in self.named_modules() if isinstance(m, nn.Linear) and n.rsplit(".", 1)[-1] in LORA_TARGETS]


def build_policy(instructions: Sequence[str], *, seed: int = 0, **overrides: Any) -> CoralPolicy:
    """A freshly initialised policy whose vocabulary covers ``instructions``."""
    vocab = Tokenizer.build_vocab(instructions)
    longest = max(len(normalize_instruction(t).split()) for t in instructions)
    cfg = PolicyConfig(vocab=vocab, max_tokens=max(longest, overrides.pop("max_tokens", 0), 1), **overrides)
    torch.manual_seed(seed)
    return CoralPolicy(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# ============================================================================ checkpoints
def save_policy(model: CoralPolicy, path: str | os.PathLike[str]) -> Path:
    """Write the model as safetensors (config in the header), atomically."""
    from safetensors.torch import save

    from manager.fs import atomic_write

    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    data = save(state, metadata={CONFIG_KEY: model.cfg.to_json(), "format": "coral-policy"})
    return atomic_write(path, data)


def load_policy(path: str | os.PathLike[str], *, map_location: str = "cpu") -> CoralPolicy:
    """Rebuild a policy from a file written by :func:`save_policy`."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise ConfigError(
            f"no policy checkpoint at {path}", field="base_model", fix="Train one with `coral-eval train-base`."
        )
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
        state = load_file(str(path), device=map_location)
    except Exception as exc:
        raise FormatError(f"{path} is not a readable safetensors checkpoint ({exc})", field="base_model") from exc
    if CONFIG_KEY not in meta:
        raise FormatError(
            f"{path} has no {CONFIG_KEY!r} in its header: it was not written by sim_eval.policy.save_policy",
            field="base_model",
        )
    model = CoralPolicy(PolicyConfig.from_json(meta[CONFIG_KEY]))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise FormatError(f"{path}: missing tensors {missing[:5]}, unexpected {unexpected[:5]}", field="base_model")
    return model.eval()


def file_nbytes(path: str | os.PathLike[str]) -> int:
    return os.path.getsize(path)


def parameter_bytes(model: nn.Module) -> int:
    return sum(p.numel() * p.element_size() for p in model.parameters())
