"""Demonstrations recorded from the scripted oracles, saved as one ``.npz``.

Each sample is ``(state s_t, task, clean oracle actions a_t .. a_{t+H-1})``:
the label is an action *chunk*, as the policy predicts. Episodes are recorded
DART-style: the executed action is the oracle's plus Gaussian noise (a random
level per episode) while the label stays the oracle's clean action, so the
demonstrations visit the off-course states a learned policy will drift into,
and show how to recover from them. Only successful episodes are kept.

Demonstration seeds live in ``[0, EVAL_SEED_BASE)`` and evaluation seeds above
it, so no policy is ever evaluated on a start state it was trained on.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from manager.errors import ConfigError, FormatError
from manager.fs import atomic_write
from sim_eval.suites import Suite, get_suite

EVAL_SEED_BASE = 10_000_000
DEFAULT_CHUNK = 8


@dataclass
class DemoSet:
    """Flat arrays of samples plus the task table they index into."""

    states: np.ndarray  # [N, state_dim] float32
    actions: np.ndarray  # [N, chunk, action_dim] float32
    task_ids: np.ndarray  # [N] int32, index into task_names
    episode_ids: np.ndarray  # [N] int32
    task_names: list[str]
    instructions: list[str]
    suite: str
    suite_version: str
    meta: dict[str, object] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def chunk(self) -> int:
        return int(self.actions.shape[1])

    def subset(self, tasks: Sequence[str]) -> DemoSet:
        """Only the samples of ``tasks`` (the task table is kept whole, so ids stay valid)."""
        unknown = sorted(set(tasks) - set(self.task_names))
        if unknown:
            raise ConfigError(
                f"the demonstrations hold no task {unknown}", field="tasks", fix=f"Use some of {self.task_names}."
            )
        return self.where(np.isin(self.task_ids, [self.task_names.index(t) for t in tasks]))

    def where(self, mask: np.ndarray) -> DemoSet:
        """The samples where ``mask`` is True (same task table)."""
        return DemoSet(
            self.states[mask],
            self.actions[mask],
            self.task_ids[mask],
            self.episode_ids[mask],
            self.task_names,
            self.instructions,
            self.suite,
            self.suite_version,
            dict(self.meta),
        )

    def split_validation(self, fraction: float, *, seed: int = 0) -> tuple[DemoSet, DemoSet]:
        """``(train, validation)``: of every task, ``fraction`` of its episodes (at least one) held out whole.

        Whole episodes, because neighbouring samples of one episode are near copies: a
        random sample split would validate on what training has already seen. The choice
        depends on ``seed`` and the episodes only, so every approach trained with the same
        seed sees the same training episodes.
        """
        if not 0.0 < fraction < 1.0:
            raise ConfigError(f"the validation fraction must lie in (0, 1), got {fraction}", field="val_fraction")
        rng = np.random.default_rng([seed, 104729])
        held: list[int] = []
        for task_id in np.unique(self.task_ids):
            episodes = np.unique(self.episode_ids[self.task_ids == task_id])
            if len(episodes) < 2:
                raise ConfigError(
                    f"task {self.task_names[int(task_id)]!r} has {len(episodes)} demonstration episode(s): "
                    "too few to hold one out",
                    field="val_fraction",
                    fix="Record at least two episodes per task, or train without validation.",
                )
            n_val = min(len(episodes) - 1, max(1, round(fraction * len(episodes))))
            held.extend(int(e) for e in rng.choice(episodes, size=n_val, replace=False))
        val = np.isin(self.episode_ids, held)
        return self.where(~val), self.where(val)

    def sample_instructions(self) -> list[str]:
        return [self.instructions[i] for i in self.task_ids]

    def save(self, path: str | os.PathLike[str]) -> Path:
        import io

        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            states=self.states,
            actions=self.actions,
            task_ids=self.task_ids,
            episode_ids=self.episode_ids,
            info=np.frombuffer(
                json.dumps(
                    {
                        "task_names": self.task_names,
                        "instructions": self.instructions,
                        "suite": self.suite,
                        "suite_version": self.suite_version,
                        "meta": self.meta,
                    }
                ).encode(),
                dtype=np.uint8,
            ),
        )
        return atomic_write(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DemoSet:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(
                f"no demonstrations at {path}", field="demos", fix="Record them with `coral-eval record-demos`."
            )
        try:
            with np.load(path) as z:
                info = json.loads(bytes(z["info"]).decode())
                return cls(
                    z["states"],
                    z["actions"],
                    z["task_ids"],
                    z["episode_ids"],
                    info["task_names"],
                    info["instructions"],
                    info["suite"],
                    info["suite_version"],
                    info.get("meta", {}),
                )
        except (KeyError, ValueError, OSError) as exc:
            raise FormatError(f"{path} is not a demonstration file ({exc})", field="demos") from exc


def record_episode(
    suite: Suite, task: str, seed: int, *, chunk: int, noise: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """One noisy oracle episode: ``(states [T, S], chunk labels [T, chunk, A])``, or None if it failed."""
    env = suite.make_env(task, seed)
    noise_rng = np.random.default_rng([seed, 7919])  # a stream apart from the env's own
    sigma = noise_rng.uniform(0.0, noise)
    obs = env.reset()
    states, clean = [], []
    done = False
    info: dict[str, object] = {}
    while not done:
        action = env.oracle_action()  # type: ignore[attr-defined]
        states.append(obs["state"])
        clean.append(action)
        executed = np.clip(action + sigma * noise_rng.standard_normal(action.shape), -1.0, 1.0)
        obs, _, done, info = env.step(executed)
    if not info.get("success"):
        env.close()
        return None
    # Labels for the tail of the last chunks: keep following the oracle past success.
    for _ in range(chunk - 1):
        action = env.oracle_action()  # type: ignore[attr-defined]
        clean.append(action)
        env.step(action)
    env.close()
    acts = np.asarray(clean, dtype=np.float32)
    labels = np.stack([acts[t : t + chunk] for t in range(len(states))])
    return np.asarray(states, dtype=np.float32), labels


def record_demos(
    suite_name: str = "coral-tabletop",
    *,
    tasks: Sequence[str] | None = None,
    episodes_per_task: int = 40,
    seed: int = 0,
    chunk: int = DEFAULT_CHUNK,
    noise: float = 0.4,
) -> DemoSet:
    """Record ``episodes_per_task`` successful oracle episodes for every task (deterministic in ``seed``)."""
    suite = get_suite(suite_name)
    infos = list(suite.tasks())
    names = [t.name for t in infos]
    chosen = list(tasks) if tasks else names
    if episodes_per_task < 1:
        raise ConfigError("episodes_per_task must be >= 1", field="episodes_per_task")
    states, actions, task_ids, episode_ids = [], [], [], []
    episode = 0
    for task in chosen:
        if task not in names:
            raise ConfigError(f"suite {suite_name!r} has no task {task!r}", field="tasks", fix=f"Use some of {names}.")
        kept, attempt = 0, 0
        while kept < episodes_per_task:
            # Seeds: [seed block][task index][attempt], all below EVAL_SEED_BASE.
            ep_seed = (seed * 100 + names.index(task)) * 10_000 + attempt
            if ep_seed >= EVAL_SEED_BASE:
                raise ConfigError(
                    "demonstration seeds would overlap evaluation seeds", field="seed", fix="Use a seed below 10."
                )
            attempt += 1
            if attempt > 4 * episodes_per_task + 20:
                raise RuntimeError(f"the oracle keeps failing on {task!r}: {kept} of {attempt} episodes succeeded")
            result = record_episode(suite, task, ep_seed, chunk=chunk, noise=noise)
            if result is None:
                continue
            s, a = result
            states.append(s)
            actions.append(a)
            task_ids.append(np.full(len(s), names.index(task), dtype=np.int32))
            episode_ids.append(np.full(len(s), episode, dtype=np.int32))
            episode += 1
            kept += 1
    return DemoSet(
        np.concatenate(states),
        np.concatenate(actions),
        np.concatenate(task_ids),
        np.concatenate(episode_ids),
        names,
        [t.instruction for t in infos],
        suite.name,
        suite.version,
        {"episodes_per_task": episodes_per_task, "seed": seed, "noise": noise, "tasks": chosen},
    )
