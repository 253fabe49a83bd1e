"""The env protocol (sim/env.py), written once over every env id of the registry: gymnasium's checker, the
protocol's methods, episodes as functions of seed and actions, bad actions refused with the state untouched,
and a restored physics state rendering the same frame (what replay relies on)."""

import json

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from onevla.errors import ActionError
from onevla.sim import contracts as C
from onevla.sim import registry
from onevla.sim.env import SimEnv

ENV_IDS = registry.env_ids()
STEPS = 3


def _make(env_id: str, **kwargs) -> gym.Env:
    """The env at 56 px with one camera (the world's first), for speed."""
    camera = C.CAM_EGO if registry.suite_of(env_id).task_type == C.TASK_NAVI else C.CAM_THIRD_PERSON
    return registry.make(env_id, image_size=56, cameras=(camera,), **kwargs)


def _actions(seed: int, n: int) -> np.ndarray:
    """`n` actions drawn uniformly within the action bounds (a navigation one runs its largest command).
    (n, 11) float32"""
    return (
        np.random.default_rng(seed).uniform(C.ACTION_LOW, C.ACTION_HIGH, (n, C.ACTION_DIM)).astype(np.float32)
    )


def _rollout(env: gym.Env, seed: int) -> list:
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for action in _actions(seed, STEPS):
        obs, _, terminated, truncated, info = env.step(action)
        out.append((obs, info))
        if terminated or truncated:
            break
    return out


@pytest.fixture(params=ENV_IDS)
def env(request):
    made = _make(request.param)
    yield made
    made.close()


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is")
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_env_checker_passes(env_id):
    """The state Box is unbounded by design (positions, 6D rotation): the checker's warning is filtered."""
    env = _make(env_id, render_mode="rgb_array")
    try:
        check_env(env.unwrapped)
    finally:
        env.close()


def test_the_env_implements_the_protocol(env):
    obs, info = env.reset(seed=5)
    base = env.unwrapped
    assert isinstance(base, SimEnv)
    assert base.task_type in C.TASK_TYPES and obs[C.OBS_TASK] == base.task_type
    assert base.task_type == registry.suite_of(env.spec.id).task_type
    assert base.episode_seed == 5 and info[C.INFO_EPISODE_SEED] == 5
    assert set(obs) == set(C.OBS_KEYS) and set(obs[C.OBS_IMAGES]) == set(base.config.cameras)
    camera = base.config.cameras[0]
    np.testing.assert_array_equal(base.render_camera(camera), obs[C.OBS_IMAGES][camera])
    assert base.state().shape == (C.STATE_DIM,) and base.state().dtype == np.float32
    layout = json.loads(json.dumps(base.layout_dict()))  # JSON-able, as the datasets store it
    assert layout["episode_seed"] == 5 and C.SCENE_GEOMETRY_VERSION in layout


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_and_actions_give_the_same_episode_on_two_envs(env_id):
    a, b = _make(env_id), _make(env_id)
    try:
        for (obs_a, info_a), (obs_b, info_b) in zip(_rollout(a, 11), _rollout(b, 11), strict=True):
            for cam in obs_a[C.OBS_IMAGES]:
                np.testing.assert_array_equal(obs_a[C.OBS_IMAGES][cam], obs_b[C.OBS_IMAGES][cam])
            np.testing.assert_array_equal(obs_a[C.OBS_STATE], obs_b[C.OBS_STATE])
            assert obs_a[C.OBS_INSTRUCTION] == obs_b[C.OBS_INSTRUCTION]
            assert json.dumps(info_a, sort_keys=True, default=str) == json.dumps(
                info_b, sort_keys=True, default=str
            )
        np.testing.assert_array_equal(a.unwrapped.physics_state(), b.unwrapped.physics_state())
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize(
    "bad",
    [
        np.full(C.ACTION_DIM, np.nan, np.float32),
        np.zeros(C.ACTION_DIM - 1, np.float32),
        np.zeros((1, C.ACTION_DIM)),
    ],
    ids=["nan", "short", "batched"],
)
def test_a_bad_action_is_refused_and_changes_nothing(env, bad):
    env.reset(seed=2)
    before = env.unwrapped.physics_state()
    with pytest.raises(ActionError):
        env.step(bad)
    np.testing.assert_array_equal(env.unwrapped.physics_state(), before)


def test_a_restored_physics_state_renders_the_same_frame(env):
    """What replay does: the stored full physics state, set on a fresh episode of the same seed, gives the
    recorded frame back."""
    frames = _rollout(env, 7)
    obs, _ = frames[-1]
    state = env.unwrapped.physics_state()
    env.reset(seed=7)
    base = env.unwrapped
    mujoco.mj_setState(base.model, base.data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(base.model, base.data)
    camera = base.config.cameras[0]
    np.testing.assert_array_equal(base.render_camera(camera), obs[C.OBS_IMAGES][camera])
