"""Telling a step that diverged from one that ran (both envs).

MuJoCo's `mj_step` resets the data itself when the positions, velocities or accelerations blow up: the reset
clears the warning counters, then counts the new warning. A changed count over a step therefore tells a
divergence from a fresh start; non-finite positions or velocities are checked as well.
"""

import mujoco
import numpy as np

_BAD = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)
_WARNINGS = np.array([int(w) for w in _BAD])


def warning_counts(data: mujoco.MjData) -> np.ndarray:
    """The bad-qpos, bad-qvel and bad-qacc warning counters of `data` now.  (3,) int"""
    return data.warning.number[_WARNINGS]


def diverged(data: mujoco.MjData, counts_before: np.ndarray) -> bool:
    """Whether the steps since `counts_before = warning_counts(data)` diverged."""
    return bool(
        (warning_counts(data) != counts_before).any()
        or not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all())
    )
