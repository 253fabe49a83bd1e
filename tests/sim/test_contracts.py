"""The unified action and state layouts of contracts.py."""

import numpy as np

from onevla.sim import contracts as C
from onevla.sim.rotations import euler_xyz_matrix


def _indices(s: slice) -> list[int]:
    return list(range(C.ACTION_DIM if s.stop is None else s.stop)[s])


def test_action_layout_is_nav_0_to_3_then_mani_4_to_10():
    assert C.ACTION_DIM == 11 == len(C.ACTION_NAMES) == len(C.ACTION_LOW) == len(C.ACTION_HIGH)
    assert _indices(C.NAV_SLICE) == [0, 1, 2, 3]
    assert _indices(C.MANI_SLICE) == [4, 5, 6, 7, 8, 9, 10]
    assert _indices(C.MANI_POS_SLICE) + _indices(C.MANI_ROT_SLICE) + [C.GRIPPER_INDEX] == _indices(
        C.MANI_SLICE
    )
    assert C.NAV_STOP_INDEX in _indices(C.NAV_SLICE)
    names = C.ACTION_NAMES
    assert names[C.NAV_STOP_INDEX] == "p_stop"
    assert names[C.MANI_POS_SLICE] == ("dx", "dy", "dz")
    assert names[C.MANI_ROT_SLICE] == ("droll", "dpitch", "dyaw")
    assert names[C.GRIPPER_INDEX] == "gripper"
    assert (
        C.ACTION_LOW[C.GRIPPER_INDEX] == C.GRIPPER_CLOSED and C.ACTION_HIGH[C.GRIPPER_INDEX] == C.GRIPPER_OPEN
    )
    assert np.all(C.ACTION_LOW < C.ACTION_HIGH)


def test_state_layout_covers_every_index_once():
    slices = (
        C.STATE_EE_TARGET_POS,
        C.STATE_EE_TARGET_ROT6D,
        C.STATE_GRIPPER_CMD,
        C.STATE_EE_POS,
        C.STATE_GRIPPER_OPENING,
    )
    covered = sorted(i for s in slices for i in range(C.STATE_DIM)[s])
    assert covered == list(range(C.STATE_DIM))
    assert [s.stop - s.start for s in slices] == [3, 6, 1, 3, 1]


def test_rot6d_round_trip_recovers_the_rotation():
    rng = np.random.default_rng(0)
    for rpy in rng.uniform(-np.pi, np.pi, (20, 3)):
        R = euler_xyz_matrix(rpy)
        r6 = C.rot6d_from_matrix(R)
        assert r6.shape == (6,)
        np.testing.assert_allclose(C.matrix_from_rot6d(r6), R, atol=1e-12)
    # A slightly perturbed 6D vector still maps to a proper rotation.
    R = C.matrix_from_rot6d(C.rot6d_from_matrix(euler_xyz_matrix((0.3, -0.2, 1.0))) + 0.01)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
