"""Episodes are functions of their seed and actions."""

import mujoco
import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.bridge.expert import BridgeExpert, ExpertConfig
from onevla.sim.registry import SUITES

BRIDGE_ENV_IDS = SUITES["bridge"].env_ids
SPLITS = ("benchmark", "train")
FULL_PHYSICS = mujoco.mjtState.mjSTATE_FULLPHYSICS


def random_actions(seed: int, n: int) -> np.ndarray:
    """`n` actions drawn uniformly within the action bounds.  (n, 11) float32"""
    rng = np.random.default_rng(seed)
    return rng.uniform(C.ACTION_LOW, C.ACTION_HIGH, (n, C.ACTION_DIM)).astype(np.float32)


def _split_kwargs(split: str) -> dict:
    return {"split": split, "randomization": "full"} if split == "train" else {"split": split}


def physics_state(env) -> np.ndarray:
    u = env.unwrapped
    state = np.empty(mujoco.mj_stateSize(u.model, FULL_PHYSICS))
    mujoco.mj_getState(u.model, u.data, state, FULL_PHYSICS)
    return state


def assert_obs_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    assert a["images"].keys() == b["images"].keys()
    for cam in a["images"]:
        np.testing.assert_array_equal(a["images"][cam], b["images"][cam], err_msg=cam)
    np.testing.assert_array_equal(a["state"], b["state"])
    assert a["instruction"] == b["instruction"] and a["task"] == b["task"]


def scene_look(env) -> dict:
    """Model fields an episode's randomisation writes (colours, lights, camera)."""
    m = env.unwrapped.model
    return {
        k: getattr(m, k).copy() for k in ("geom_rgba", "light_pos", "light_diffuse", "cam_pos", "cam_quat")
    }


@pytest.mark.parametrize("split", SPLITS)
@pytest.mark.parametrize("env_id", BRIDGE_ENV_IDS)
def test_two_instances_with_same_seed_and_actions_give_identical_episodes(make_env, env_id, split):
    """Both cameras at 112 px: images are part of what must match."""
    kwargs = {**_split_kwargs(split), "image_size": 112, "cameras": ("third_person", "wrist")}
    env_a, env_b = make_env(env_id, **kwargs), make_env(env_id, **kwargs)
    obs_a, info_a = env_a.reset(seed=3)
    obs_b, info_b = env_b.reset(seed=3)
    assert_obs_equal(obs_a, obs_b)
    assert info_a == info_b
    for action in random_actions(seed=11, n=50):
        out_a, out_b = env_a.step(action), env_b.step(action)
        assert_obs_equal(out_a[0], out_b[0])
        assert out_a[1:] == out_b[1:]  # reward, terminated, truncated, info
    np.testing.assert_array_equal(physics_state(env_a), physics_state(env_b))


@pytest.mark.parametrize("split", SPLITS)
@pytest.mark.parametrize("env_id", BRIDGE_ENV_IDS)
def test_reset_with_same_seed_gives_same_episode_whatever_came_before(shared_env, env_id, split):
    """reset(42), steps, reset(7), steps, reset(42): the two 42 episodes match, also one step in."""
    env = shared_env(env_id, **_split_kwargs(split))
    actions = random_actions(seed=5, n=6)

    def episode_start(seed: int):
        obs, info = env.reset(seed=seed)
        snapshot = (obs, info, env.unwrapped.layout_dict(), physics_state(env), scene_look(env))
        step = env.step(actions[0])
        return snapshot, step, physics_state(env)

    first, first_step, first_after = episode_start(42)
    for action in actions[1:]:
        env.step(action)
    other, _, _ = episode_start(7)
    for action in actions[1:]:
        env.step(action)
    third, third_step, third_after = episode_start(42)

    assert first[2] != other[2]  # seed 7 is a different scene, so the comparison means something
    assert_obs_equal(first[0], third[0])
    assert first[1] == third[1]
    assert first[2] == third[2]
    np.testing.assert_array_equal(first[3], third[3])
    for key in first[4]:
        np.testing.assert_array_equal(first[4][key], third[4][key], err_msg=key)
    assert_obs_equal(first_step[0], third_step[0])
    assert first_step[1:] == third_step[1:]
    np.testing.assert_array_equal(first_after, third_after)


@pytest.mark.parametrize("env_id", BRIDGE_ENV_IDS)
def test_expert_actions_replayed_open_loop_give_identical_state_trajectory(make_env, env_id):
    """A recorded demo (seed + actions) replayed in a fresh env reproduces every full-physics state."""
    seed = 4
    recorder = make_env(env_id, split="train", randomization="full")
    obs, _ = recorder.reset(seed=seed)
    expert = BridgeExpert(recorder.unwrapped, ExpertConfig(noise_pos=0.01))
    expert.reset(seed)
    states, actions = [physics_state(recorder)], []
    for _ in range(80):
        action = expert.act(obs).action
        obs, _, terminated, truncated, _ = recorder.step(action)
        actions.append(action)
        states.append(physics_state(recorder))
        assert not (terminated or truncated)

    replay = make_env(env_id, split="train", randomization="full")
    replay.reset(seed=seed)
    np.testing.assert_array_equal(physics_state(replay), states[0])
    for t, action in enumerate(actions, start=1):
        replay.step(action)
        np.testing.assert_array_equal(physics_state(replay), states[t], err_msg=f"step {t}")


def _expert_trajectory(env, seed: int, steps: int) -> list[np.ndarray]:
    env.reset(seed=seed)
    expert = BridgeExpert(env.unwrapped, ExpertConfig())
    expert.reset(seed)
    obs, states = None, []
    for _ in range(steps):
        obs, *_ = env.step(expert.act(obs).action)
        states.append(physics_state(env))
    return states


@pytest.mark.parametrize("env_id", BRIDGE_ENV_IDS)
def test_episode_on_a_reused_env_equals_the_same_episode_on_a_fresh_env(make_env, env_id):
    """Expert actions move the arm for real, so any controller or IK state surviving a reset would show."""
    reused = make_env(env_id, split="benchmark")
    _expert_trajectory(reused, seed=3, steps=25)  # an earlier episode on the same env
    again = _expert_trajectory(reused, seed=5, steps=25)
    fresh = _expert_trajectory(make_env(env_id, split="benchmark"), seed=5, steps=25)
    for k, (a, b) in enumerate(zip(again, fresh, strict=True)):
        np.testing.assert_array_equal(a, b, err_msg=f"step {k}")
