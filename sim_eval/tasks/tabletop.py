"""``coral-tabletop``: push one of three coloured blocks into one of four zones.

One scene for every task, so that only the instruction tells tasks apart:
"push the red block to the left zone" and "push the red block to the right
zone" start from the same distribution of states, and so do "... the blue
block ...". A policy that ignores a word of the instruction solves at most a
third (colour) or a quarter (zone) of the tasks: exactly the fine-grained
confusion CORAL's per-task experts are meant to remove.

The scene (top view, metres)::

                 y
          +------^------+  table 0.7 x 0.7
          |    (back)   |
          |             |
          |(left) o (right)   blocks start inside r < 0.1 of the centre,
          |   R  B  G   |   zones are discs of radius 0.07 at 0.22
          |   (front)   |   from the centre, so no block starts in one
          +-------------> x

The pusher is a puck on two slide joints driven by velocity actuators; the
action is its desired planar velocity in ``[-1, 1]^2`` (times 0.3 m/s).
Blocks slide on two joints each with viscous damping and dry friction standing
in for table friction, so the table itself needs no contacts: only puck-block
and block-block contacts exist, which keeps stepping fast.

State observation (float32, 16): for the puck, then red, blue, green block,
``(x, y, vx, vy)``. :data:`OBS_TOKENS` and :data:`OBS_TOKEN_DIM` describe that
layout to the policy (one token per object).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from sim_eval.suites import TaskInfo
from sim_eval.tasks.base import ArraySpec, Environment, Observation, Physics, Task

SUITE_NAME = "coral-tabletop"
#: Bump when anything that changes results changes (scene, tasks, limits, observation).
SUITE_VERSION = "1.0"

COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.15, 0.15, 1.0),
    "blue": (0.15, 0.3, 0.9, 1.0),
    "green": (0.15, 0.7, 0.2, 1.0),
}
ZONES: dict[str, tuple[float, float]] = {
    "left": (-0.22, 0.0),
    "right": (0.22, 0.0),
    "back": (0.0, 0.22),
    "front": (0.0, -0.22),
}
ZONE_RADIUS = 0.07
BLOCK_RADIUS = 0.025
PUSHER_RADIUS = 0.02
START_RADIUS = 0.10
MAX_SPEED = 0.3  # m/s at |action| = 1
TABLE_HALF = 0.35
TIME_LIMIT = 6.0  # s
CONTROL_TIMESTEP = 0.05  # s, 20 Hz

OBS_TOKENS = 1 + len(COLORS)
OBS_TOKEN_DIM = 4
STATE_DIM = OBS_TOKENS * OBS_TOKEN_DIM
ACTION_DIM = 2


def scene_xml() -> str:
    """The MJCF of the scene, built in code so the geometry constants above are the only source."""
    lim = TABLE_HALF - 0.01
    zones = "\n".join(
        f'<geom name="zone_{z}" type="cylinder" size="{ZONE_RADIUS} 0.001" pos="{x} {y} 0.001" '
        f'rgba="{0.9 if z in ("left", "right") else 0.6} 0.9 {0.6 if z in ("left", "right") else 0.9} 0.6" '
        f'contype="0" conaffinity="0"/>'
        for z, (x, y) in ZONES.items()
    )
    blocks = "\n".join(
        # Adjacent string literals join into one, so the long XML lines are split without changing the text.
        f"""<body name="{c}" pos="0 0 0.012">
              <joint name="{c}_x" type="slide" axis="1 0 0" damping="3" frictionloss="0.3" limited="true" """
        f"""range="-{lim} {lim}"/>
              <joint name="{c}_y" type="slide" axis="0 1 0" damping="3" frictionloss="0.3" limited="true" """
        f"""range="-{lim} {lim}"/>
              <geom name="{c}_geom" type="cylinder" size="{BLOCK_RADIUS} 0.012" mass="0.2"
                    rgba="{" ".join(str(v) for v in rgba)}" friction="0.3 0.005 0.0001"/>
            </body>"""
        for c, rgba in COLORS.items()
    )
    return f"""
