"""Image keypoints (`BridgeEnv.image_keypoints`, `NavEnv.image_keypoints`): the projections land where
the objects, and the path's floor points, are rendered."""

import math

import mujoco
import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.bridge.tasks import TASKS
from onevla.sim.gl import shadowless_renderer

SIZE = 112  # [px] segmentation render


def _body_at(env, segmentation: np.ndarray, x: float, y: float) -> str:
    """The name of the body whose geom covers the pixel at normalised image coordinates (x, y)."""
    col, row = int((x + 1) / 2 * SIZE), int((y + 1) / 2 * SIZE)
    geom = segmentation[row, col, 0]
    return env.model.body(env.model.geom_bodyid[geom]).name if geom >= 0 else ""


@pytest.mark.parametrize("task", tuple(TASKS))
def test_source_and_target_keypoints_fall_on_their_objects(shared_env, task):
    u = shared_env(TASKS[task].env_id("WidowX"), split="train", randomization="full").unwrapped
    renderer = shadowless_renderer(u.model, SIZE)  # loads Triton before its GL context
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


@pytest.fixture(scope="module")
def hallway():
    """An 8 x 5 m hallway, a doorway east into an office, the goal in the office: the path runs due east."""
    from onevla.sim.nav.env import NavEnv
    from onevla.sim.nav.episodes import NavEpisode
    from onevla.sim.nav.house import Door, House, Room
    from onevla.sim.nav.world import build_world

    house = House("train", 0, 0, 0, (12.0, 5.0),
                  (Room(0, "hallway", (0, 0, 8, 5), "grey tile", "white"),
                   Room(1, "office", (8, 0, 12, 5), "dark wood", "grey")),
                  (Door((0, 1), (8.0, 2.5), 1),), ())  # fmt: skip
    episode = NavEpisode("train", 0, 0, 0, (2.0, 2.5, 0.0), (10.0, 2.5), 1, None,
                         np.array([[2.0, 2.5], [10.0, 2.5]]), 8.0)  # fmt: skip
    env = NavEnv(image_size=SIZE)
    env.start_episode(build_world(house), episode)
    yield env
    env.close()


def _marker_centre(env, renderer, point) -> np.ndarray:
    """Where a red sphere centred on the floor at `point` shows in the egocentric image (its radius grows
    with the distance, a pixel or two wide): the centroid of the pixels it changes, normalised to [-1, 1]
    (x rightward, y downward)."""
    renderer.update_scene(env.data, camera=C.NAV_KEYPOINT_CAMERA)
    plain = renderer.render().astype(int)
    scene = renderer.scene
    radius = 0.03 * np.linalg.norm(np.asarray(point) - env.pose()[:2])
    centre = np.array([point[0], point[1], 0.0])
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0, 0]),
                        centre, np.eye(3).ravel(), np.array([1, 0, 0, 1]))  # fmt: skip
    scene.ngeom += 1
    marked = renderer.render().astype(int)
    rows, cols = np.nonzero(np.abs(marked - plain).sum(-1) > 30)
    assert len(rows), "the marker is out of view"
    return np.array([(cols.mean() + 0.5) / SIZE * 2 - 1, (rows.mean() + 0.5) / SIZE * 2 - 1])


@pytest.mark.parametrize("yaw", [0.0, 0.35, -0.5])
def test_navigation_keypoints_show_where_the_path_runs_on_the_floor(hallway, yaw):
    from onevla.sim.nav.metrics import point_along

    hallway.place_base(2.0, 2.5, yaw)
    keypoints = hallway.image_keypoints()
    assert keypoints.shape == (len(C.NAV_KEYPOINT_NAMES),) and keypoints.dtype == np.float32
    points = point_along(np.array([[2.0, 2.5], [10.0, 2.5]]), C.NAV_KEYPOINT_AHEAD)  # the path is straight
    renderer = shadowless_renderer(hallway.model, SIZE)
    try:
        for (x, y), point in zip(keypoints.reshape(-1, 2), points, strict=True):
            if max(abs(x), abs(y)) < 0.95:  # in view: where the floor point is drawn, within 2 px
                np.testing.assert_allclose(_marker_centre(hallway, renderer, point), (x, y), atol=4 / SIZE)
    finally:
        renderer.close()
    xs = keypoints[0::2]
    # Turned left (yaw > 0) the way on is right of the image's centre, turned right left of it.
    assert np.all(np.sign(xs) == np.sign(yaw)) if yaw else np.allclose(xs, 0, atol=1e-3)
    assert np.all(np.diff(keypoints[1::2]) < 0)  # farther along the path is higher in the image


def test_navigation_keypoints_out_of_view_sit_on_the_border(hallway):
    hallway.place_base(2.0, 2.5, math.pi)  # facing west, away from the path
    keypoints = hallway.image_keypoints().reshape(-1, 2)
    np.testing.assert_array_equal(np.abs(keypoints), 1.0)  # behind the camera: a bottom corner
    hallway.place_base(2.0, 2.5, 1.2)  # facing north-east: the path is far right, out of the 90 degree view
    keypoints = hallway.image_keypoints().reshape(-1, 2)
    assert np.all(keypoints[:, 0] == 1.0) and np.all(np.abs(keypoints[:, 1]) <= 1.0)
