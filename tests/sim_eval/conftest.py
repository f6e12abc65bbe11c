"""sim_eval test settings: one torch thread, and EGL for offscreen rendering.

MuJoCo fixes its GL backend when it is first imported, so the choice is made
here, before any test module imports ``mujoco`` directly.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch

torch.set_num_threads(1)


# ---------------------------------------------------------------------------- a tiny trained library
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

#: A model small enough to pre-train in seconds; its experts still target both encoder and head.
SMALL = {"d_model": 32, "n_heads": 2, "encoder_layers": 1, "head_layers": 1}


@dataclass
class Trained:
    base: Path
    backbone: str
    experts: dict[str, Path]
    instructions: dict[str, str]


def train_tiny_library(
    root: Path, tasks: list[str], *, base_steps: int, expert_steps: int, seed: int | None = None
) -> Trained:
    """Demonstrations, a base and one rank-16 expert per task, written as real files under ``root``."""
    from sim_eval.compat import backbone_hash
    from sim_eval.demonstrations import record_demos
    from sim_eval.lora import write_lora_expert
    from sim_eval.policy import save_policy
    from sim_eval.train import train_base, train_expert

    demos = record_demos(tasks=tasks, episodes_per_task=4)
    extra = {} if seed is None else {"seed": seed}
    base, _ = train_base(demos, steps=base_steps, batch_size=32, lr=3e-3, **extra, **SMALL)  # type: ignore[arg-type]
    base_path = save_policy(base, root / "base.safetensors")
    h = backbone_hash(base)
    experts, instructions = {}, {}
    for task in tasks:
        ex = train_expert(base, demos, task, steps=expert_steps, batch_size=32, rank=16, alpha=32)
        experts[task] = write_lora_expert(
            root / f"{task}.safetensors",
            ex.tensors,
            task_instruction=ex.instruction,
            backbone_hash=h,
            rank=ex.rank,
            alpha=ex.alpha,
            targets=ex.targets,
            name=task,
        )
        instructions[task] = ex.instruction
    return Trained(base_path, h, experts, instructions)
