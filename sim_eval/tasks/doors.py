"""``coral-doors``: doors and a sliding button whose correct motion conflicts under the same observations.

The family tests what the paper's "new capability" experiment is about: tasks
outside the base's pre-training whose variants want *opposite* behaviour from
the same observations, told apart only by one word of the instruction.

* ``door-push-left`` / ``door-push-right`` / ``door-pull-left`` /
  ``door-pull-right``: "push|pull the door hinged on the left|right". Every
  door looks the same when closed (the observation holds the handle's position
  and velocity, not the hinge), but a push door only swings away from the
  robot and a pull door only towards it, and which edge is free depends on
  the hinge. A push door is heavy (a door closer: dry friction of 1.0-1.2 N m
  at the hinge), so only a push near its free edge opens it, never one at the
  middle or near the hinge; a pull door is opened by pushing its handle
  sideways, towards the hinge. Pushing where a sibling wants it does nothing.
* ``button-slide-left`` / ``button-slide-right``: "slide the button to the
  left|right". The button sits in a rail that lets it move one way only.

The scene (top view, metres; the wall, door and button move together by a
random offset of up to 4 cm along x)::

                         wall y = 0.10
     ======[ door  (gap 0.16)  ]==========[btn]=======
                  handle o                               (handle: 7 cm in front
                                                          of the door's middle)
             robot puck starts anywhere in the front area
             x in [-0.28, 0.28], y in [-0.30, -0.12]

The robot is the same puck as in ``coral-tabletop`` (velocity actuators, the
action is its desired planar velocity in ``[-1, 1]^2`` times 0.3 m/s), so a
policy pre-trained on the tabletop acts here with the same action space; what
the objects are and how they move is new to it.

State observation (float32, 16): ``(x, y, vx, vy)`` of the puck, of the door's
handle, of the button, and four zeros (the tabletop's fourth object slot), so
the tabletop policy's input layout fits.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from sim_eval.suites import TaskInfo
from sim_eval.tasks.base import ArraySpec, Environment, Observation, Physics, Task

SUITE_NAME = "coral-doors"
#: Bump when anything that changes results changes (scene, tasks, limits, observation).
SUITE_VERSION = "1.0"

WALL_Y = 0.10
WALL_HALF_T = 0.005
TABLE_HALF = 0.35
DOOR_X = -0.13  # centre of the doorway before the random offset
DOOR_HALF_GAP = 0.08
DOOR_HALF_LEN = 0.078  # 2 mm clearance at each end of the gap
DOOR_HALF_T = 0.006
HANDLE_OFFSET = 0.07  # handle centre in front of the door's centre line
HANDLE_RADIUS = 0.012
BUTTON_X = 0.14
BUTTON_HALF = (0.02, 0.02)
BUTTON_Y = WALL_Y - WALL_HALF_T - BUTTON_HALF[1] - 0.002
BUTTON_TRAVEL = 0.06
BUTTON_SUCCESS = 0.04  # metres of travel that count as "slid"
OPEN_ANGLE = 1.0  # radians of door swing that count as "open"
PUSHER_RADIUS = 0.02
MAX_SPEED = 0.3
MECHANISM_SHIFT = 0.04
TIME_LIMIT = 5.0
CONTROL_TIMESTEP = 0.05

STATE_DIM = 16
ACTION_DIM = 2

#: task name -> (object, motion, side)
VARIANTS: dict[str, tuple[str, str, str]] = {
    "door-push-left": ("door", "push", "left"),
    "door-push-right": ("door", "push", "right"),
    "door-pull-left": ("door", "pull", "left"),
    "door-pull-right": ("door", "pull", "right"),
    "button-slide-left": ("button", "slide", "left"),
    "button-slide-right": ("button", "slide", "right"),
}


def instruction_for(name: str) -> str:
    obj, motion, side = VARIANTS[name]
    if obj == "door":
        return f"{motion} the door hinged on the {side}"
    return f"slide the button to the {side}"


@dataclass(frozen=True)
class Mechanism:
    """The hidden part of a variant: which way the door swings and is hinged, which way the button slides."""

    hinge: str  # "left" | "right"
    door_opens: str  # "push" (away from the robot) | "pull" (towards it)
    button_slides: str  # "left" | "right"

    @property
    def mirror(self) -> float:
        """+1 for a door hinged on the left (free edge towards +x), -1 for one hinged on the right."""
        return 1.0 if self.hinge == "left" else -1.0

    @property
    def opens_ccw(self) -> bool:
        # Seen from above, a left-hinged door swings away from the robot (+y) counter-clockwise.
        return (self.door_opens == "push") == (self.hinge == "left")


def mechanism_for(name: str) -> Mechanism:
    obj, motion, side = VARIANTS[name]
    if obj == "door":
        return Mechanism(hinge=side, door_opens=motion, button_slides="left")
    # In the button tasks the door is a heavy push door the robot has no reason to touch.
    return Mechanism(hinge="left", door_opens="push", button_slides=side)


def scene_xml(mech: Mechanism) -> str:
    """The MJCF of one variant; everything in the ``frame`` body moves with the episode's offset."""
    lim = TABLE_HALF - 0.01
    m = mech.mirror
    hinge_x = DOOR_X - m * DOOR_HALF_GAP
    lo, hi = (0.0, 1.7) if mech.opens_ccw else (-1.7, 0.0)
    b_lo, b_hi = (-BUTTON_TRAVEL, 0.0) if mech.button_slides == "left" else (0.0, BUTTON_TRAVEL)
    left_end, right_end = DOOR_X - DOOR_HALF_GAP, DOOR_X + DOOR_HALF_GAP
    seg_a = ((-TABLE_HALF - 0.05 + left_end) / 2, (left_end - (-TABLE_HALF - 0.05)) / 2)
    seg_b = ((right_end + TABLE_HALF + 0.05) / 2, (TABLE_HALF + 0.05 - right_end) / 2)
    stem_len = HANDLE_OFFSET - DOOR_HALF_T
    # Contacts: the puck (contype 1) touches everything (conaffinity 2 on the fixtures); the door, the
    # button and the walls never touch each other, the joint ranges stand in for their stops.
    fixture = 'contype="2" conaffinity="1"'
    # Adjacent string literals join into one, so the long XML lines are split without changing the text.
    return (
        f"""
<mujoco model="coral_doors">
  <compiler angle="radian"/>
  <option timestep="0.01" integrator="implicitfast" gravity="0 0 0"/>
  <visual><quality shadowsize="0"/><global offwidth="256" offheight="256"/></visual>
  <default><geom condim="3" solref="0.01 1" friction="0.3 0.005 0.0001"/></default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true" castshadow="false"/>
    <camera name="top" pos="0 -0.45 0.8" xyaxes="1 0 0 0 0.87 0.5"/>
    <geom name="table" type="box" size="{TABLE_HALF} {TABLE_HALF} 0.005" pos="0 0 -0.005"
          rgba="0.8 0.75 0.65 1" contype="0" conaffinity="0"/>
    <body name="frame" pos="0 0 0">
      <geom name="wall_a" type="box" size="{seg_a[1]} {WALL_HALF_T} 0.02" pos="{seg_a[0]} {WALL_Y} 0.02" """
        f"""rgba="0.5 0.5 0.55 1" {fixture}/>
      <geom name="wall_b" type="box" size="{seg_b[1]} {WALL_HALF_T} 0.02" pos="{seg_b[0]} {WALL_Y} 0.02" """
        f"""rgba="0.5 0.5 0.55 1" {fixture}/>
      <body name="door" pos="{hinge_x} {WALL_Y} 0.02">
        <joint name="hinge" type="hinge" axis="0 0 1" damping="0.02" frictionloss="1.0" limited="true" """
        f"""range="{lo} {hi}"/>
        <geom name="panel" type="box" size="{DOOR_HALF_LEN} {DOOR_HALF_T} 0.018" pos="{m * DOOR_HALF_GAP} 0 0" """
        f"""mass="0.3"
              rgba="0.55 0.35 0.2 1" {fixture}/>
        <geom name="stem" type="box" size="0.004 {stem_len / 2} 0.006" """
        f"""pos="{m * DOOR_HALF_GAP} {-(DOOR_HALF_T + stem_len / 2)} 0"
              mass="0.01" rgba="0.7 0.7 0.2 1" {fixture}/>
        <geom name="handle" type="cylinder" size="{HANDLE_RADIUS} 0.012" pos="{m * DOOR_HALF_GAP} {-HANDLE_OFFSET} 0"
              mass="0.02" rgba="0.9 0.8 0.1 1" {fixture}/>
      </body>
      <body name="button" pos="{BUTTON_X} {BUTTON_Y} 0.012">
        <joint name="rail" type="slide" axis="1 0 0" damping="2" frictionloss="0.4" limited="true" """
        f"""range="{b_lo} {b_hi}"/>
        <geom name="button_geom" type="box" size="{BUTTON_HALF[0]} {BUTTON_HALF[1]} 0.012" mass="0.1"
              rgba="0.85 0.15 0.15 1" {fixture}/>
      </body>
    </body>
    <body name="pusher" pos="0 0 0.012">
      <joint name="pusher_x" type="slide" axis="1 0 0" damping="1" limited="true" range="-{lim} {lim}"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" damping="1" limited="true" range="-{lim} {lim}"/>
      <geom name="pusher_geom" type="cylinder" size="{PUSHER_RADIUS} 0.012" mass="0.5" rgba="0.2 0.2 0.2 1"
            contype="1" conaffinity="2"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="pusher_x" kv="40" ctrlrange="-{MAX_SPEED} {MAX_SPEED}" forcerange="-15 15"/>
    <velocity name="vy" joint="pusher_y" kv="40" ctrlrange="-{MAX_SPEED} {MAX_SPEED}" forcerange="-15 15"/>
  </actuator>
</mujoco>
"""
    )


