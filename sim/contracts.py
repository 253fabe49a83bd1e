"""The contracts every part of the project imports: the unified action, observation keys, state layout.

One definition of each, imported, never copied. `model/` does not import this module (it learns
the layout from its config); everything else does.
"""

import numpy as np

from onevla.errors import ActionError, EpisodeEndedError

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
# Navigation commands, by their index in the unified action (argmax over NAV_SLICE executes one).
NAV_FORWARD_INDEX = 0
NAV_TURN_LEFT_INDEX = 1
NAV_TURN_RIGHT_INDEX = 2
NAV_COMMANDS = ("forward", "turn_left", "turn_right", "stop")  # names of dims 0-3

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
CAM_EGO = "ego"  # navigation: the base's egocentric camera, about 1.25 m high, 90 degree field of view

# --- State layout (float32, one length for all envs, zeros where a task has none) ----------------------
# Manipulation, all in the robot base frame. The target pose is in the state because actions accumulate
# onto it.
STATE_EE_TARGET_POS = slice(0, 3)  # [m]
STATE_EE_TARGET_ROT6D = slice(3, 9)  # first two columns of R_base_target, column-major
STATE_GRIPPER_CMD = slice(9, 10)  # [-1, 1]
STATE_EE_POS = slice(10, 13)  # measured tool centre  [m]
STATE_GRIPPER_OPENING = slice(13, 14)  # distance between the fingertip pads  [m]
STATE_DIM = 14
# Navigation: all zeros. VLN-CE's agents see only images and the instruction (no GPS or compass), so the
# nav envs give no pose; the slot keeps one state length for all envs.

CAMERAS = (CAM_THIRD_PERSON, CAM_WRIST)  # manipulation cameras
NAV_CAMERAS = (CAM_EGO,)

# --- Keypoints: where things are in the image, from sim truth (training only) -----------------------------
# (x, y)s in one camera's image per task, normalised so the image spans [-1, 1] on each axis (x rightward,
# y downward; the CNN tower's position code uses the same axes). Recorded per frame; no policy observes them.
# Manipulation: the source object's centre, the target object's and the tool centre in the third-person
# image. Navigation: the floor points of the shortest path NAV_KEYPOINT_AHEAD metres ahead of the base (the
# goal where the path is shorter) in the egocentric image, clamped to the image's border when out of view
# (where the path goes: VLN's progress monitor as a picture). Both tasks have KEYPOINT_DIM of them.
KEYPOINT_CAMERA = CAM_THIRD_PERSON
KEYPOINT_NAMES = ("source_x", "source_y", "target_x", "target_y", "tcp_x", "tcp_y")
KEYPOINT_DIM = len(KEYPOINT_NAMES)
NAV_KEYPOINT_CAMERA = CAM_EGO
NAV_KEYPOINT_AHEAD = (1.5, 3.0, 5.0)  # [m] along the path; the floor nearer than 1.25 m is below the view
NAV_KEYPOINT_NAMES = tuple(f"path_{d:g}m_{axis}" for d in NAV_KEYPOINT_AHEAD for axis in "xy")
TASK_KEYPOINT_CAMERA = {TASK_MANI: KEYPOINT_CAMERA, TASK_NAVI: NAV_KEYPOINT_CAMERA}
TASK_KEYPOINT_NAMES = {TASK_MANI: KEYPOINT_NAMES, TASK_NAVI: NAV_KEYPOINT_NAMES}
# The instruction's gymnasium Text space: printable ASCII with the space (gymnasium's default has none).
INSTRUCTION_CHARSET = "".join(chr(c) for c in range(32, 127))
MAX_INSTRUCTION_LEN = 1024  # characters; RxR-style navigation instructions run to about 900

# --- info keys ----------------------------------------------------------------------------------------------
INFO_SUCCESS = "success"  # SimplerEnv's rule at this step
INFO_RELEASED_SUCCESS = "released_success"  # ours, stricter: on target and no longer touched by the robot
INFO_GRASPED_EVER = "grasped_ever"
INFO_CLOSEST_APPROACH = "closest_approach"  # [m] closest the TCP came to the source object's centre so far
INFO_MOVED_CORRECT = "moved_correct_obj"
INFO_MOVED_WRONG = "moved_wrong_obj"
INFO_IK_FAILURES = "ik_failures"  # control steps whose IK was flagged so far
INFO_ELAPSED_STEPS = "elapsed_steps"
INFO_CONFIG_INDEX = "config_index"  # benchmark configuration, None on the training split
INFO_INSTRUCTION = "instruction"
INFO_FAILURE_REASON = "failure_reason"  # None, or one of the FAIL_* values
INFO_EPISODE_SEED = "episode_seed"
INFO_PROTOCOL = "protocol"  # manipulation: the evaluation protocol the env judges by (MANI_PROTOCOLS)
INFO_MAX_STEPS = "max_steps"  # manipulation: the episode cap in control steps the env truncates at

