"""Shared fixtures. Importing `onevla.sim` first chooses MuJoCo's GL backend before mujoco is imported."""

import gymnasium as gym
import numpy as np
import pytest

from onevla.sim import contracts as C  # importing onevla.sim registers the envs and picks MUJOCO_GL

# Small images and one camera wherever the pictures themselves are not what a test is about.
FAST_KWARGS = {"image_size": 56, "cameras": (C.CAM_THIRD_PERSON,)}


def _make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **{**FAST_KWARGS, **kwargs})


@pytest.fixture
def make_env():
    """`make_env(env_id, **kwargs)`: a fresh env with the fast defaults, closed when the test ends."""
    made: list[gym.Env] = []

    def make(env_id: str, **kwargs) -> gym.Env:
        made.append(_make(env_id, **kwargs))
        return made[-1]

    yield make
    for env in made:
        env.close()


@pytest.fixture(scope="session")
def shared_env():
    """`shared_env(env_id, **kwargs)`: one env per distinct arguments for the whole run (building one costs
    about 0.3 s). Tests that use it reset it first: `reset(seed)` fully determines the episode."""
    cache: dict[tuple, gym.Env] = {}

    def get(env_id: str, **kwargs) -> gym.Env:
        key = (env_id, tuple(sorted(kwargs.items())))
        if key not in cache:
            cache[key] = _make(env_id, **kwargs)
        return cache[key]

    yield get
    for env in cache.values():
        env.close()


@pytest.fixture(scope="session")
def mani_action():
    """`mani_action(dx=.., dyaw=.., gripper=..)`: a unified action with only the named manipulation dims set
    (gripper open unless given).  (11,) float32"""

    def build(gripper: float = C.GRIPPER_OPEN, **deltas: float) -> np.ndarray:
        a = np.zeros(C.ACTION_DIM, dtype=np.float32)
        for name, value in deltas.items():
            a[C.ACTION_NAMES.index(name)] = value
        a[C.GRIPPER_INDEX] = gripper
        return a

    return build
