"""Every registered task of every built-in suite: spec, determinism, randomisation, oracle, do-nothing.

Plus what each family is for: ``coral-tabletop``'s success is the named block
in the named zone; ``coral-doors``' variants look the same and want
conflicting behaviour (each variant's oracle fails every other variant).
"""

from __future__ import annotations

import numpy as np
import pytest

from manager.errors import ConfigError
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.suites import Env, Suite, available_suites, find_task, get_suite, register_suite
from sim_eval.tasks import make
from sim_eval.tasks.doors import OPEN_ANGLE, DoorsTask
from sim_eval.tasks.registry import registered_tasks
from sim_eval.tasks.tabletop import STATE_DIM, ZONE_RADIUS, TabletopSuite

SUITE = "coral-tabletop"
FAMILIES = ("coral-tabletop", "coral-doors")
TASKS = [t.name for t in get_suite(SUITE).tasks()]
CASES = [pytest.param(f, t.name, id=f"{f}/{t.name}") for f in FAMILIES for t in get_suite(f).tasks()]
DOORS = [t.name for t in get_suite("coral-doors").tasks()]
RANDOM_COORDINATES = {"coral-tabletop": [True] * 8, "coral-doors": [True, True, True, False, True, False, False, False]}
ORACLE_SEEDS = range(EVAL_SEED_BASE, EVAL_SEED_BASE + 20)


def _run(env: Env, policy: str) -> dict[str, object]:
    env.reset()
    done = False
    info: dict[str, object] = {}
    while not done:
        action = env.oracle_action() if policy == "oracle" else np.zeros(2)  # type: ignore[attr-defined]
        _, _, done, info = env.step(action)
    return info


def test_builtin_families_are_registered() -> None:
    assert set(FAMILIES) <= set(available_suites())
    for family in FAMILIES:
        assert sorted(t.name for t in get_suite(family).tasks()) == sorted(registered_tasks(family))


@pytest.mark.parametrize("family", FAMILIES)
def test_every_instruction_has_a_sibling_one_word_away(family: str) -> None:
    instructions = [t.instruction for t in get_suite(family).tasks()]
    assert len(set(instructions)) == len(instructions)
    for text in instructions:
        words = text.split()
        assert any(
            len(other.split()) == len(words) and sum(a != b for a, b in zip(words, other.split(), strict=True)) == 1
            for other in instructions
            if other != text
        ), text


def test_tabletop_has_ten_or_more_tasks() -> None:
    suite = get_suite(SUITE)
    assert isinstance(suite, Suite)
    assert len(suite.tasks()) >= 10


@pytest.mark.parametrize(("family", "task"), CASES)
def test_observation_spec_and_finite(family: str, task: str) -> None:
    env = make(family, task, seed=EVAL_SEED_BASE)
    assert isinstance(env, Env)
    spec = env.observation_spec()  # type: ignore[attr-defined]
    obs = env.reset()
    assert set(obs) == set(spec)
    for key, s in spec.items():
        s.validate(obs[key])
        assert obs[key].dtype == np.dtype(s.dtype)
    assert obs["state"].shape == (STATE_DIM,)
    for _ in range(20):
        obs, reward, done, info = env.step(np.random.default_rng(0).uniform(-1, 1, 2))
        assert np.all(np.isfinite(obs["state"]))
        assert reward in (0.0, 1.0) and isinstance(done, bool) and "success" in info


@pytest.mark.parametrize(("family", "task"), CASES)
def test_determinism_for_a_seed(family: str, task: str) -> None:
    a, b = make(family, task, seed=123), make(family, task, seed=123)
    np.testing.assert_array_equal(a.reset()["state"], b.reset()["state"])
    action = np.array([0.5, -0.3])
    for _ in range(30):
        oa, *_ = a.step(action)
        ob, *_ = b.step(action)
    np.testing.assert_array_equal(oa["state"], ob["state"])


@pytest.mark.parametrize(("family", "task"), CASES)
def test_initial_states_are_randomized(family: str, task: str) -> None:
    starts = np.stack([make(family, task, seed=s).reset()["state"] for s in range(20)])
    positions = starts[:, [i for i in range(STATE_DIM) if i % 4 < 2]]
    assert len({tuple(np.round(p, 6)) for p in positions}) == 20
    moved = positions.std(axis=0) > 0.01
    # Tabletop: the puck and three blocks anywhere. Doors: the puck anywhere, the handle and the button
    # shifted along the wall (their y is the wall's), the fourth slot empty.
    assert moved.tolist() == RANDOM_COORDINATES[family]
    # Consecutive episodes of one env differ too (the env's generator advances).
    env = make(family, task, seed=7)
    assert not np.array_equal(env.reset()["state"], env.reset()["state"])


