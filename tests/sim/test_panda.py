"""The Franka Panda model against its published numbers: joint limits, the DH chain's forward kinematics,
finger travel, integrator, keyframes, static tool-centre error, mass, and the tool frame's convention."""

import mujoco
import numpy as np
import pytest

from onevla.sim.bridge.expert import R_DOWN
from onevla.sim.robots import panda
from onevla.sim.robots.arms import add_keyframes, robot_only_spec

# The published joint ranges, written out independently of panda.py  [rad] / [m].
PANDA_RANGES = {
    "joint1": (-2.8973, 2.8973),
    "joint2": (-1.7628, 1.7628),
    "joint3": (-2.8973, 2.8973),
    "joint4": (-3.0718, -0.0698),
    "joint5": (-2.8973, 2.8973),
    "joint6": (-0.0175, 3.7525),
    "joint7": (-2.8973, 2.8973),
    "finger_joint_left": (0.0, 0.04),
    "finger_joint_right": (-0.04, 0.0),
}
PANDA_HOME = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
# Craig DH (a_{i-1}, d_i, alpha_{i-1}), then the flange (d 0.107) and the tool centre 0.1034 m beyond it.
PANDA_DH = ((0, 0.333, 0), (0, 0, -np.pi / 2), (0, 0.316, np.pi / 2), (0.0825, 0, np.pi / 2),
            (-0.0825, 0.384, -np.pi / 2), (0, 0, np.pi / 2), (0.088, 0, np.pi / 2))  # fmt: skip


def _craig(a, d, alpha, theta) -> np.ndarray:
    """Craig's link transform Rot_x(alpha) Trans_x(a) Rot_z(theta) Trans_z(d)."""
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -sa * d], [st * sa, ct * sa, ca, ca * d],
                     [0, 0, 0, 1]])  # fmt: skip


def _dh_tool_centre(q) -> np.ndarray:
    T = np.eye(4)
    for (a, d, alpha), theta in zip(PANDA_DH, q, strict=True):
        T = T @ _craig(a, d, alpha, theta)
    T = T @ _craig(0, 0.107 + 0.1034, 0, 0)  # the hand's turn about z does not move a point on the z axis
    return T[:3, 3]


@pytest.fixture(scope="module")
def robot():
    spec, info = robot_only_spec("franka")
    return add_keyframes(spec, info), info


@pytest.mark.parametrize("joint", tuple(PANDA_RANGES))
def test_compiled_joint_range_matches_the_published_one_in_radians(robot, joint):
    model, _ = robot
    j = model.joint(joint)
    assert model.jnt_limited[j.id]
    np.testing.assert_allclose(model.jnt_range[j.id], PANDA_RANGES[joint], atol=1e-9)


def test_forward_kinematics_match_the_dh_table(robot):
    """The tool centre at random configurations within the limits, against the DH product."""
    model, info = robot
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    lo, hi = np.array([PANDA_RANGES[f"joint{i}"] for i in range(1, 8)]).T
    for _ in range(20):
        q = rng.uniform(lo, hi)
        data.qpos[[model.joint(j).qposadr[0] for j in info.arm_joints]] = q
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(
            data.site_xpos[model.site(info.tcp_site).id], _dh_tool_centre(q), atol=1e-9
        )


def test_the_home_tool_centre_is_the_panda_s_and_points_down_as_the_expert_expects(robot):
    """At home the tool centre is at about (0.307, 0, 0.487) m, its x axis down and its y across the base's
    y axis: the top-down grasp orientation the expert plans with (R_DOWN)."""
    model, info = robot
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    tcp = model.site(info.tcp_site).id
    np.testing.assert_allclose(data.site_xpos[tcp], [0.307, 0.0, 0.487], atol=2e-3)
    np.testing.assert_allclose(data.site_xmat[tcp].reshape(3, 3), R_DOWN, atol=2e-3)


def test_keyframes_are_home_and_the_ready_pose_over_the_workspace(robot):
    model, info = robot
    data = mujoco.MjData(model)
    home = model.key("home").id
    qpos = [model.key_qpos[home, model.joint(j).qposadr[0]] for j in (*info.arm_joints, *info.finger_joints)]
    np.testing.assert_allclose(qpos, (*PANDA_HOME, 0.0, 0.0), atol=1e-9)
    mujoco.mj_resetDataKeyframe(model, data, model.key("ready").id)
    mujoco.mj_forward(model, data)
    tcp = model.site(info.tcp_site).id
    np.testing.assert_allclose(data.site_xpos[tcp], [0.5, 0.0, 0.12], atol=1e-3)  # the mount's workspace
    np.testing.assert_allclose(data.site_xmat[tcp].reshape(3, 3), R_DOWN, atol=1e-3)


@pytest.mark.parametrize("key", ["home", "ready"])
def test_tool_centre_error_is_under_3mm_holding_a_keyframe_under_gravity(robot, key):
    model, info = robot
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(key).id)
    mujoco.mj_forward(model, data)
    tcp = model.site(info.tcp_site).id
    kinematic = data.site_xpos[tcp].copy()
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert np.linalg.norm(model.opt.gravity) > 9.0
    assert np.linalg.norm(data.site_xpos[tcp] - kinematic) < 0.003
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_fingers_open_0_to_80_mm(robot):
    """The gripper command's range drives the pads' gap over the hand's travel: closed 0, open 80 mm."""
    model, info = robot
    data = mujoco.MjData(model)
    gaps = []
    for command in (-1.0, 1.0):
        mujoco.mj_resetDataKeyframe(model, data, model.key("ready").id)
        data.ctrl[model.actuator(info.gripper_actuator).id] = info.finger_target(command)
        for _ in range(500):
            mujoco.mj_step(model, data)
        left, right = (model.geom(f"{side}_pad").id for side in ("left", "right"))
        y = data.geom_xpos[left] - data.geom_xpos[right]
        gaps.append(info.opening(data.qpos[model.joint(info.finger_joints[0]).qposadr[0]]))
        assert np.linalg.norm(y) == pytest.approx(gaps[-1] + 2 * 0.006, abs=1e-3)  # pad centres 6 mm out
    assert gaps[0] == pytest.approx(0.0, abs=1e-3) and gaps[1] == pytest.approx(0.08, abs=1e-3)


def test_arm_mass_and_limits_are_the_panda_s(robot):
    model, info = robot
    assert 15.0 <= model.body_subtreemass[model.body("link1").id] <= 19.0  # about 17 kg with the hand
    assert info.velocity_limits == (2.175,) * 4 + (2.61,) * 3
    forces = [model.actuator_forcerange[model.actuator(a).id, 1] for a in info.arm_actuators]
    assert forces == [87.0] * 4 + [12.0] * 3


def test_links_collide_with_the_world_but_not_with_each_other(robot):
    """Neighbouring shells overlap at the joints; no self-contact, and the look is drawn, not collided."""
    model, _ = robot
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    assert data.ncon == 0
    visual = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    assert len(visual) == 9  # base, seven links, hand
    assert all(model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in visual)
    assert panda.COLLISION_GROUP >= 3  # the collision shells are not drawn