<mujoco model="coral_tabletop">
  <option timestep="0.01" integrator="implicitfast" gravity="0 0 0"/>
  <visual><quality shadowsize="0"/><global offwidth="256" offheight="256"/></visual>
  <default><geom condim="3" solref="0.01 1"/></default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true" castshadow="false"/>
    <camera name="top" pos="0 -0.35 0.9" xyaxes="1 0 0 0 0.93 0.37"/>
    <geom name="table" type="box" size="{TABLE_HALF} {TABLE_HALF} 0.005" pos="0 0 -0.005"
          rgba="0.8 0.75 0.65 1" contype="0" conaffinity="0"/>
    {zones}
    <body name="pusher" pos="0 0 0.012">
      <joint name="pusher_x" type="slide" axis="1 0 0" damping="1" limited="true" range="-{lim} {lim}"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" damping="1" limited="true" range="-{lim} {lim}"/>
      <geom name="pusher_geom" type="cylinder" size="{PUSHER_RADIUS} 0.012" mass="0.5"
            rgba="0.2 0.2 0.2 1" friction="0.3 0.005 0.0001"/>
    </body>
    {blocks}
  </worldbody>
  <actuator>
    <velocity name="vx" joint="pusher_x" kv="40" ctrlrange="-{MAX_SPEED} {MAX_SPEED}" forcerange="-15 15"/>
    <velocity name="vy" joint="pusher_y" kv="40" ctrlrange="-{MAX_SPEED} {MAX_SPEED}" forcerange="-15 15"/>
  </actuator>
</mujoco>
"""


_MODEL_CACHE: dict[str, mujoco.MjModel] = {}


class TabletopPhysics(Physics):
    """The scene's physics with planar accessors for the puck and the blocks."""

    @classmethod
    def build(cls) -> TabletopPhysics:
        # Compiling MJCF costs milliseconds; one compiled model serves every env of a process.
        model = _MODEL_CACHE.get("scene")
        if model is None:
            model = _MODEL_CACHE["scene"] = mujoco.MjModel.from_xml_string(scene_xml())
        return cls(model)

    def __init__(self, model: mujoco.MjModel) -> None:
        super().__init__(model)
        self._qpos = {n: (self.joint_qpos_adr(f"{n}_x"), self.joint_qpos_adr(f"{n}_y")) for n in ("pusher", *COLORS)}
        self._qvel = {n: (self.joint_dof_adr(f"{n}_x"), self.joint_dof_adr(f"{n}_y")) for n in ("pusher", *COLORS)}

    def position(self, name: str) -> np.ndarray:
        ix, iy = self._qpos[name]
        return np.array([self.data.qpos[ix], self.data.qpos[iy]])

    def velocity(self, name: str) -> np.ndarray:
        ix, iy = self._qvel[name]
        return np.array([self.data.qvel[ix], self.data.qvel[iy]])

    def set_position(self, name: str, xy: np.ndarray) -> None:
        ix, iy = self._qpos[name]
        self.data.qpos[ix], self.data.qpos[iy] = float(xy[0]), float(xy[1])

    def state_vector(self) -> np.ndarray:
        parts = []
        for name in ("pusher", *COLORS):
            parts.append(self.position(name))
            parts.append(self.velocity(name))
        return np.concatenate(parts).astype(np.float32)