_MODEL_CACHE: dict[Mechanism, mujoco.MjModel] = {}


class DoorsPhysics(Physics):
    """One variant's physics. Each environment owns a copy of the compiled model, because an episode
    moves the mechanism and sets the door's friction in the model itself."""

    @classmethod
    def build(cls, mech: Mechanism) -> DoorsPhysics:
        model = _MODEL_CACHE.get(mech)
        if model is None:
            model = _MODEL_CACHE[mech] = mujoco.MjModel.from_xml_string(scene_xml(mech))
        return cls(copy.copy(model), mech)

    def __init__(self, model: mujoco.MjModel, mech: Mechanism) -> None:
        super().__init__(model)
        self.mech = mech
        self._frame = self.body_id("frame")
        self._px, self._py = self.joint_qpos_adr("pusher_x"), self.joint_qpos_adr("pusher_y")
        self._vx, self._vy = self.joint_dof_adr("pusher_x"), self.joint_dof_adr("pusher_y")
        self._hinge_q, self._hinge_v = self.joint_qpos_adr("hinge"), self.joint_dof_adr("hinge")
        self._rail_q, self._rail_v = self.joint_qpos_adr("rail"), self.joint_dof_adr("rail")

    # ------------------------------------------------------------------ episode set-up
    def set_shift(self, dx: float) -> None:
        self.model.body_pos[self._frame] = (dx, 0.0, 0.0)

    @property
    def shift(self) -> float:
        return float(self.model.body_pos[self._frame][0])

    def set_door_dynamics(self, friction: float, damping: float) -> None:
        self.model.dof_frictionloss[self._hinge_v] = friction
        self.model.dof_damping[self._hinge_v] = damping

    def set_button_dynamics(self, friction: float, damping: float) -> None:
        self.model.dof_frictionloss[self._rail_v] = friction
        self.model.dof_damping[self._rail_v] = damping

    def set_pusher(self, xy: np.ndarray) -> None:
        self.data.qpos[self._px], self.data.qpos[self._py] = float(xy[0]), float(xy[1])

    # ------------------------------------------------------------------ state
    def pusher(self) -> np.ndarray:
        return np.array([self.data.qpos[self._px], self.data.qpos[self._py]])

    def pusher_velocity(self) -> np.ndarray:
        return np.array([self.data.qvel[self._vx], self.data.qvel[self._vy]])

    def hinge_position(self) -> np.ndarray:
        return np.array([self.shift + DOOR_X - self.mech.mirror * DOOR_HALF_GAP, WALL_Y])

    def door_angle(self) -> float:
        """Signed hinge angle (counter-clockwise positive)."""
        return float(self.data.qpos[self._hinge_q])

    def door_opening(self) -> float:
        """How far the door has swung its allowed way, in radians (0 when closed)."""
        return abs(self.door_angle())

    def handle(self) -> tuple[np.ndarray, np.ndarray]:
        """World position and velocity of the handle's centre."""
        theta = self.door_angle()
        c, s = math.cos(theta), math.sin(theta)
        local = np.array([self.mech.mirror * DOOR_HALF_GAP, -HANDLE_OFFSET])
        r = np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
        omega = float(self.data.qvel[self._hinge_v])
        return self.hinge_position() + r, omega * np.array([-r[1], r[0]])

    def button_travel(self) -> float:
        return float(self.data.qpos[self._rail_q])

    def button(self) -> tuple[np.ndarray, np.ndarray]:
        pos = np.array([self.shift + BUTTON_X + self.button_travel(), BUTTON_Y])
        return pos, np.array([float(self.data.qvel[self._rail_v]), 0.0])

    def state_vector(self) -> np.ndarray:
        hp, hv = self.handle()
        bp, bv = self.button()
        return np.concatenate([self.pusher(), self.pusher_velocity(), hp, hv, bp, bv, np.zeros(4)]).astype(np.float32)