# Failure reasons of an episode.
FAIL_DIVERGED = "diverged"  # the physics blew up
FAIL_NAN_ACTION = "nan_action"  # the policy returned a non-finite action (the simulator was not stepped)
FAIL_NOT_ON_TARGET = "not_on_target"  # ran to the end without success
FAIL_CRASHED = "crashed"  # the policy or env raised: eval keeps the row and its traceback, never counts it
FAIL_NOT_AT_GOAL = "not_at_goal"  # navigation: the episode ended outside the success radius

# --- Navigation info keys (VLN-CE's metrics, sim/nav/metrics.py; distances geodesic unless noted) -------
INFO_DISTANCE_TO_GOAL = "distance_to_goal"  # [m] geodesic, now; NE at the last step
INFO_ORACLE_SUCCESS = "oracle_success"  # came within the success radius at some step (OSR)
INFO_PATH_LENGTH = "path_length"  # [m] TL: length travelled so far (Euclidean, base centre)
INFO_SPL = "spl"  # success weighted by path length (0 until the episode ends successfully)
INFO_NDTW = "ndtw"  # normalised dynamic time warping against the reference path, so far
INFO_SDTW = "sdtw"  # success weighted nDTW
INFO_REFERENCE_LENGTH = "reference_length"  # [m] geodesic shortest-path length start -> goal
INFO_STOPPED = "stopped"  # the agent called STOP (or an early-stop rule forced it)
INFO_COLLISIONS = "collisions"  # commands that ended stalled against an obstacle so far
INFO_COMMAND = "command"  # name of the command the last step executed (NAV_COMMANDS)
INFO_FORCED_STOP = "forced_stop"  # an early-stop rule, not the agent, ended the episode with STOP
INFO_ROOM = "room"  # type of the room the base is in (None in a doorway's wall line)
NAV_METRIC_KEYS = (INFO_DISTANCE_TO_GOAL, INFO_ORACLE_SUCCESS, INFO_PATH_LENGTH, INFO_SPL, INFO_NDTW,
                   INFO_SDTW, INFO_REFERENCE_LENGTH)  # fmt: skip
SUCCESS_WEIGHTED_KEYS = (INFO_SPL, INFO_SDTW)  # 0 in a failed episode's result (a crash or a NaN action too)

# --- Evaluation protocols (docs/protocols.md) ------------------------------------------------------------
# Manipulation: what an episode's cap, grasp test and success reference point are. "onevla": the OneVLA
# release's 120-step cap for every task, a grasp is both fingers touching the source, the success rule on
# body origins. "simpler": SimplerEnv's cap of each task (a field of the task, sim/bridge/tasks/), its WidowX
# impulse grasp test, the success rule on centres of mass. Navigation has one protocol, VLN-CE's.
PROTOCOL_ONEVLA = "onevla"
PROTOCOL_SIMPLER = "simpler"
PROTOCOL_VLN_CE = "vln-ce"
MANI_PROTOCOLS = (PROTOCOL_ONEVLA, PROTOCOL_SIMPLER)  # the first is the default
PROTOCOL_RULES = {  # protocol -> its grasp test and reference point in words (the report's table titles)
    PROTOCOL_ONEVLA: "grasp = both fingers touching, body-origin reference",
    PROTOCOL_SIMPLER: "SimplerEnv grasp test, centre-of-mass reference",
    PROTOCOL_VLN_CE: "VLN-CE's success rule",
}

# --- Scene geometry versions ------------------------------------------------------------------------------
# Every episode's scene description (the env's `layout_dict()`, a dataset's onevla/scene) records the version
# of the geometry it was built with under SCENE_GEOMETRY_VERSION; a description without it is version 1.
# A dataset of another version than the code's is refused by training and replay and flagged by `onevla
# data check` (`geometry_mismatch` in sim/data/reader.py): its images and states show other objects than
# evaluation does.
# Bump a version with any change of the objects' sizes or shapes (sim/bridge/objects.py) or of the houses.
SCENE_GEOMETRY_VERSION = "geometry_version"
# 1: this project's first objects (towel 14 cm, plate 16 cm, basket plane 14 x 12 cm, a flat spoon, ...);
# 2: SimplerEnv's Bridge sizes (sim/bridge/objects.py, docs/protocols.md).
BRIDGE_GEOMETRY_VERSION = 2
NAV_GEOMETRY_VERSION = 1

# Episode caps (docs/protocols.md): the OneVLA release's 120 steps for every manipulation task; SimplerEnv's
# own cap of each task is `BridgeTask.simpler_max_steps` (60, or 120 for the eggplant).
MANI_MAX_STEPS = 120
# Navigation: VLN-CE's cap; the OneVLA release's early stop forces STOP after 200 steps or
# after 25 steps without progress toward the goal (options of the nav envs).
NAV_MAX_STEPS = 500
ONEVLA_FORCE_STOP_STEPS = 200
ONEVLA_NO_PROGRESS_STEPS = 25


_REAL_KINDS = "iuf"  # numpy dtype kinds an action may have: signed and unsigned integers, floating point
_DTYPE_KINDS = {  # why each other kind is refused, for the message
    "b": "booleans: a mask, not an action; pass numbers, e.g. a float one-hot",
    "c": "complex numbers: the imaginary part would be dropped",
    "U": "text",
    "S": "bytes",
    "O": "Python objects",
    "V": "raw or structured records",
    "M": "dates",
    "m": "time spans",
}


