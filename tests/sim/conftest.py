"""Fixtures of the simulation tests."""

import gymnasium as gym
import numpy as np
import pytest

from onevla.sim import contracts as C


@pytest.fixture(scope="module")
def bridge():
    """The real carrot-on-plate scene (unwrapped) after a few expert-free steps, so the arm is off its
    keyframe."""
    env = gym.make("OneVLA/WidowX-PutCarrotOnPlate-v0", image_size=56, cameras=(C.CAM_THIRD_PERSON,))
    env.reset(seed=3)
    action = np.zeros(C.ACTION_DIM, dtype=np.float32)
    action[C.ACTION_NAMES.index("dx")] = 0.02
    action[C.ACTION_NAMES.index("dyaw")] = 0.2
    for _ in range(3):
        env.step(action)
    yield env.unwrapped
    env.close()
