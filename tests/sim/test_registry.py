"""The registry and the env config: bad settings (unknown keywords too)
fail at construction; no id steps on after its episode has ended."""

import copy
import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from onevla.errors import ConfigError, EpisodeEndedError
from onevla.sim import contracts as C
from onevla.sim.bridge.env import BridgeEnv, BridgeEnvConfig
from onevla.sim.bridge.tasks import TASKS
from onevla.sim.nav.env import NavEnvConfig
from onevla.sim.registry import NAV_ENV_IDS, SUITES

BRIDGE_ENV_IDS = (*SUITES["bridge"].env_ids, *SUITES["franka"].env_ids)
ENV_ID = "OneVLA/WidowX-PutCarrotOnPlate-v0"


@pytest.mark.parametrize(
    ("suite", "robot", "prefix"), [("bridge", "widowx", "WidowX"), ("franka", "franka", "Franka")]
)
def test_each_arm_has_a_suite_with_one_env_per_task(suite, robot, prefix):
    env_ids = SUITES[suite].env_ids
    assert SUITES[suite].robot == robot
    assert sorted(env_ids) == sorted(task.env_id(prefix) for task in TASKS.values())
    assert all(env_id in gym.registry for env_id in env_ids)
    assert all(gym.spec(env_id).kwargs["robot"] == robot for env_id in env_ids)


def test_unknown_task_lists_the_valid_ones():
    with pytest.raises(ConfigError) as exc:
        BridgeEnv(task="PutBananaInBowl")
    assert "PutBananaInBowl" in str(exc.value)
    assert all(name in str(exc.value) for name in TASKS)


@pytest.mark.parametrize(
    ("field", "value", "valid"),
    [
        ("split", "test", "benchmark"),
        ("randomization", "extreme", "full"),
        ("image_size", 100, "28"),
        ("image_size", 0, "28"),
        ("max_steps", 0, "positive"),
        ("max_steps", -5, "positive"),
        ("protocol", "maniskill", "simpler"),
        ("cameras", ("third_person", "overhead"), "wrist"),
        ("cameras", (), "third_person"),
        ("robot", "ur5", "franka"),
    ],
)
def test_bad_config_value_is_a_config_error_at_construction(field, value, valid):
    """Each message names the field and what would be right."""
    with pytest.raises(ConfigError) as exc:
        gym.make(ENV_ID, **{field: value})
    assert field in str(exc.value) and valid in str(exc.value)


def test_episode_truncates_exactly_at_max_steps(make_env, mani_action):
    env = make_env(ENV_ID, max_steps=5)
    env.reset(seed=0)
    for step in range(1, 6):
        _, _, terminated, truncated, info = env.step(mani_action())
        assert not terminated
        assert truncated == (step == 5), step
        assert info["elapsed_steps"] == step


ALL_ENV_IDS = (*BRIDGE_ENV_IDS, *NAV_ENV_IDS)
FIELDS = {**{e: BridgeEnvConfig for e in BRIDGE_ENV_IDS}, **{e: NavEnvConfig for e in NAV_ENV_IDS}}


def _small(env_id: str) -> dict:
    """Fast keyword arguments valid for `env_id` (the navigation envs have only the ego camera)."""
    return {"cameras": (C.CAM_EGO,)} if env_id in NAV_ENV_IDS else {}


def _valid_action(env_id: str) -> np.ndarray:
    """An action every env of the id's suite takes: FORWARD for navigation, a small dx for manipulation."""
    a = np.zeros(C.ACTION_DIM, dtype=np.float32)
    if env_id in NAV_ENV_IDS:
        a[C.NAV_FORWARD_INDEX] = 1.0
    else:
        a[C.ACTION_NAMES.index("dx")] = 0.01
    a[C.GRIPPER_INDEX] = C.GRIPPER_OPEN
    return a


def _episode_snapshot(u) -> tuple:
    """The physics state and every per-episode quantity the metrics come from."""
    track = {k: (vars(v).copy() if hasattr(v, "__dict__") else v) for k, v in vars(u._track).items()}
    return u.physics_state(), copy.deepcopy(track)


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_unknown_make_keyword_is_a_config_error_listing_the_valid_fields(env_id):
    with pytest.raises(ConfigError) as exc:
        gym.make(env_id, imagesize=64)
    message = str(exc.value)
    assert "'imagesize'" in message and "image_size" in message
    assert all(f.name in message for f in dataclasses.fields(FIELDS[env_id]))


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_step_after_the_episode_ended_raises_and_changes_nothing(make_env, env_id):
    """Truncated at max_steps=2, the env refuses further steps: nothing moves, no metric changes, until a
    reset starts the next episode."""
    env = make_env(env_id, max_steps=2, **_small(env_id))
    u = env.unwrapped
    env.reset(seed=0)
    for _ in range(2):
        *_, terminated, truncated, info = env.step(_valid_action(env_id))
    assert truncated and not terminated and info[C.INFO_ELAPSED_STEPS] == 2
    before = _episode_snapshot(u)
    with pytest.raises(EpisodeEndedError, match=r"truncated at step 2.*reset\(\)") as exc:
        env.step(_valid_action(env_id))
    assert isinstance(exc.value, RuntimeError)
    np.testing.assert_equal(_episode_snapshot(u), before)
    env.reset(seed=0)
    *_, info = env.step(_valid_action(env_id))
    assert info[C.INFO_ELAPSED_STEPS] == 1


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_step_before_the_first_reset_is_a_clear_error(make_env, env_id):
    u = make_env(env_id, **_small(env_id)).unwrapped  # unwrapped: gym.make's order wrapper checks this too
    with pytest.raises(EpisodeEndedError, match=r"before the first reset\(\)"):
        u.step(_valid_action(env_id))


def test_importing_onevla_sim_registers_every_env_id():
    """The convention of ale_py and gymnasium_robotics: no side-effect import of a submodule is needed."""
    import subprocess
    import sys

    code = "import gymnasium, onevla.sim as s; print(set(s.registry.env_ids()) <= set(gymnasium.registry))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "True", out.stderr[-2000:]


def test_make_of_an_unknown_id_names_the_closest_and_lists_the_valid_ones():
    from onevla.sim import registry

    with pytest.raises(ConfigError) as exc:
        registry.make("OneVLA/WidowX-PutCarotOnPlate-v0")
    assert "did you mean 'OneVLA/WidowX-PutCarrotOnPlate-v0'" in str(exc.value)
    assert all(env_id in str(exc.value) for env_id in registry.env_ids())
    assert set(registry.env_ids()) == {*BRIDGE_ENV_IDS, *NAV_ENV_IDS}
