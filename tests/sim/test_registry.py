"""The registry and the env config: every id passes gymnasium's checker; bad settings fail at construction."""

import gymnasium as gym
import pytest
from gymnasium.utils.env_checker import check_env

from onevla.errors import ConfigError
from onevla.sim.bridge_env import BridgeEnv
from onevla.sim.suites import SUITES
from onevla.sim.tasks import TASKS

BRIDGE_ENV_IDS = SUITES["bridge"].env_ids
ENV_ID = "OneVLA/WidowX-PutCarrotOnPlate-v0"


def test_bridge_suite_registers_one_env_per_task():
    assert sorted(BRIDGE_ENV_IDS) == sorted(task.env_id("WidowX") for task in TASKS.values())
    assert all(env_id in gym.registry for env_id in BRIDGE_ENV_IDS)


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is")
@pytest.mark.parametrize("env_id", BRIDGE_ENV_IDS)
def test_gymnasium_env_checker_passes(make_env, env_id):
    """Built with render_mode="rgb_array" so that the render check runs too. The checker warns that the
    state Box is unbounded (-inf, inf), which it is by design (positions, 6D rotation); that is filtered."""
    env = make_env(env_id, render_mode="rgb_array")
    check_env(env.unwrapped)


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
        ("cameras", ("third_person", "overhead"), "wrist"),
        ("cameras", (), "third_person"),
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
