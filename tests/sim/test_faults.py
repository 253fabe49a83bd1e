"""Faults inside a step: diverging physics and failing IK."""

import mink
import numpy as np
import pytest

import onevla.sim.bridge.controller
from onevla.errors import EpisodeEndedError
from onevla.sim.registry import SUITES

BRIDGE_ENV_IDS = SUITES["bridge"].env_ids
ENV_ID = "OneVLA/WidowX-PutCarrotOnPlate-v0"
READY = {"split": "train", "randomization": "none"}


def _free_joint(u, body: str) -> tuple[int, int]:
    """qpos and qvel addresses of a free body's joint."""
    jnt = u.model.body_jntadr[u.model.body(body).id]
    return u.model.jnt_qposadr[jnt], u.model.jnt_dofadr[jnt]


def _nan_object_qpos(u):
    u.data.qpos[_free_joint(u, u.task.source)[0]] = np.nan


def _nan_object_qvel(u):
    u.data.qvel[_free_joint(u, u.task.source)[1]] = np.nan


def _huge_arm_qvel(u):
    dofs = [u.model.jnt_dofadr[u.model.joint(j).id] for j in u.arm.arm_joints]
    u.data.qvel[dofs] = 1e6  # [rad/s] finite, but the accelerations overflow (MuJoCo's bad-qacc warning)


# MuJoCo answers each of these by resetting the data inside mj_step (bad qpos, qvel, qacc warnings): the
# state after the step is finite and looks like a fresh start unless the env notices.
BLOW_UPS = {
    "nan_object_qpos": _nan_object_qpos,
    "nan_object_qvel": _nan_object_qvel,
    "huge_qvel": _huge_arm_qvel,
}


@pytest.mark.parametrize("blow_up", tuple(BLOW_UPS))
@pytest.mark.parametrize("env_id", BRIDGE_ENV_IDS)
def test_diverged_physics_ends_the_episode_as_failed_not_as_a_reset(shared_env, mani_action, env_id, blow_up):
    env = shared_env(env_id, **READY)
    u = env.unwrapped
    env.reset(seed=0)
    for _ in range(2):
        *_, terminated, _, info = env.step(mani_action())
        assert not terminated and info["failure_reason"] is None
    BLOW_UPS[blow_up](u)
    _, reward, terminated, truncated, info = env.step(mani_action())
    assert terminated and not truncated
    assert info["failure_reason"] == "diverged"
    assert not info["success"] and not info["released_success"] and reward == 0.0
    assert info["elapsed_steps"] == 3 and info["episode_seed"] == 0
    # The episode stays over: a further step is refused and moves nothing, so it cannot look like a restart.
    state = u.physics_state()
    with pytest.raises(EpisodeEndedError, match=r"terminated at step 3.*reset\(\)"):
        env.step(mani_action())
    np.testing.assert_array_equal(u.physics_state(), state)
    assert u._track.steps == 3 and u._track.diverged


def test_unreachable_target_holds_command_and_never_makes_nan(shared_env, mani_action):
    """40 steps of +5 cm along x run far past the arm's reach with the gripper pointing down: steps that
    cannot bring the tool closer are flagged "ik_unreachable" and hold the command; steps that get only part
    of the way are flagged "ik_partial" and move."""
    env = shared_env(ENV_ID, **READY)
    u = env.unwrapped
    env.reset(seed=0)
    arm_ctrl = [u.model.actuator(a).id for a in u.arm.arm_actuators]
    flags = []
    for _ in range(40):
        q_before = u.controller.q_cmd.copy()
        *_, info = env.step(mani_action(dx=0.05))
        assert np.all(np.isfinite(u.controller.q_cmd))
        assert np.all(np.isfinite(u.data.ctrl)) and np.all(np.isfinite(u.data.qpos))
        flags.append(info["ik_flag"])
        assert info["ik_ok"] == (info["ik_flag"] is None)
        if info["ik_flag"] == "ik_unreachable":
            np.testing.assert_array_equal(u.controller.q_cmd, q_before)
            np.testing.assert_array_equal(u.data.ctrl[arm_ctrl], q_before)
        else:
            assert info["ik_flag"] in (None, "ik_partial")
    assert "ik_unreachable" in flags
    assert info["ik_failures"] == sum(f is not None for f in flags)


def test_rotation_target_cannot_run_away_from_the_measured_orientation(shared_env, mani_action):
    """Rolling far past the wrist's reach keeps the target within CLAMP_ANGLE of the measured tool."""
    from onevla.sim.bridge.controller import CLAMP_ANGLE
    from onevla.sim.rotations import rotation_angle

    env = shared_env(ENV_ID, **READY)
    u = env.unwrapped
    env.reset(seed=0)
    for _ in range(20):
        env.step(mani_action(droll=0.5))
        _, R_measured = u.tcp_pose()
        assert rotation_angle(R_measured.T @ u.controller.R_target) <= CLAMP_ANGLE + 0.5 + 1e-6
    flags = [env.step(mani_action(droll=-0.3))[-1]["ik_flag"] for _ in range(3)]
    assert flags[-1] is None  # rolling back is reachable within a step or two: the arm never froze


def _raise_no_solution(*args, **kwargs):
    raise mink.NoSolutionFound("daqp")


def _raise_assertion(*args, **kwargs):
    raise AssertionError("solver internal assertion")


def _return_nan(configuration, *args, **kwargs):
    return np.full(configuration.model.nv, np.nan)


@pytest.mark.parametrize(
    "fake_solve_ik", [_raise_no_solution, _raise_assertion, _return_nan], ids=["no_solution", "assert", "nan"]
)
def test_infeasible_ik_holds_command_without_raising(shared_env, mani_action, monkeypatch, fake_solve_ik):
    env = shared_env(ENV_ID, **READY)
    u = env.unwrapped
    env.reset(seed=0)
    env.step(mani_action(dx=0.01))
    q_before = u.controller.q_cmd.copy()
    arm_ctrl = [u.model.actuator(a).id for a in u.arm.arm_actuators]
    monkeypatch.setattr(onevla.sim.bridge.controller.mink, "solve_ik", fake_solve_ik)
    _, _, terminated, _, info = env.step(mani_action(dx=0.01))  # must not raise
    assert not info["ik_ok"] and info["ik_flag"] == "ik_infeasible"
    assert not terminated
    np.testing.assert_array_equal(u.controller.q_cmd, q_before)
    np.testing.assert_array_equal(u.data.ctrl[arm_ctrl], q_before)
    assert np.all(np.isfinite(u.data.qpos))
    monkeypatch.undo()
    *_, info = env.step(mani_action(dx=0.01))
    assert info["ik_ok"]  # the controller recovers once the solver does