class DoorsTask(Task):
    """One variant: open the named door the named way, or slide the button the named way."""

    time_limit = TIME_LIMIT

    def __init__(self, name: str) -> None:
        if name not in VARIANTS:
            raise ValueError(f"unknown coral-doors variant {name!r}")
        self.name = name
        self.instruction = instruction_for(name)
        self.object, self.motion, self.side = VARIANTS[name]
        self.mechanism = mechanism_for(name)

    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        assert isinstance(physics, DoorsPhysics)
        physics.set_shift(float(rng.uniform(-MECHANISM_SHIFT, MECHANISM_SHIFT)))
        # A push door carries a door closer; a pull door is light. Neither is visible before it moves.
        if self.mechanism.door_opens == "push":
            physics.set_door_dynamics(float(rng.uniform(1.0, 1.2)), float(rng.uniform(0.02, 0.05)))
        else:
            physics.set_door_dynamics(float(rng.uniform(0.15, 0.25)), float(rng.uniform(0.02, 0.05)))
        physics.set_button_dynamics(float(rng.uniform(0.3, 0.5)), float(rng.uniform(1.5, 2.5)))
        physics.set_pusher(np.array([rng.uniform(-0.28, 0.28), rng.uniform(-0.30, -0.12)]))
        physics.data.qvel[:] = 0.0

    def before_step(self, action: np.ndarray, physics: Physics) -> None:
        physics.data.ctrl[:] = np.clip(action, -1.0, 1.0) * MAX_SPEED

    def get_observation(self, physics: Physics) -> Observation:
        assert isinstance(physics, DoorsPhysics)
        return {"state": physics.state_vector()}

    def success(self, physics: Physics) -> bool:
        assert isinstance(physics, DoorsPhysics)
        if self.object == "door":
            return physics.door_opening() >= OPEN_ANGLE
        return abs(physics.button_travel()) >= BUTTON_SUCCESS

    def observation_spec(self) -> Mapping[str, ArraySpec]:
        return {"state": ArraySpec((STATE_DIM,), "float32", "state")}

    def action_spec(self) -> ArraySpec:
        return ArraySpec((ACTION_DIM,), "float64", "action", -1.0, 1.0)

    def oracle_action(self, physics: Physics) -> np.ndarray:
        assert isinstance(physics, DoorsPhysics)
        if self.object == "button":
            return oracle_slide(physics.pusher(), physics.button()[0], -1.0 if self.side == "left" else 1.0)
        return oracle_door(physics, self.mechanism)


