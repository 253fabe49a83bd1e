"""The unified action at the env boundary: bad actions are rejected untouched (before they reach
`data.ctrl`), and good ones
follow the base-frame, target-accumulating convention of `sim/bridge/controller.py`."""

import numpy as np
import pytest

from onevla.errors import ActionError
from onevla.sim import contracts as C
from onevla.sim.rotations import euler_xyz_matrix, rotation_angle

ENV_ID = "OneVLA/WidowX-PutCarrotOnPlate-v0"
READY = {"split": "train", "randomization": "none"}  # the arm starts at the ready pose, gripper open


@pytest.fixture
def env(shared_env):
    env = shared_env(ENV_ID, **READY)
    env.reset(seed=0)
    return env


def _sim_snapshot(env) -> dict:
    u = env.unwrapped
    return {
        "ctrl": u.data.ctrl.copy(),
        "qpos": u.data.qpos.copy(),
        "qvel": u.data.qvel.copy(),
        "time": u.data.time,
        "q_cmd": u.controller.q_cmd.copy(),
        "pos_target": u.controller.pos_target.copy(),
        "R_target": u.controller.R_target.copy(),
    }


def _assert_untouched(env, before: dict) -> None:
    after = _sim_snapshot(env)
    for key, value in before.items():
        np.testing.assert_array_equal(after[key], value, err_msg=key)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("dim", range(C.ACTION_DIM), ids=C.ACTION_NAMES)
def test_non_finite_action_is_rejected_before_reaching_the_simulator(env, mani_action, dim, bad):
    """MuJoCo would silently zero every control on a NaN ctrl; the env must refuse it first."""
    env.step(mani_action(dx=0.01))  # some history, so "unchanged" is not just the reset state
    before = _sim_snapshot(env)
    action = mani_action()
    action[dim] = bad
    with pytest.raises(ActionError, match=C.ACTION_NAMES[dim]) as exc:
        env.step(action)
    assert isinstance(exc.value, ValueError)
    _assert_untouched(env, before)


@pytest.mark.parametrize("shape", [(10,), (1, 11), (), (12,)], ids=str)
def test_wrong_shape_action_is_rejected_naming_expected_and_given_shape(env, shape):
    before = _sim_snapshot(env)
    with pytest.raises(ActionError) as exc:
        env.step(np.zeros(shape, dtype=np.float32))
    assert isinstance(exc.value, ValueError)
    assert "(11,)" in str(exc.value) and str(shape) in str(exc.value)
    _assert_untouched(env, before)


@pytest.mark.parametrize("sign", [1, -1], ids=["plus", "minus"])
@pytest.mark.parametrize("axis", range(3), ids=["x", "y", "z"])
def test_translation_delta_moves_tool_centre_along_that_base_axis(env, mani_action, axis, sign):
    """3 steps of 2 cm along one base axis: the measured tool centre follows it, the others stay put."""
    u = env.unwrapped
    tcp_before = u.tcp_pos().copy()
    action = mani_action(**{("dx", "dy", "dz")[axis]: sign * 0.02})
    for _ in range(3):
        *_, info = env.step(action)
        assert info["ik_ok"]
    moved = u.tcp_pos() - tcp_before
    assert sign * moved[axis] > 0.045  # of 0.06 commanded (the servos lag a ramp by a few mm)
    assert np.all(np.abs(np.delete(moved, axis)) < 0.003)


def test_yaw_delta_rotates_target_and_tool_about_base_z(env, mani_action):
    """R_tgt = Rz(dyaw) @ R_tgt (extrinsic, base frame); the measured tool orientation follows."""
    u = env.unwrapped
    tcp_site = u.model.site(u.arm.tcp_site).id
    base_R = u.data.xmat[u.model.body(u.arm.base_body).id].reshape(3, 3)
    R_target_before = u.controller.R_target.copy()
    R_tool_before = base_R.T @ u.data.site_xmat[tcp_site].reshape(3, 3)
    *_, info = env.step(mani_action(dyaw=0.2))
    assert info["ik_ok"]
    Rz = euler_xyz_matrix((0.0, 0.0, 0.2))
    np.testing.assert_allclose(u.controller.R_target, Rz @ R_target_before, atol=1e-9)
    R_tool_after = base_R.T @ u.data.site_xmat[tcp_site].reshape(3, 3)
    assert rotation_angle(R_tool_after.T @ (Rz @ R_tool_before)) < 0.05  # rad, of 0.2 commanded
    assert rotation_angle(R_tool_after.T @ R_tool_before) > 0.15


def test_gripper_minus_one_closes_and_plus_one_opens(env, mani_action):
    u = env.unwrapped
    grip_ctrl = u.model.actuator(u.arm.gripper_actuator).id
    opening = C.STATE_GRIPPER_OPENING.start
    obs, _ = env.reset(seed=0)
    open_start = obs["state"][opening]
    obs, *_ = env.step(mani_action(gripper=C.GRIPPER_CLOSED))
    closed = obs["state"][opening]
    assert u.data.ctrl[grip_ctrl] == pytest.approx(u.arm.finger_closed)
    obs, *_ = env.step(mani_action(gripper=C.GRIPPER_OPEN))
    reopened = obs["state"][opening]
    assert u.data.ctrl[grip_ctrl] == pytest.approx(u.arm.finger_open)
    assert closed < open_start - 0.03  # [m] the pads travel 44 mm between open and closed
    assert reopened > closed + 0.03


# One env of each suite: the dtype check is the unified action's, shared by every env.
DTYPE_ENVS = {ENV_ID: READY, "OneVLA/Nav-R2R-v0": {"cameras": (C.CAM_EGO,)}}
NON_REAL = {
    "str": np.full(C.ACTION_DIM, "0.01"),  # numpy would parse it into 0.01
    "bytes": np.full(C.ACTION_DIM, b"1"),
    "complex": np.full(C.ACTION_DIM, 0.01 + 0.5j),  # numpy would drop the imaginary part
    "object": np.array([0.01] * C.ACTION_DIM, dtype=object),
    "bool": np.ones(C.ACTION_DIM, dtype=bool),  # refused too: a mask, not numbers
}


@pytest.mark.filterwarnings("error")  # a ComplexWarning means the action was truncated, not refused
@pytest.mark.parametrize("kind", tuple(NON_REAL))
@pytest.mark.parametrize("env_id", tuple(DTYPE_ENVS))
def test_non_real_dtype_action_is_rejected_naming_the_dtype(shared_env, env_id, kind):
    env = shared_env(env_id, **DTYPE_ENVS[env_id])
    env.reset(seed=0)
    before = env.unwrapped.physics_state()
    action = NON_REAL[kind]
    with pytest.raises(ActionError, match="real numbers") as exc:
        env.step(action)
    assert str(action.dtype) in str(exc.value)
    np.testing.assert_array_equal(env.unwrapped.physics_state(), before)


def test_ragged_action_is_an_action_error():
    with pytest.raises(ActionError, match="array of 11 numbers"):
        C.validate_action([[0.0] * 10, [0.0]])


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, np.int8, np.int64, np.uint8])
def test_integer_and_floating_actions_are_accepted_as_float64(dtype):
    action = np.zeros(C.ACTION_DIM, dtype=dtype)
    action[C.GRIPPER_INDEX] = 1
    out = C.validate_action(action)
    assert out.dtype == np.float64 and out[C.GRIPPER_INDEX] == 1.0
