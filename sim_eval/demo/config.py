"""The demo's task families, their fine-tuning settings from the measured sweep, and the sizes of a run."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from sim_eval.comparison import FineTuneSettings


@dataclass(frozen=True)
class Family:
    """One task family of the demo and how it is fine-tuned."""

    suite: str
    #: Seed of the fine-tuning demonstrations (the tabletop base was pre-trained on seed 0's).
    demo_seed: int
    #: Whether the family's variants want conflicting behaviour under the same observations.
    conflicting: bool
    settings: FineTuneSettings


#: Settings from the measured sweep (``python -m sim_eval.sweep``; docs/sim_eval.md, "Choosing the settings"):
#: per family, the cheapest expert setting (steps, then size) within noise of the best validation
#: success, and likewise the full fine-tuning learning rate at those steps. Every approach of a
#: family trains the same steps per task.
FAMILIES: dict[str, Family] = {
    "coral-tabletop": Family(
        "coral-tabletop",
        demo_seed=1,
        conflicting=False,
        settings=FineTuneSettings(
            steps_per_task=50,
            expert_lr=2e-3,
            full_lr=5e-4,
            rank=4,
            alpha=8.0,
            targets=("q_proj", "k_proj", "v_proj", "o_proj"),
        ),
    ),
    "coral-doors": Family(
        "coral-doors",
        demo_seed=0,
        conflicting=True,
        settings=FineTuneSettings(
            steps_per_task=200,
            expert_lr=4e-3,
            full_lr=5e-4,
            rank=4,
            alpha=8.0,
            targets=("q_proj", "k_proj", "v_proj", "o_proj", "fc1", "fc2"),
        ),
    ),
}


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of one demo run. The defaults are the full demo; :meth:`quick` is the smoke test."""

    families: tuple[str, ...] = ("coral-tabletop", "coral-doors")
    tasks_per_family: int = 0  # 0: every task of each family
    episodes_per_task: int = 30  # demonstrations, pre-training and fine-tuning alike
    d_model: int = 64
    base_steps: int = 1500
    base_batch_size: int = 64
    seeds: tuple[int, ...] = (0, 1, 2)
    eval_episodes: int = 40  # per task and training seed
    workers: int = 2
    settings: dict[str, FineTuneSettings] = field(
        default_factory=lambda: {f.suite: f.settings for f in FAMILIES.values()}
    )

    @classmethod
    def quick(cls) -> DemoConfig:
        small = FineTuneSettings(steps_per_task=15, batch_size=16)
        return cls(
            tasks_per_family=2,
            episodes_per_task=5,
            d_model=32,
            base_steps=60,
            base_batch_size=16,
            seeds=(0, 1),
            eval_episodes=4,
            settings={f: small for f in FAMILIES},
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "settings": {k: v.to_dict() for k, v in self.settings.items()}}