def _toward(pusher: np.ndarray, target: np.ndarray, gain: float = 12.0) -> np.ndarray:
    v = (target - pusher) * gain
    return v / max(1.0, float(np.linalg.norm(v)))


def oracle_slide(pusher: np.ndarray, button: np.ndarray, direction: float) -> np.ndarray:
    """Come down beside the button on the side away from ``direction``, then push it along the rail."""
    contact = BUTTON_HALF[0] + PUSHER_RADIUS
    side = button + np.array([-direction * (contact - 0.004), -0.004])
    above = side + np.array([-direction * 0.01, -0.06])
    rel = pusher - button
    beside = -direction * rel[0] > contact - 0.012 and abs(rel[1]) < 0.02
    if beside:
        return np.clip(np.array([direction * 1.0, (side[1] - pusher[1]) * 10.0]), -1.0, 1.0)
    lined_up = -direction * rel[0] > contact - 0.004 and -direction * rel[0] < contact + 0.03 and rel[1] < 0.0
    return _toward(pusher, side if lined_up else above)


def oracle_door(physics: DoorsPhysics, mech: Mechanism) -> np.ndarray:
    """The scripted door opener, computed in the frame of a left-hinged door (mirrored for the right).

    Push: line up in front of the door at 83% of its length from the hinge
    (where the closer can be beaten), come straight in and keep pushing along
    the door's normal as it swings. Pull: come down beside the handle on the
    free-edge side and push the handle towards the hinge, following it as the
    door swings towards the robot.
    """
    # The hinge the task names, not the one in the physics: run on a sibling's door, the oracle
    # acts as a policy that trusts the wrong word would (the conflict test relies on it).
    m = mech.mirror
    hinge = np.array([physics.shift + DOOR_X - m * DOOR_HALF_GAP, WALL_Y])
    rel = physics.pusher() - hinge
    q = np.array([m * rel[0], rel[1]])  # canonical frame: the door lies along +x when closed
    theta = m * physics.door_angle()  # canonical angle: push opens theta > 0, pull theta < 0
    u = np.array([math.cos(theta), math.sin(theta)])
    n = np.array([math.sin(theta), -math.cos(theta)])  # the door's front normal (towards the robot)
    if mech.door_opens == "push":
        p = u * 0.83 * 2 * DOOR_HALF_LEN
        a_u, a_n = float((q - p) @ u), float((q - p) @ n)
        near = a_n < PUSHER_RADIUS + DOOR_HALF_T + 0.02
        if -0.01 < a_n < 0.14 and abs(a_u) < (0.022 if near else 0.01):
            # In line (or already pressing): drive into the door, sliding back to the push point.
            v_c = -n * 1.0 + u * (-a_u) * 15.0
            v_c = v_c / max(1.0, float(np.linalg.norm(v_c)))
        else:
            v_c = _toward(q, p + n * 0.12)
    else:
        k = u * DOOR_HALF_GAP + n * HANDLE_OFFSET
        side = k + u * (PUSHER_RADIUS + HANDLE_RADIUS - 0.003)
        a_u, a_n = float((q - k) @ u), float((q - k) @ n)
        if 0.015 < a_u < 0.05 and abs(a_n) < 0.012:
            # Pushing the handle towards the hinge: follow the handle's circle, stay level with it.
            travel = DOOR_HALF_GAP * n - HANDLE_OFFSET * u
            travel = travel / float(np.linalg.norm(travel))
            v_c = -u * 0.7 + travel * 0.6 + n * (-a_n) * 10.0
            v_c = np.clip(v_c, -1.0, 1.0)
        elif 0.02 < a_u < 0.045 and 0.0 <= a_n < 0.09:
            v_c = -n * 1.0 + u * ((side - k) @ u - a_u) * 10.0
            v_c = v_c / max(1.0, float(np.linalg.norm(v_c)))
        else:
            v_c = _toward(q, side + n * 0.07)
    return np.clip(np.array([m * v_c[0], v_c[1]]), -1.0, 1.0)


