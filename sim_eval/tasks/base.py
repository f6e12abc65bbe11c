"""dm_control-style building blocks: a Physics wrapper, a Task base and an Environment loop.

The split follows dm_control's ``control.Environment``: the *physics* knows
MuJoCo (model, data, named access, stepping), the *task* knows the episode
(how to randomise it from an injected ``np.random.Generator``, what the agent
observes, when it has succeeded), and the *environment* ties the two into the
``reset() -> obs`` / ``step(action) -> (obs, reward, done, info)`` loop that
the evaluation runner drives through :class:`sim_eval.suites.Env`.

All randomness flows through the generator handed to
:meth:`Task.initialize_episode`, so an episode is a pure function of its seed.
"""

from __future__ import annotations

import abc
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from manager.errors import ConfigError

Observation = dict[str, np.ndarray]


class Physics:
    """A thin, named view of one ``MjModel``/``MjData`` pair (dm_control's ``Physics`` in miniature)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self._renderer: Any = None

    @classmethod
    def from_xml_string(cls, xml: str) -> Physics:
        return cls(mujoco.MjModel.from_xml_string(xml))

    # ------------------------------------------------------------------ named access
    def body_id(self, name: str) -> int:
        return int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name))

    def joint_qpos_adr(self, name: str) -> int:
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise KeyError(f"no joint named {name!r} in the model")
        return int(self.model.jnt_qposadr[jid])

    def joint_dof_adr(self, name: str) -> int:
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise KeyError(f"no joint named {name!r} in the model")
        return int(self.model.jnt_dofadr[jid])

    # ------------------------------------------------------------------ time
    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def time(self) -> float:
        return float(self.data.time)

    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    def step(self, n_sub_steps: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, nstep=n_sub_steps)

    # ------------------------------------------------------------------ rendering
    def render(self, height: int = 64, width: int = 64, camera: str | int = 0) -> np.ndarray:
        """An RGB image from an offscreen renderer (``MUJOCO_GL=egl`` for headless machines)."""
        if self._renderer is None or (self._renderer.height, self._renderer.width) != (height, width):
            if self._renderer is not None:
                self._renderer.close()
            try:
                self._renderer = mujoco.Renderer(self.model, height, width)
            except Exception as exc:  # the GL backend is a property of the machine, not of our code
                raise ConfigError(
                    f"offscreen rendering is unavailable ({exc.__class__.__name__}: {exc}); MUJOCO_GL="
                    f"{os.environ.get('MUJOCO_GL', '<unset>')}",
                    field="MUJOCO_GL",
                    fix="Set MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa, or run state-only (cameras off).",
                ) from exc
        self._renderer.update_scene(self.data, camera=camera)
        return np.asarray(self._renderer.render(), dtype=np.uint8).copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


@dataclass(frozen=True)
class ArraySpec:
    """Shape and dtype of one observation or action entry (dm_env's ``specs.Array`` in miniature)."""

    shape: tuple[int, ...]
    dtype: str
    name: str
    minimum: float | None = None
    maximum: float | None = None

    def validate(self, value: np.ndarray) -> None:
        if tuple(value.shape) != self.shape:
            raise ValueError(f"{self.name}: expected shape {self.shape}, got {tuple(value.shape)}")


class Task(abc.ABC):
    """One task: episode initialisation, observation, success and a time limit.

    Subclasses set :attr:`name` (registry key) and :attr:`instruction` (the
    language command a robot would hear). ``time_limit`` is in seconds of
    simulated time.
    """

    name: str
    instruction: str
    time_limit: float = 8.0

    @abc.abstractmethod
    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        """Put the scene in a fresh random initial state drawn from ``rng`` only."""

    @abc.abstractmethod
    def before_step(self, action: np.ndarray, physics: Physics) -> None:
        """Write the agent's action into the physics' controls."""

    @abc.abstractmethod
    def get_observation(self, physics: Physics) -> Observation:
        """The agent's view; at least ``{"state": float32 vector}``."""

    @abc.abstractmethod
    def success(self, physics: Physics) -> bool:
        """Whether the instruction has been carried out."""

    def get_reward(self, physics: Physics) -> float:
        """Sparse reward: 1 on success (evaluation only needs success)."""
        return 1.0 if self.success(physics) else 0.0

    @abc.abstractmethod
    def oracle_action(self, physics: Physics) -> np.ndarray:
        """A scripted expert's action from the full state (used to record demonstrations)."""

    @abc.abstractmethod
    def observation_spec(self) -> Mapping[str, ArraySpec]: ...

    @abc.abstractmethod
    def action_spec(self) -> ArraySpec: ...


class Environment:
    """``reset``/``step`` over one physics and one task, seeded once at construction.

    Episode ``k`` after construction draws its initial state from the
    generator seeded with ``seed``, so ``make_env(task, seed).reset()`` is the
    same state on every machine with the same MuJoCo version. An episode ends
    (``done``) on success or when the time limit is reached.
    """

    def __init__(
        self,
        physics: Physics,
        task: Task,
        *,
        seed: int,
        control_timestep: float = 0.05,
        cameras: bool = False,
        image_size: int = 64,
    ) -> None:
        self.physics = physics
        self.task = task
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.n_sub_steps = max(1, round(control_timestep / physics.timestep))
        self.control_timestep = self.n_sub_steps * physics.timestep
        self.max_steps = round(task.time_limit / self.control_timestep)
        self.cameras = cameras
        self.image_size = image_size
        self.steps = 0
        self._success = False

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def success(self) -> bool:
        """Whether the current episode has succeeded (sticky once reached)."""
        return self._success

    def _observe(self) -> Observation:
        obs = self.task.get_observation(self.physics)
        if self.cameras:
            obs["image"] = self.physics.render(self.image_size, self.image_size)
        return obs

    def reset(self) -> Observation:
        self.physics.reset()
        self.task.initialize_episode(self.physics, self.rng)
        self.physics.forward()
        self.steps = 0
        self._success = bool(self.task.success(self.physics))
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[Observation, float, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64).reshape(self.task.action_spec().shape)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action {action.tolist()} is not finite")
        self.task.before_step(action, self.physics)
        self.physics.step(self.n_sub_steps)
        self.steps += 1
        self._success = self._success or bool(self.task.success(self.physics))
        reward = 1.0 if self._success else 0.0
        timeout = self.steps >= self.max_steps
        done = self._success or timeout
        return (
            self._observe(),
            reward,
            done,
            {"success": self._success, "timeout": timeout and not self._success, "steps": self.steps},
        )

    def oracle_action(self) -> np.ndarray:
        return self.task.oracle_action(self.physics)

    def observation_spec(self) -> Mapping[str, ArraySpec]:
        spec = dict(self.task.observation_spec())
        if self.cameras:
            spec["image"] = ArraySpec((self.image_size, self.image_size, 3), "uint8", "image", 0, 255)
        return spec

    def action_spec(self) -> ArraySpec:
        return self.task.action_spec()

    def close(self) -> None:
        self.physics.close()
