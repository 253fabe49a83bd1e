"""The contracts every part of the project imports: the unified action, observation keys, state layout.

One definition of each (DESIGN.md sections 3.1 and 3.2). `model/` does not import this module (it learns
the layout from its config); everything else does.
"""

import numpy as np

# --- Unified action (11 dims) ---------------------------------------------------------------------------
# [p_forward, p_turn_left, p_turn_right, p_stop | dx, dy, dz, droll, dpitch, dyaw, gripper]
ACTION_DIM = 11
ACTION_NAMES = (
    "p_forward", "p_turn_left", "p_turn_right", "p_stop",
    "dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper",
)  # fmt: skip
NAV_SLICE = slice(0, 4)  # navigation: one-hot target in training, argmax at execution
MANI_SLICE = slice(4, 11)  # manipulation: base-frame EE target deltas + absolute gripper command
MANI_POS_SLICE = slice(4, 7)  # dx, dy, dz  [m], added to the target position in base axes
MANI_ROT_SLICE = slice(7, 10)  # droll, dpitch, dyaw  [rad], extrinsic x-y-z, left-multiplied onto the target
GRIPPER_INDEX = 10  # absolute command in [-1, 1]: -1 closed, +1 open
NAV_STOP_INDEX = 3

# Bounds of one action (the action space and the policy's clip). Translation per 5 Hz step  [m],
# rotation per step  [rad].
MAX_DELTA_POS = 0.05  # [m]
MAX_DELTA_ROT = 0.5  # [rad]
ACTION_LOW = np.array([0, 0, 0, 0, *(-MAX_DELTA_POS,) * 3, *(-MAX_DELTA_ROT,) * 3, -1], dtype=np.float32)
ACTION_HIGH = np.array([1, 1, 1, 1, *(MAX_DELTA_POS,) * 3, *(MAX_DELTA_ROT,) * 3, 1], dtype=np.float32)

GRIPPER_CLOSED = -1.0
GRIPPER_OPEN = 1.0

# --- Task types --------------------------------------------------------------------------------------------
TASK_NAVI = "navi"
TASK_MANI = "mani"
TASK_TYPES = (TASK_NAVI, TASK_MANI)

# --- Observation keys ---------------------------------------------------------------------------------------
OBS_IMAGES = "images"  # dict camera name -> uint8 (H, W, 3)
OBS_INSTRUCTION = "instruction"  # str
OBS_STATE = "state"  # float32 (STATE_DIM,)
OBS_TASK = "task"  # TASK_NAVI or TASK_MANI
OBS_KEYS = (OBS_IMAGES, OBS_INSTRUCTION, OBS_STATE, OBS_TASK)

# Camera names.
CAM_THIRD_PERSON = "third_person"  # Bridge's over-the-shoulder view
CAM_WRIST = "wrist"

# --- State layout (float32, one length for all envs, zeros where a task has none) ----------------------
# Manipulation, all in the robot base frame. The target pose is in the state because actions accumulate
# onto it (DESIGN.md 3.2).
STATE_EE_TARGET_POS = slice(0, 3)  # [m]
STATE_EE_TARGET_ROT6D = slice(3, 9)  # first two columns of R_base_target, column-major
STATE_GRIPPER_CMD = slice(9, 10)  # [-1, 1]
STATE_EE_POS = slice(10, 13)  # measured tool centre  [m]
STATE_GRIPPER_OPENING = slice(13, 14)  # distance between the fingertip pads  [m]
STATE_DIM = 14

CAMERAS = (CAM_THIRD_PERSON, CAM_WRIST)
# The instruction's gymnasium Text space: printable ASCII with the space (gymnasium's default has none).
INSTRUCTION_CHARSET = "".join(chr(c) for c in range(32, 127))
MAX_INSTRUCTION_LEN = 512

# --- info keys ----------------------------------------------------------------------------------------------
INFO_SUCCESS = "success"  # SimplerEnv's rule at this step
INFO_RELEASED_SUCCESS = "released_success"  # ours, stricter: on target and no longer touched by the robot
INFO_GRASPED_EVER = "grasped_ever"
INFO_MOVED_CORRECT = "moved_correct_obj"
INFO_MOVED_WRONG = "moved_wrong_obj"
INFO_IK_FAILURES = "ik_failures"  # control steps whose IK was flagged so far
INFO_ELAPSED_STEPS = "elapsed_steps"
INFO_CONFIG_INDEX = "config_index"  # benchmark configuration, None on the training split
INFO_INSTRUCTION = "instruction"
INFO_FAILURE_REASON = "failure_reason"  # None, or one of the FAIL_* values
INFO_EPISODE_SEED = "episode_seed"

# Failure reasons of an episode.
FAIL_DIVERGED = "diverged"  # the physics blew up
FAIL_NAN_ACTION = "nan_action"  # the policy returned a non-finite action (the simulator was not stepped)
FAIL_NOT_ON_TARGET = "not_on_target"  # ran to the end without success
FAIL_CRASHED = "crashed"  # the policy or env raised (eval keeps the traceback); the episode counts as failed

# Episode caps (DESIGN.md 3.3): the OneVLA release's 120 steps; SimplerEnv's 60 as an option.
MANI_MAX_STEPS = 120
SIMPLER_MAX_STEPS = 60


def rot6d_from_matrix(R: np.ndarray) -> np.ndarray:
    """6D rotation (Zhou et al. 2019): the first two columns of R, concatenated.  (3, 3) -> (6,)"""
    return np.concatenate([R[:, 0], R[:, 1]])


def matrix_from_rot6d(r6: np.ndarray) -> np.ndarray:
    """Inverse of `rot6d_from_matrix` by Gram-Schmidt, so a slightly off 6D vector still gives a rotation."""
    a, b = np.asarray(r6[:3], float), np.asarray(r6[3:6], float)
    x = a / np.linalg.norm(a)
    b = b - x * (x @ b)
    y = b / np.linalg.norm(b)
    return np.stack([x, y, np.cross(x, y)], axis=1)
