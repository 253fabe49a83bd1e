"""The dm_env adapter: dm_env's own conformance mixin over every registered env, and the adapter's rules
(specs fit the observations, terminated and truncated map to their discounts, seeds repeat episodes, bad
actions get the env's error)."""

import unittest

import dm_env
import numpy as np
import pytest
from dm_env import test_utils

from onevla.errors import ActionError, ConfigError
from onevla.sim import contracts as C
from onevla.sim import dm_adapter
from onevla.sim.registry import SUITES

ENV_IDS = tuple(env_id for suite in SUITES.values() for env_id in suite.env_ids)
# env id -> C.TASK_NAVI or C.TASK_MANI
TASK_TYPE = {env_id: suite.task_type for suite in SUITES.values() for env_id in suite.env_ids}
NAV_ENV_IDS = tuple(env_id for env_id in ENV_IDS if TASK_TYPE[env_id] == C.TASK_NAVI)
# Small images, and an episode cap short enough that the mixin's 20-action sequences end episodes (and so
# exercise the reset after a LAST step).
FAST_KWARGS = {"image_size": 28, "max_steps": 6}


def random_action(env_id: str, rng: np.random.Generator) -> np.ndarray:
    """A valid action for `env_id`: for navigation a one-hot command (STOP among them, which terminates), for
    manipulation a uniform draw within the bounds.  (11,) float32"""
    if env_id in NAV_ENV_IDS:
        action = np.zeros(C.ACTION_DIM, dtype=np.float32)
        action[rng.integers(len(C.NAV_COMMANDS))] = 1.0
        return action
    return rng.uniform(C.ACTION_LOW, C.ACTION_HIGH).astype(np.float32)


def forward_action() -> np.ndarray:
    """Valid for every env and never terminates an episode: FORWARD in navigation, the arm held still with
    the gripper open in manipulation.  (11,) float32"""
    action = np.zeros(C.ACTION_DIM, dtype=np.float32)
    action[C.NAV_FORWARD_INDEX] = 1.0
    action[C.GRIPPER_INDEX] = C.GRIPPER_OPEN
    return action


class _ConformanceTest(test_utils.EnvironmentTestMixin):
    """dm_env's EnvironmentTestMixin for one env id (`env_id`, set by the subclasses made below)."""

    env_id: str

    def make_object_under_test(self):
        self.rng = np.random.default_rng(0)
        return dm_adapter.make(self.env_id, seed=0, **FAST_KWARGS)

    def make_action(self):
        return random_action(self.env_id, self.rng)


# One unittest class per env id, so that pytest collects the mixin's tests for each (the mixin is a
# unittest.TestCase mixin and cannot take pytest's parameters).
for _env_id in ENV_IDS:
    _name = "TestDmEnvConformance_" + _env_id.split("/")[-1].replace("-", "_")
    globals()[_name] = type(_name, (_ConformanceTest, unittest.TestCase), {"env_id": _env_id})


@pytest.fixture
def make_dm():
    """`make_dm(env_id, **kwargs)`: a DmEnv with the fast defaults, closed when the test ends."""
    made: list[dm_adapter.DmEnv] = []

    def make(env_id: str, **kwargs) -> dm_adapter.DmEnv:
        made.append(dm_adapter.make(env_id, **{**FAST_KWARGS, **kwargs}))
        return made[-1]

    yield make
    for env in made:
        env.close()


def assert_observations_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys() and a[C.OBS_IMAGES].keys() == b[C.OBS_IMAGES].keys()
    for cam in a[C.OBS_IMAGES]:
        np.testing.assert_array_equal(a[C.OBS_IMAGES][cam], b[C.OBS_IMAGES][cam], err_msg=cam)
    np.testing.assert_array_equal(a[C.OBS_STATE], b[C.OBS_STATE])
    assert a[C.OBS_INSTRUCTION].item() == b[C.OBS_INSTRUCTION].item()
    assert a[C.OBS_TASK].item() == b[C.OBS_TASK].item()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_observation_spec_matches_the_gym_observation(make_dm, env_id):
    env = make_dm(env_id, seed=0)
    spec, space = env.observation_spec(), env.gym_env.observation_space
    assert spec.keys() == set(C.OBS_KEYS)
    assert spec[C.OBS_IMAGES].keys() == space[C.OBS_IMAGES].keys()
    for cam, image_spec in spec[C.OBS_IMAGES].items():
        assert (image_spec.shape, image_spec.dtype) == ((28, 28, 3), np.uint8), cam
    assert (spec[C.OBS_STATE].shape, spec[C.OBS_STATE].dtype) == ((C.STATE_DIM,), np.float32)
    for key in (C.OBS_INSTRUCTION, C.OBS_TASK):
        assert isinstance(spec[key], dm_env.specs.StringArray) and spec[key].shape == ()
    action_spec = env.action_spec()
    assert (action_spec.shape, action_spec.dtype) == ((C.ACTION_DIM,), np.float32)
    np.testing.assert_array_equal(action_spec.minimum, C.ACTION_LOW)
    np.testing.assert_array_equal(action_spec.maximum, C.ACTION_HIGH)
    assert action_spec.name.split("\t") == list(C.ACTION_NAMES)

    first = env.reset()
    gym_observation, _ = env.gym_env.reset(seed=0)  # the same episode, straight from gymnasium
    for timestep in (first, env.step(random_action(env_id, np.random.default_rng(1)))):
        observation = timestep.observation
        for cam, image in observation[C.OBS_IMAGES].items():
            spec[C.OBS_IMAGES][cam].validate(image)
            assert image.dtype == np.uint8, cam
        assert observation[C.OBS_STATE].dtype == np.float32
        spec[C.OBS_STATE].validate(observation[C.OBS_STATE])
        for key in (C.OBS_INSTRUCTION, C.OBS_TASK):
            value = observation[key]
            spec[key].validate(value)
            assert value.dtype == object and value.shape == () and type(value.item()) is str
    assert first.observation[C.OBS_INSTRUCTION].item() == gym_observation[C.OBS_INSTRUCTION]
    assert first.observation[C.OBS_TASK].item() == gym_observation[C.OBS_TASK] == TASK_TYPE[env_id]