@pytest.mark.parametrize(("family", "task"), CASES)
def test_oracle_solves_it(family: str, task: str) -> None:
    results = [_run(make(family, task, seed=s), "oracle") for s in ORACLE_SEEDS]
    solved = sum(bool(r["success"]) for r in results)
    assert solved >= 0.95 * len(results), results  # the 100-seed figure is sim_eval.bench's


@pytest.mark.parametrize(("family", "task"), CASES)
def test_doing_nothing_fails(family: str, task: str) -> None:
    env = make(family, task, seed=EVAL_SEED_BASE)
    info = _run(env, "zero")
    assert info["success"] is False and info["timeout"] is True
    assert info["steps"] == env.max_steps


def test_success_is_the_named_block_in_the_named_zone() -> None:
    """Solving a sibling task (other zone, other block) does not count."""
    env = make(SUITE, "push-red-right", seed=EVAL_SEED_BASE)
    _run(env, "oracle")
    physics = env.physics  # type: ignore[attr-defined]
    assert np.linalg.norm(physics.position("red") - np.array([0.22, 0.0])) < ZONE_RADIUS
    for sibling in ("push-red-left", "push-blue-right"):
        assert not make(SUITE, sibling, seed=0).task.success(physics)  # type: ignore[attr-defined]


def test_door_variants_look_the_same_before_anything_moves() -> None:
    """The hidden part (hinge side, swing direction, rail direction) is not in the observation."""
    for seed in (EVAL_SEED_BASE, 5):
        first = [make("coral-doors", t, seed=seed).reset()["state"] for t in DOORS]
        for other in first[1:]:
            np.testing.assert_array_equal(first[0], other)


def test_door_variants_conflict() -> None:
    """Each variant's oracle solves its own variant and none of the others from the same start states."""
    for own in DOORS:
        oracle = DoorsTask(own)
        for other in DOORS:
            for seed in (EVAL_SEED_BASE, EVAL_SEED_BASE + 1):
                env = make("coral-doors", other, seed=seed)
                env.reset()
                done, info = False, {}
                while not done:
                    _, _, done, info = env.step(oracle.oracle_action(env.physics))  # type: ignore[attr-defined]
                assert info["success"] is (own == other), (own, other, seed)


def test_door_success_is_the_swing_angle() -> None:
    env = make("coral-doors", "door-pull-right", seed=EVAL_SEED_BASE)
    info = _run(env, "oracle")
    physics = env.physics  # type: ignore[attr-defined]
    assert info["success"] and physics.door_opening() >= OPEN_ANGLE
    assert physics.door_angle() > 0  # a right-hinged door swings towards the robot counter-clockwise
    assert abs(physics.button_travel()) < 1e-6  # the button was never touched


def test_unknown_names_are_clear_errors() -> None:
    with pytest.raises(ConfigError, match="no task 'push-pink-left'"):
        make(SUITE, "push-pink-left", seed=0)
    with pytest.raises(ConfigError, match="no task 'door-kick-left'"):
        make("coral-doors", "door-kick-left", seed=0)
    with pytest.raises(ConfigError, match="unknown suite 'nope'"):
        get_suite("nope")
    with pytest.raises(ConfigError, match="no task named or instructed"):
        find_task(get_suite(SUITE), "stack the cups")
    assert find_task(get_suite(SUITE), "Push the RED block to the left zone.").name == "push-red-left"


@pytest.mark.parametrize("family", FAMILIES)
def test_bad_action_is_rejected(family: str) -> None:
    env = make(family, get_suite(family).tasks()[0].name, seed=0)
    env.reset()
    with pytest.raises(ValueError, match="not finite"):
        env.step(np.array([np.nan, 0.0]))


def test_suites_are_pluggable_by_name() -> None:
    register_suite("test-tabletop-copy", lambda: TabletopSuite(name="test-tabletop-copy"), replace=True)
    assert "test-tabletop-copy" in available_suites()
    suite = get_suite("test-tabletop-copy")
    assert suite.name == "test-tabletop-copy"
    assert get_suite("sim_eval.tasks.tabletop:make_suite").version == suite.version
    with pytest.raises(ConfigError, match="already registered"):
        register_suite(SUITE, TabletopSuite)


@pytest.mark.parametrize("family", FAMILIES)
def test_camera_observation_or_clear_skip(family: str) -> None:
    try:
        env = make(family, get_suite(family).tasks()[0].name, seed=0, cameras=True, image_size=32)
        obs = env.reset()
    except ConfigError as exc:
        pytest.skip(f"offscreen rendering unavailable here: {exc.message}")
    assert obs["image"].shape == (32, 32, 3) and obs["image"].dtype == np.uint8
    assert obs["image"].std() > 0  # an actual picture, not a blank buffer
    env.close()
