"""Seeded rollouts of a chunking policy, several episodes in lockstep so one forward serves them all.

The runner speaks to policies through :class:`ChunkPolicy` only, so a policy in
this process (:class:`TorchChunkPolicy`), or one behind a policy server (the
openpi-style client), plugs in the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from sim_eval.suites import Env, Suite


class ChunkPolicy(Protocol):
    """Maps a batch of (instruction, observation) to action chunks ``[B, H, action_dim]``."""

    def predict(self, instructions: Sequence[str], observations: Sequence[dict[str, np.ndarray]]) -> np.ndarray: ...


class TorchChunkPolicy:
    """Adapter from :class:`sim_eval.policy.CoralPolicy` (state observations) to :class:`ChunkPolicy`."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def predict(self, instructions: Sequence[str], observations: Sequence[dict[str, np.ndarray]]) -> np.ndarray:
        states = np.stack([o["state"] for o in observations])
        return np.asarray(self.model.act(list(instructions), states))


class ZeroPolicy:
    """Does nothing: the floor every task must fail at."""

    def __init__(self, action_dim: int = 2, chunk: int = 1) -> None:
        self.shape = (chunk, action_dim)

    def predict(self, instructions: Sequence[str], observations: Sequence[dict[str, np.ndarray]]) -> np.ndarray:
        return np.zeros((len(observations), *self.shape))


@dataclass(frozen=True)
class EpisodeResult:
    seed: int
    success: bool
    steps: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def rollout(
    suite: Suite,
    task: str,
    seeds: Sequence[int],
    policy: ChunkPolicy,
    *,
    execute: int = 4,
    env_options: dict[str, Any] | None = None,
) -> list[EpisodeResult]:
    """Run one episode per seed; every ``execute`` steps each live episode gets a fresh chunk.

    Receding horizon: of each predicted chunk the first ``execute`` actions are
    run, then the policy re-plans from the new state. Episodes end on success
    or at the task's time limit; the result is in the order of ``seeds``.
    """
    envs: list[Env] = [suite.make_env(task, int(s), **(env_options or {})) for s in seeds]
    try:
        obs = [env.reset() for env in envs]
        live = [not env.success for env in envs]
        steps = [0] * len(envs)
        instruction = envs[0].instruction if envs else ""
        while any(live):
            idx = [i for i, alive in enumerate(live) if alive]
            chunks = policy.predict([instruction] * len(idx), [obs[i] for i in idx])
            for row, i in enumerate(idx):
                for action in chunks[row][:execute]:
                    obs[i], _, done, _ = envs[i].step(action)
                    steps[i] += 1
                    if done:
                        live[i] = False
                        break
        return [EpisodeResult(int(s), bool(env.success), n) for s, env, n in zip(seeds, envs, steps, strict=True)]
    finally:
        for env in envs:
            env.close()