def sample_layout(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Random, non-overlapping start positions for the blocks (centre disc) and the puck (anywhere)."""
    placed: dict[str, np.ndarray] = {}
    min_gap = 2 * BLOCK_RADIUS + 0.02
    for color in COLORS:
        for _ in range(1000):
            r = START_RADIUS * np.sqrt(rng.uniform())
            theta = rng.uniform(0, 2 * np.pi)
            xy = np.array([r * np.cos(theta), r * np.sin(theta)])
            if all(np.linalg.norm(xy - p) >= min_gap for p in placed.values()):
                placed[color] = xy
                break
        else:  # pragma: no cover - the disc holds three blocks with room to spare
            raise RuntimeError("could not place the blocks")
    for _ in range(1000):
        xy = rng.uniform(-0.28, 0.28, size=2)
        if all(np.linalg.norm(xy - p) >= BLOCK_RADIUS + PUSHER_RADIUS + 0.02 for p in placed.values()):
            placed["pusher"] = xy
            break
    return placed


class PushTask(Task):
    """Push the ``color`` block until its centre lies in the ``zone`` disc."""

    time_limit = TIME_LIMIT

    def __init__(self, color: str, zone: str) -> None:
        if color not in COLORS or zone not in ZONES:
            raise ValueError(f"unknown block colour {color!r} or zone {zone!r}")
        self.color = color
        self.zone = zone
        self.goal = np.asarray(ZONES[zone], dtype=np.float64)
        self.name = f"push-{color}-{zone}"
        self.instruction = f"push the {color} block to the {zone} zone"

    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        assert isinstance(physics, TabletopPhysics)
        for name, xy in sample_layout(rng).items():
            physics.set_position(name, xy)
        physics.data.qvel[:] = 0.0

    def before_step(self, action: np.ndarray, physics: Physics) -> None:
        physics.data.ctrl[:] = np.clip(action, -1.0, 1.0) * MAX_SPEED

    def get_observation(self, physics: Physics) -> Observation:
        assert isinstance(physics, TabletopPhysics)
        return {"state": physics.state_vector()}

    def success(self, physics: Physics) -> bool:
        assert isinstance(physics, TabletopPhysics)
        return bool(np.linalg.norm(physics.position(self.color) - self.goal) < ZONE_RADIUS)

    def observation_spec(self) -> Mapping[str, ArraySpec]:
        return {"state": ArraySpec((STATE_DIM,), "float32", "state")}

    def action_spec(self) -> ArraySpec:
        return ArraySpec((ACTION_DIM,), "float64", "action", -1.0, 1.0)

    # ------------------------------------------------------------------ oracle
    def oracle_action(self, physics: Physics) -> np.ndarray:
        """Go behind the block (around it if needed), then push it along the block-to-goal line.

        A closed-loop push: the puck aims at the point just behind the block on
        the line from the goal through the block, and while pushing steers
        back onto that line, so a deflected block is corrected at once.
        """
        assert isinstance(physics, TabletopPhysics)
        return oracle_push(physics.position("pusher"), physics.position(self.color), self.goal)


def oracle_push(pusher: np.ndarray, block: np.ndarray, goal: np.ndarray) -> np.ndarray:
    to_goal = goal - block
    dist = float(np.linalg.norm(to_goal))
    # Aim a little past the centre so the block comes to rest well inside the zone.
    if dist < 0.015:
        return np.zeros(2)
    u = to_goal / dist
    contact = BLOCK_RADIUS + PUSHER_RADIUS
    rel = pusher - block
    along = float(rel @ u)
    perp = np.array([-u[1], u[0]])
    lateral = float(rel @ perp)
    behind = along < -0.6 * contact and abs(lateral) < 0.35 * contact
    if behind:
        # Pushing: drive along u, steer the puck back onto the line through the block.
        target = block - u * (contact - 0.01) - perp * 0.0
        v = u * 1.0 + (target - pusher) * 8.0 - perp * lateral * 6.0
        speed = min(1.0, 0.35 + 4.0 * dist)
        return np.clip(v / max(1.0, float(np.linalg.norm(v))) * speed, -1.0, 1.0)
    approach = block - u * (contact + 0.03)
    if along > -0.5 * contact and abs(lateral) < contact + 0.02:
        # On the wrong side and close: step sideways around the block first.
        side = 1.0 if lateral >= 0 else -1.0
        waypoint = block + perp * side * (contact + 0.035) - u * 0.01
        target = waypoint
    else:
        target = approach
    v = (target - pusher) * 12.0
    n = float(np.linalg.norm(v))
    return np.clip(v / max(1.0, n), -1.0, 1.0)


@dataclass(frozen=True)
class TabletopSuite:
    """The registered ``coral-tabletop`` suite (see :class:`sim_eval.suites.Suite`)."""

    name: str = SUITE_NAME
    version: str = SUITE_VERSION

    def task_names(self) -> list[str]:
        return [f"push-{c}-{z}" for c in COLORS for z in ZONES]

    def tasks(self) -> Sequence[TaskInfo]:
        steps = round(TIME_LIMIT / CONTROL_TIMESTEP)
        return [
            TaskInfo(name=t.name, instruction=t.instruction, max_steps=steps)
            for t in map(build_task, self.task_names())
        ]

    def make_env(self, task: str, seed: int, **options: Any) -> Environment:
        return Environment(
            TabletopPhysics.build(),
            build_task(task),
            seed=seed,
            control_timestep=CONTROL_TIMESTEP,
            cameras=bool(options.get("cameras", False)),
            image_size=int(options.get("image_size", 64)),
        )


def build_task(name: str) -> PushTask:
    from sim_eval.tasks.registry import get_task_factory

    return get_task_factory(SUITE_NAME, name)()  # type: ignore[return-value]


def make_suite() -> TabletopSuite:
    return TabletopSuite()


def _register() -> None:
    from sim_eval.tasks.registry import register_task

    def factory(color: str, zone: str) -> Callable[[], Task]:
        return lambda: PushTask(color, zone)

    for color in COLORS:
        for zone in ZONES:
            register_task(SUITE_NAME, f"push-{color}-{zone}", factory(color, zone))


_register()
