"""SimplerEnv's put-on success rule, judged on hand-placed poses."""

import mujoco
import numpy as np
import pytest

from onevla.sim.bridge.env import SUCCESS_XY_MARGIN
from onevla.sim.bridge.expert import BridgeExpert
from onevla.sim.bridge.layouts import Pose2D, footprints_overlap
from onevla.sim.bridge.objects import OBJECTS
from onevla.sim.bridge.tasks import TASKS

TASK_NAMES = tuple(TASKS)
EXCLUSIVE_TASKS = tuple(name for name, task in TASKS.items() if task.exclusive_contact)
SETTLE = 150  # physics steps (0.3 s) for a hand-placed object to come to rest


@pytest.fixture
def env(shared_env, request):
    """The task's env on benchmark configuration 0 (target yaw 0), reset."""
    env = shared_env(TASKS[request.param].env_id("WidowX"), split="benchmark")
    env.reset(seed=0)
    return env


def _settle(u, steps: int = SETTLE) -> None:
    for _ in range(steps):
        mujoco.mj_step(u.model, u.data)


def _resting_on_target(u, lift: float = 0.0) -> np.ndarray:
    """Base-frame position  [m] at which the source lies on the target's top (plus `lift`)."""
    task = u.task
    tgt, _ = u.object_pose(task.target)
    top = tgt[2] + OBJECTS[task.target].half_extents[2]
    return np.array([tgt[0], tgt[1], top + OBJECTS[task.source].rest_height + 0.001 + lift])


def _xy_bound(task) -> float:
    """SimplerEnv's xy radius for a target at yaw 0."""
    return float(np.linalg.norm(OBJECTS[task.target].half_extents[:2])) + SUCCESS_XY_MARGIN


@pytest.mark.parametrize("env", TASK_NAMES, indirect=True)
def test_source_resting_on_target_counts_as_on_target(env):
    u = env.unwrapped
    u.set_object_pose(u.task.source, _resting_on_target(u))
    _settle(u)
    src, _ = u.object_pose(u.task.source)
    tgt, _ = u.object_pose(u.task.target)
    assert np.linalg.norm(src[:2] - tgt[:2]) < 0.01  # it stayed there (the physics agrees it rests)
    assert u.evaluate()["src_on_target"]


@pytest.mark.parametrize("env", TASK_NAMES, indirect=True)
def test_source_beside_target_beyond_xy_rule_is_not_on_target(env):
    u = env.unwrapped
    tgt, _ = u.object_pose(u.task.target)
    toward_centre = -np.sign(tgt[1])
    offset = _xy_bound(u.task) + 0.02
    u.set_object_pose(
        u.task.source, [tgt[0], tgt[1] + toward_centre * offset, OBJECTS[u.task.source].rest_height]
    )
    _settle(u)
    src, _ = u.object_pose(u.task.source)
    assert np.linalg.norm(src[:2] - tgt[:2]) > _xy_bound(u.task)
    assert not u.evaluate()["src_on_target"]


@pytest.mark.parametrize("env", TASK_NAMES, indirect=True)
def test_source_hovering_above_target_beyond_z_tolerance_is_not_on_target(env):
    """5 cm above the resting pose for the 2 cm tolerance; the basket's is 6 cm, so 9 cm there."""
    u = env.unwrapped
    u.set_object_pose(u.task.source, _resting_on_target(u, lift=u.task.z_tolerance + 0.03))
    assert not u.evaluate()["src_on_target"]


@pytest.mark.parametrize("env", TASK_NAMES, indirect=True)
def test_source_just_inside_z_tolerance_counts_as_on_target(env):
    """The other side of the same rule: 1 cm inside each task's tolerance (SimplerEnv is lax here)."""
    u = env.unwrapped
    u.set_object_pose(u.task.source, _resting_on_target(u, lift=u.task.z_tolerance - 0.01))
    assert u.evaluate()["src_on_target"]


def _beside_within_xy_rule(task, target: Pose2D) -> Pose2D | None:
    """A source pose on the table whose centre passes the xy rule but whose footprint clears the target."""
    for yaw in (0.0, np.pi / 2):
        for d in np.arange(0.0, _xy_bound(task) - 0.002, 0.002):
            pose = Pose2D(target.x, target.y - np.sign(target.y) * d, yaw)
            if not footprints_overlap(task.source, pose, task.target, target, margin=0.004):
                return pose
    return None


@pytest.mark.parametrize("env", EXCLUSIVE_TASKS, indirect=True)
def test_source_on_table_overlapping_target_fails_exclusive_contact(env):
    """Carrot beside the plate, centre within the xy radius, z gap fine: it touches the table, so no."""
    u = env.unwrapped
    task = u.task
    tgt, _ = u.object_pose(task.target)
    pose = _beside_within_xy_rule(task, Pose2D(tgt[0], tgt[1], 0.0))
    if pose is None:
        pytest.skip(f"not constructible for {task.name}: the xy radius is smaller than the footprints' gap")
    u.set_object_pose(task.source, [pose.x, pose.y, OBJECTS[task.source].rest_height + 0.001], pose.yaw)
    _settle(u)
    src, _ = u.object_pose(task.source)
    dz = src[2] - tgt[2]
    half_z = OBJECTS[task.target].half_extents[2] + OBJECTS[task.source].half_extents[2]
    assert np.linalg.norm(src[:2] - tgt[:2]) <= _xy_bound(task)  # the xy rule alone would pass
    assert 0 < dz and dz - half_z <= task.z_tolerance  # and so would the z rule
    assert not u.evaluate()["src_on_target"]


