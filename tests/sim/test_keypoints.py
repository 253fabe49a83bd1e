"""Image keypoints (`BridgeEnv.image_keypoints`): the projection lands on the objects as rendered."""

import mujoco
import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.bridge.tasks import TASKS

SIZE = 112  # [px] segmentation render


def _body_at(env, segmentation: np.ndarray, x: float, y: float) -> str:
    """The name of the body whose geom covers the pixel at normalised image coordinates (x, y)."""
    col, row = int((x + 1) / 2 * SIZE), int((y + 1) / 2 * SIZE)
    geom = segmentation[row, col, 0]
    return env.model.body(env.model.geom_bodyid[geom]).name if geom >= 0 else ""


@pytest.mark.parametrize("task", tuple(TASKS))
def test_source_and_target_keypoints_fall_on_their_objects(shared_env, task):
    u = shared_env(TASKS[task].env_id("WidowX"), split="train", randomization="full").unwrapped
    renderer = mujoco.Renderer(u.model, SIZE, SIZE)
    renderer.enable_segmentation_rendering()
    robot = {u.model.body(b).name for b in u._robot_bodies}
    hits = 0
    try:
        for seed in range(4):
            u.reset(seed=seed)
            keypoints = u.image_keypoints()
            assert keypoints.shape == (C.KEYPOINT_DIM,) and keypoints.dtype == np.float32
            assert np.all(np.abs(keypoints) < 1)  # the objects and the tool centre are in view
            renderer.update_scene(u.data, camera=C.KEYPOINT_CAMERA)
            segmentation = renderer.render()
            xy = keypoints.reshape(-1, 2)
            for name, (x, y) in ((u.task.source, xy[0]), (u.task.target, xy[1])):
                seen = _body_at(u, segmentation, x, y)
                # The arm may stand in front of an object, and the basket's 5 cm walls in front of the
                # eggplant beside it.
                hidden_by_target = name == u.task.source and seen == u.task.target == "basket"
                assert seen == name or seen in robot or hidden_by_target, (seed, name, seen)
                hits += seen == name
    finally:
        renderer.close()
    assert hits >= 6  # of 8


def test_tcp_keypoint_follows_the_gripper(shared_env, mani_action):
    """The camera looks over the arm's right shoulder, so its image's rightward axis is forward and to the
    right in the base frame: moving the gripper forward (+x) moves its keypoint right; the objects stay."""
    env = shared_env(TASKS["PutCarrotOnPlate"].env_id("WidowX"), split="benchmark")
    env.reset(seed=0)
    before = env.unwrapped.image_keypoints()
    for _ in range(3):
        env.step(mani_action(dx=0.02))
    after = env.unwrapped.image_keypoints()
    assert after[4] > before[4] + 0.05
    np.testing.assert_allclose(after[:4], before[:4], atol=1e-3)