@dataclass(frozen=True)
class DoorsSuite:
    """The registered ``coral-doors`` suite (see :class:`sim_eval.suites.Suite`)."""

    name: str = SUITE_NAME
    version: str = SUITE_VERSION

    def task_names(self) -> list[str]:
        return list(VARIANTS)

    def tasks(self) -> Sequence[TaskInfo]:
        steps = round(TIME_LIMIT / CONTROL_TIMESTEP)
        return [TaskInfo(name=n, instruction=instruction_for(n), max_steps=steps) for n in self.task_names()]

    def make_env(self, task: str, seed: int, **options: Any) -> Environment:
        built = build_task(task)
        return Environment(
            DoorsPhysics.build(built.mechanism),
            built,
            seed=seed,
            control_timestep=CONTROL_TIMESTEP,
            cameras=bool(options.get("cameras", False)),
            image_size=int(options.get("image_size", 64)),
        )


def build_task(name: str) -> DoorsTask:
    from sim_eval.tasks.registry import get_task_factory

    return get_task_factory(SUITE_NAME, name)()  # type: ignore[return-value]


def make_suite() -> DoorsSuite:
    return DoorsSuite()


def _register() -> None:
    from sim_eval.tasks.registry import register_task

    def factory(name: str) -> Callable[[], Task]:
        return lambda: DoorsTask(name)

    for name in VARIANTS:
        register_task(SUITE_NAME, name, factory(name))


_register()