@pytest.mark.parametrize("env", EXCLUSIVE_TASKS, indirect=True)
def test_source_on_target_touching_a_distractor_fails_exclusive_contact(env):
    """Resting on the target, then a block pushed 2 mm into its side: anything but target and robot."""
    u = env.unwrapped
    task = u.task
    u.set_object_pose(task.source, _resting_on_target(u))
    _settle(u)
    assert u.evaluate()["src_on_target"]
    src, _ = u.object_pose(task.source)
    block = OBJECTS["blue_block"].half_extents
    bottom = src[2] - OBJECTS[task.source].rest_height
    side = OBJECTS[task.source].half_extents[1] + block[1] - 0.002
    u.set_object_pose("blue_block", [src[0], src[1] + side, bottom + block[2]])
    assert not u.evaluate()["src_on_target"]


@pytest.mark.parametrize("env", TASK_NAMES, indirect=True)
def test_held_source_is_grasped_and_never_a_released_success(env):
    """Through the expert's episode: while the fingers hold the source, released_success stays False."""
    u = env.unwrapped
    obs, _ = env.reset(seed=0)
    expert = BridgeExpert(u)
    expert.reset(0)
    held_phases = set()
    for _ in range(60):
        step = expert.act(obs)
        obs, _, _, _, info = env.step(step.action)
        if info["is_src_obj_grasped"]:
            held_phases.add(step.phase)
            assert not info["released_success"]
    assert {"lift", "carry"} <= held_phases
    assert info["released_success"] and not info["is_src_obj_grasped"]  # let go on the target at the end


@pytest.mark.parametrize("env", ["PutCarrotOnPlate"], indirect=True)
def test_closest_approach_is_the_running_minimum_of_the_tcp_to_source_distance(env):
    u = env.unwrapped
    obs, info = env.reset(seed=0)
    expert = BridgeExpert(u)
    expert.reset(0)
    least = np.inf
    for step in range(21):  # the expert descends to the carrot and grasps it
        least = min(least, float(np.linalg.norm(u.tcp_pos() - u.object_pose(u.task.source)[0])))
        assert info["closest_approach"] == pytest.approx(least)
        if step < 20:
            obs, _, _, _, info = env.step(expert.act(obs).action)
    assert info["closest_approach"] < 0.02


@pytest.mark.parametrize("env", ["PutCarrotOnPlate", "PutSpoonOnTowel"], indirect=True)
@pytest.mark.parametrize("target_yaw", [0.0, np.pi / 4])
def test_xy_rule_is_the_norm_of_the_half_extents_whatever_the_target_yaw(env, target_yaw):
    """The source's centre 2 mm inside the xy radius passes and 2 mm outside fails, at any target yaw
    (SimplerEnv takes the norm of the rotated half vector)."""
    u = env.unwrapped
    task = u.task
    tgt, _ = u.object_pose(task.target)
    u.set_object_pose(task.target, tgt, target_yaw)
    radius = np.linalg.norm(OBJECTS[task.target].half_extents[:2]) + SUCCESS_XY_MARGIN
    direction = np.array([np.cos(0.3), np.sin(0.3)])
    z = tgt[2] + OBJECTS[task.target].half_extents[2] + OBJECTS[task.source].half_extents[2]
    for offset, expected in ((radius - 0.002, True), (radius + 0.002, False)):
        xy = tgt[:2] + offset * direction
        u.set_object_pose(task.source, np.array([xy[0], xy[1], z]), 0.0)
        assert u.evaluate()["src_on_target"] is expected, (offset, radius)


@pytest.mark.parametrize("env", ["PutEggplantInBasket"], indirect=True)
def test_eggplant_on_the_table_beside_the_basket_is_not_in_it(env):
    """Within the xy radius but outside the walls, on the table: the raised floor puts it below the
    basket's reference, so `0 < dz` fails."""
    u = env.unwrapped
    basket, _ = u.object_pose("basket")
    rest = OBJECTS["eggplant"].rest_height
    beside = OBJECTS["basket"].footprint_half[1] + OBJECTS["eggplant"].half_extents[1] + 0.003  # [m]
    assert beside < _xy_bound(u.task)
    u.set_object_pose("eggplant", np.array([basket[0], basket[1] + beside, rest + 0.001]), 0.0)
    _settle(u)
    src, _ = u.object_pose("eggplant")
    assert np.linalg.norm(src[:2] - basket[:2]) < _xy_bound(u.task)  # still within the xy radius
    assert not u.evaluate()["src_on_target"]