def _checked_action(action) -> np.ndarray:
    """`action` as a float64 copy after the checks every env makes: real numbers, shape (ACTION_DIM,),
    finite; anything else is a clear ActionError.  -> (ACTION_DIM,) float64"""
    try:
        a = np.asarray(action)
    except (ValueError, TypeError) as exc:  # ragged nesting, or an object numpy cannot make an array of
        raise ActionError(
            f"action must be an array of {ACTION_DIM} numbers; got {type(action).__name__}: {exc}"
        ) from exc
    # Refused before any conversion: numpy would parse strings ("0.1" -> 0.1) and drop imaginary parts.
    if a.dtype.kind not in _REAL_KINDS:
        raise ActionError(
            f"action must hold real numbers (an integer or floating-point dtype, e.g. float32); got dtype "
            f"{a.dtype} ({_DTYPE_KINDS.get(a.dtype.kind, 'not a number')})"
        )
    if a.shape != (ACTION_DIM,):
        raise ActionError(
            f"action must have shape ({ACTION_DIM},) (the unified action {', '.join(ACTION_NAMES)}); "
            f"got shape {a.shape}"
        )
    a = a.astype(np.float64)  # a copy: the caller may clip it in place
    if not np.isfinite(a).all():
        bad = [ACTION_NAMES[i] for i in np.flatnonzero(~np.isfinite(a))]
        raise ActionError(f"action has non-finite values in {bad}; rejected before reaching the simulator")
    return a


def validate_action(action) -> np.ndarray:
    """The unified action as every env takes it, else a clear ActionError before anything reaches
    `data.ctrl` (MuJoCo would silently zero all controls on NaN): an integer or floating-point dtype (bool,
    complex, str, bytes and object arrays are refused, naming the dtype, since numpy would parse strings and
    truncate complex numbers), shape (ACTION_DIM,), finite. Returned clipped to the action bounds.
    Navigation adds its own rule on dims 0-3 (`nav_command`).  -> (ACTION_DIM,) float64"""
    a = _checked_action(action)
    # = np.clip(a, ACTION_LOW, ACTION_HIGH) at a third of its cost per call (every env step makes one)
    np.maximum(a, ACTION_LOW, out=a)
    return np.minimum(a, ACTION_HIGH, out=a)


def nav_command(action) -> int:
    """The navigation command a unified action selects: an index into NAV_COMMANDS, else a clear ActionError.

    The rule: the action passes `validate_action`'s checks (real dtype, shape (ACTION_DIM,), finite), and
    its dims 0-3 (p_forward, p_turn_left, p_turn_right, p_stop) are non-negative scores or probabilities
    with ONE strictly largest value, whose command is executed. They need not sum to 1 nor stay at or
    below 1: the largest is found on the values as given, before any clipping (clipping at 1 could tie
    them). Refused, since any command would be a guess: all zeros (the manipulation no-op, which a bare
    argmax reads as FORWARD), a tie for the largest (a two-hot), and any negative value (logits or a sign
    error, not scores). Dims 4-10 are ignored. A one-hot over dims 0-3 (the expert's and the datasets'
    labels) always passes."""
    p = _checked_action(action)[NAV_SLICE].tolist()  # 4 floats: builtins beat numpy calls at this size
    best = max(p)
    if min(p) >= 0 and p.count(best) == 1:
        return p.index(best)
    names = ACTION_NAMES[NAV_SLICE]
    given = ", ".join(f"{n}={v:g}" for n, v in zip(names, p, strict=True))
    if min(p) < 0:
        wrong = f"negative values in {[n for n, v in zip(names, p, strict=True) if v < 0]}"
    elif best == 0:
        wrong = "all are zero (as in a manipulation action)"
    else:
        wrong = f"{[n for n, v in zip(names, p, strict=True) if v == best]} tie for the largest"
    raise ActionError(
        f"navigation action dims 0-3 ({given}) select no command: {wrong}. They must be non-negative scores "
        "or probabilities with one strictly largest value, whose command is executed (e.g. the one-hot "
        "1, 0, 0, 0 for forward)"
    )


EPISODE_NOT_STARTED = "not started"  # an env's episode state before its first reset


def episode_ended_error(ended: str, steps: int) -> EpisodeEndedError:
    """What every env raises when `step` is called with no episode running: after a step returned
    terminated or truncated (`ended` names which, at `steps`), or before the first reset (`ended` is
    EPISODE_NOT_STARTED). The env raises it before touching anything, so the state and the metrics stay as the
    last step left them: no metric changes after the end."""
    if ended == EPISODE_NOT_STARTED:
        when = "before the first reset()"
    else:
        when = f"after the episode was {ended} at step {steps}"
    return EpisodeEndedError(
        f"step() called {when}; nothing was moved and the metrics are unchanged. "
        "Call reset() to start a new episode."
    )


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
