"""A real recorded expert episode replays from its stored simulator states to the stored images."""

import shutil

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from tiny_dataset import strip_geometry_version

from onevla.errors import DataError
from onevla.sim import contracts as C
from onevla.sim.bridge.expert import BridgeExpert
from onevla.sim.data import schema as S
from onevla.sim.data.check import check_dataset
from onevla.sim.data.reader import DatasetReader
from onevla.sim.data.writer import DatasetWriter, encode_episode
from onevla.sim.recording.replay import episode_env, replay_episode

ENV_ID = "OneVLA/WidowX-PutCarrotOnPlate-v0"
STEPS = 30  # frames recorded: approach and descent, the arm and the wrist camera moving


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One expert episode recorded as the generator does (the frame before each step), written to disk."""
    env = gym.make(ENV_ID, split="benchmark", image_size=56)
    base = env.unwrapped
    obs, _ = env.reset(seed=5)
    expert = BridgeExpert(base)
    expert.reset(base.episode_seed)
    n_state = mujoco.mj_stateSize(base.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    spec = S.DatasetSpec(suite="bridge", robot="widowx", fps=5, cameras=base.config.cameras, image_size=56,
                         state_dim=C.STATE_DIM, action_dim=C.ACTION_DIM, native_action_dim=7,
                         sim_state_dim=n_state, action_names=C.ACTION_NAMES)  # fmt: skip
    frames = []
    for _ in range(STEPS):
        step = expert.act(obs)
        sim_state = np.empty(n_state)
        mujoco.mj_getState(base.model, base.data, sim_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        frame = {S.IMAGE_PREFIX + cam: image for cam, image in obs[C.OBS_IMAGES].items()}
        frame.update({
            S.STATE: obs[C.OBS_STATE], S.SIM_STATE: sim_state, S.ACTION: step.label,
            S.ACTION_EXECUTED: step.action, S.ACTION_NATIVE: step.label[C.MANI_SLICE].copy(),
            S.TASK_TYPE: obs[C.OBS_TASK], S.COT: step.cot, S.INSTRUCTION: obs[C.OBS_INSTRUCTION],
        })  # fmt: skip
        frames.append(frame)
        obs, *_ = env.step(step.action)
    meta = {S.EP_SEED: 5, S.EP_SUITE: "bridge", S.EP_ENV_ID: ENV_ID, S.EP_SPLIT: "benchmark",
            S.EP_SCENE: base.layout_dict(), S.EP_METRICS: {"success": False}}  # fmt: skip
    env.close()
    root = tmp_path_factory.mktemp("recorded")
    DatasetWriter(root, spec).write_episode(encode_episode(spec, frames), meta)
    return root, frames


def test_replayed_images_equal_the_recorded_ones(recorded):
    root, frames = recorded
    reader = DatasetReader(root)
    assert check_dataset(root) == []
    replayed = replay_episode(reader, 0)
    stored = reader.episode(0)
    assert set(replayed) == {C.CAM_THIRD_PERSON, C.CAM_WRIST}
    for cam, images in replayed.items():
        key = S.IMAGE_PREFIX + cam
        np.testing.assert_array_equal(stored[key], np.stack([f[key] for f in frames]))  # PNG is lossless
        assert images.shape == (STEPS, 56, 56, 3)
        np.testing.assert_array_equal(images, stored[key], err_msg=cam)
    assert not np.array_equal(
        stored[S.IMAGE_PREFIX + C.CAM_WRIST][0], stored[S.IMAGE_PREFIX + C.CAM_WRIST][-1]
    )


def test_replay_renders_at_another_resolution(recorded):
    root, _ = recorded
    replayed = replay_episode(DatasetReader(root), 0, image_size=112, cameras=(C.CAM_WRIST,))
    assert list(replayed) == [C.CAM_WRIST]
    assert replayed[C.CAM_WRIST].shape == (STEPS, 112, 112, 3) and replayed[C.CAM_WRIST].dtype == np.uint8


def test_an_episode_recorded_with_other_object_geometry_is_not_replayed(recorded, tmp_path):
    """Its stored states belong to other objects; the refusal names the versions and what to do."""
    root, _ = recorded
    assert DatasetReader(root).episodes[0][S.EP_SCENE][C.SCENE_GEOMETRY_VERSION] == C.BRIDGE_GEOMETRY_VERSION
    shutil.copytree(root, tmp_path / "old")
    strip_geometry_version(tmp_path / "old")
    with pytest.raises(DataError, match=r"episode 0: cannot replay: .* geometry version 1, and this code "
                       r"builds version 2.*onevla generate"):  # fmt: skip
        episode_env(DatasetReader(tmp_path / "old"), 0)
