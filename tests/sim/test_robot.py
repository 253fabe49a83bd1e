"""The WidowX model against the published wx250s numbers: joint limits, integrator, home keyframe, gravity
sag, mass."""

import mujoco
import numpy as np
import pytest

from onevla.sim.robots.arms import add_keyframes, robot_only_spec
from onevla.sim.robots.widowx import HOME_ARM_Q

# The published WidowX 250 6-DoF joint ranges, written out independently of widowx.py  [rad] / [m].
WX250S_RANGES = {
    "waist": (-3.14158, 3.14158),
    "shoulder": (-1.88496, 1.98968),
    "elbow": (-2.14675, 1.6057),
    "forearm_roll": (-3.14158, 3.14158),
    "wrist_angle": (-1.74533, 2.14675),
    "wrist_rotate": (-3.14158, 3.14158),
    "left_finger": (0.015, 0.037),
    "right_finger": (-0.037, -0.015),
}
# The arm's home configuration: waist, shoulder, elbow, forearm_roll, wrist_angle, wrist_rotate, fingers.
WX250S_HOME = (0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.015, -0.015)


@pytest.fixture(scope="module")
def robot():
    spec, info = robot_only_spec("widowx")
    return add_keyframes(spec, info), info


@pytest.mark.parametrize("joint", tuple(WX250S_RANGES))
def test_compiled_joint_range_matches_robots_md_in_radians(robot, joint):
    """MjSpec defaults to degrees; a range given in radians without radians set would compile tiny."""
    model, _ = robot
    j = model.joint(joint)
    assert model.jnt_limited[j.id]
    np.testing.assert_allclose(model.jnt_range[j.id], WX250S_RANGES[joint], atol=1e-9)


def test_robot_and_every_scene_use_implicitfast_at_500_hz(robot, shared_env):
    """The stiff servos diverge under Euler: the robot model and every env's scene."""
    from onevla.sim.registry import SUITES

    model, _ = robot
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for env_id in SUITES["bridge"].env_ids:
        scene = shared_env(env_id).unwrapped.model
        assert scene.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST, env_id
        assert scene.opt.timestep == pytest.approx(0.002), env_id


def test_home_keyframe_is_robots_md_home(robot):
    model, info = robot
    key = model.key("home").id
    qpos = [model.key_qpos[key, model.joint(j).qposadr[0]] for j in (*info.arm_joints, *info.finger_joints)]
    np.testing.assert_allclose(qpos, WX250S_HOME, atol=1e-9)
    np.testing.assert_allclose(HOME_ARM_Q, WX250S_HOME[:6], atol=1e-12)
    ctrl = [model.key_ctrl[key, model.actuator(a).id] for a in info.arm_actuators]
    np.testing.assert_allclose(ctrl, WX250S_HOME[:6], atol=1e-9)


def test_tool_centre_sags_less_than_3mm_at_home_under_gravity(robot):
    """Gains and integrator: 1.5 s holding the home command, compared with the kinematic tool centre."""
    model, info = robot
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    tcp = model.site(info.tcp_site).id
    tcp_kinematic = data.site_xpos[tcp].copy()
    for _ in range(int(1.5 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert np.linalg.norm(model.opt.gravity) > 9.0  # gravity is on
    assert np.linalg.norm(data.site_xpos[tcp] - tcp_kinematic) < 0.003


def test_arm_mass_is_that_of_a_widowx_250(robot):
    """About 2.2 kg for the moving links (the base is bolted down)."""
    model, _ = robot
    assert 1.5 <= model.body_subtreemass[model.body("shoulder_link").id] <= 3.0