@pytest.mark.parametrize("env_id", NAV_ENV_IDS)
def test_terminated_is_last_with_discount_zero(make_dm, env_id):
    """Navigation's STOP terminates the episode (Bridge terminates only when its physics diverges)."""
    env = make_dm(env_id, seed=0)
    env.reset()
    stop = np.zeros(C.ACTION_DIM, dtype=np.float32)
    stop[C.NAV_STOP_INDEX] = 1.0
    timestep = env.step(stop)
    assert timestep.step_type is dm_env.StepType.LAST and timestep.discount == 0.0
    assert env.last_info[C.INFO_STOPPED] and env.last_info[C.INFO_ELAPSED_STEPS] == 1
    assert env.step(stop).step_type is dm_env.StepType.FIRST  # the next step resets, ignoring the action


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_truncated_is_last_with_discount_one_and_keeps_the_final_info(make_dm, env_id):
    env = make_dm(env_id, seed=0, max_steps=2)
    env.reset()
    forward = forward_action()
    middle, last = env.step(forward), env.step(forward)
    assert middle.step_type is dm_env.StepType.MID and middle.discount == 1.0
    assert last.step_type is dm_env.StepType.LAST and last.discount == 1.0
    assert env.last_info[C.INFO_ELAPSED_STEPS] == 2 and C.INFO_SUCCESS in env.last_info
    assert last.reward == float(env.last_info[C.INFO_SUCCESS])
    after = env.step(forward)
    assert after.step_type is dm_env.StepType.FIRST and env.last_info[C.INFO_ELAPSED_STEPS] == 0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_gives_the_same_first_observation(make_dm, env_id):
    env_a, env_b = make_dm(env_id, seed=7), make_dm(env_id, seed=7)
    assert_observations_equal(env_a.reset().observation, env_b.reset().observation)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_episode_i_is_seeded_with_seed_plus_i_and_reset_seed_restarts_the_count(make_dm, env_id):
    env = make_dm(env_id, seed=7, max_steps=1)
    action = random_action(env_id, np.random.default_rng(0))
    seeds = []
    first = env.reset()
    seeds.append(env.last_info[C.INFO_EPISODE_SEED])
    env.step(action)  # LAST (max_steps 1, or STOP)
    env.step(action)  # the automatic reset: episode 1
    seeds.append(env.last_info[C.INFO_EPISODE_SEED])
    again = env.reset(seed=7)
    seeds.append(env.last_info[C.INFO_EPISODE_SEED])
    env.reset()
    seeds.append(env.last_info[C.INFO_EPISODE_SEED])
    assert seeds == [7, 8, 7, 8]
    assert_observations_equal(first.observation, again.observation)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_action_gets_the_env_error_and_the_episode_goes_on(make_dm, env_id):
    env = make_dm(env_id, seed=0)
    env.reset()
    with pytest.raises(ActionError, match=r"shape \(11,\)"):
        env.step(np.zeros(3, dtype=np.float32))
    nan = random_action(env_id, np.random.default_rng(0))
    nan[C.ACTION_NAMES.index("dx")] = np.nan
    with pytest.raises(ActionError, match="non-finite"):
        env.step(nan)
    if env_id in NAV_ENV_IDS:
        with pytest.raises(ActionError, match="select no command"):
            env.step(np.zeros(C.ACTION_DIM, dtype=np.float32))  # the manipulation no-op
    timestep = env.step(forward_action())
    assert timestep.step_type is dm_env.StepType.MID and env.last_info[C.INFO_ELAPSED_STEPS] == 1


def test_unknown_env_id_lists_the_valid_ones():
    with pytest.raises(ConfigError, match=r"valid ids: .*OneVLA/Nav-R2R-v0"):
        dm_adapter.make("OneVLA/WidowX-PutBananaInBowl-v0")


def test_env_id_passed_to_the_constructor_points_to_make():
    with pytest.raises(ConfigError, match=r"make\('OneVLA/Nav-R2R-v0'\)"):
        dm_adapter.DmEnv("OneVLA/Nav-R2R-v0")


@pytest.mark.parametrize("seed", [-1, 1.5, True, "0"])
def test_invalid_seed_is_refused(seed):
    with pytest.raises(ConfigError, match="non-negative integer"):
        dm_adapter.make(ENV_IDS[0], seed=seed)
