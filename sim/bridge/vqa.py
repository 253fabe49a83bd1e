"""Bridge's visual question answering from simulator truth: questions about the current frame of a Bridge
env, with answers right by construction (what the worlds share, the item and the frame's questions, is
sim/vqa.py).

Each question type is one function `(env, rng) -> VQAItem | None` in the registry `BRIDGE_VQA_TYPES`. A type
returns None when it does not apply to the frame (nothing to compare) or when its answer would be
arguable: two objects within `SIDE_MARGIN` of each other along the axis asked about, a distance within
`ROUNDING_MARGIN` of a whole-centimetre rounding edge, a gripper near half open, a colour about as close to
two palette names, an object touched by one finger only. Subjects (which object, which pair) are drawn
with `rng` from those for which the answer is clear, so the same rng state and sim state give the same
items.

Frames: everything is in the robot base frame [m], as the env reports it: +x away from the robot, +y to its
left (so "left from the robot's point of view" is +y), +z up, the table top at z = 0. Object positions are
the reference points of the success rule (sim/bridge/objects.py): box centres, the basket's floor.
"""

from collections.abc import Callable

import numpy as np

from onevla.sim import contracts as C
from onevla.sim.bridge.env import SUCCESS_XY_MARGIN, BridgeEnv
from onevla.sim.bridge.language import object_words
from onevla.sim.bridge.objects import DISTRACTORS, OBJECTS
from onevla.sim.vqa import VQAItem

SIDE_MARGIN = 0.02  # [m] two positions must differ by more than this along the axis a question compares
ROUNDING_MARGIN = 0.001  # [m] a distance this close to a half centimetre (a rounding edge) is not asked
ON_TABLE_MIN_Z = -0.05  # [m] below this (base frame) an object is parked under the table or has fallen
AIRBORNE_HEIGHT = 0.04  # [m] an object this far above its resting height is in the air (carried, falling)
GRIPPER_MARGIN = 0.004  # [m] an opening within this of the middle of the finger travel is not asked
CLOSEST_MARGIN = 0.02  # [m] the nearest object must be this much nearer than the second
COLOUR_RATIO = 0.7  # the nearest palette colour must be at most this fraction of the second one's distance
ON_TARGET_XY_MARGIN = 0.01  # [m] "on the target" is not asked this close to the xy edge of the success rule
ON_TARGET_Z_MARGIN = 0.005  # [m] nor this close to its bound on the vertical gap

# Colour names and a representative rgb each (as MuJoCo's geom rgba); an object's colour is the nearest one
# (Euclidean in rgb).
# Chosen so that every catalogue colour keeps its name under the layouts' per-channel scale of +-15% or is
# skipped as ambiguous (the basket, tan, is "yellow" as SimplerEnv's instruction calls it).
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.8, 0.1, 0.1),
    "orange": (0.95, 0.5, 0.1),
    "yellow": (0.9, 0.8, 0.2),
    "green": (0.15, 0.65, 0.2),
    "blue": (0.15, 0.3, 0.8),
    "purple": (0.4, 0.12, 0.45),
    "white": (0.95, 0.95, 0.95),
    "grey": (0.7, 0.7, 0.72),
    "black": (0.08, 0.08, 0.08),
    "brown": (0.5, 0.3, 0.12),
}
_PALETTE_RGB = np.array(list(PALETTE.values()))  # (n_colours, 3)
_CONTAINERS = ("basket",)  # targets that the source goes *in*, not on
YES, NO = "yes", "no"


# --- sim truth the questions read ------------------------------------------------------------------------
def scene_objects(env: BridgeEnv) -> tuple[str, ...]:
    """Every object body in the scene: the task's source and target and all distractors (placed or not)."""
    return (env.task.source, env.task.target, *DISTRACTORS)


def _pos(env: BridgeEnv, name: str) -> np.ndarray:
    return env.object_pose(name)[0]


def objects_on_table(env: BridgeEnv) -> list[str]:
    """Objects on (or above) the table: not parked under it (distractors not in this episode) or fallen."""
    return [n for n in scene_objects(env) if _pos(env, n)[2] > ON_TABLE_MIN_Z]


def _airborne(env: BridgeEnv, name: str) -> bool:
    return bool(_pos(env, name)[2] - OBJECTS[name].rest_height > AIRBORNE_HEIGHT)


def fingers_touching(env: BridgeEnv, name: str) -> int:
    """How many of the two fingers touch object `name` now (BridgeEnv's grasp test asks for both)."""
    return env.fingers_touching(name)


def object_rgb(env: BridgeEnv, name: str) -> np.ndarray:
    """The current rgb of an object's main colour, as rendered (the layouts rescale it per episode).  (3,)"""
    geoms = [
        env.model.geom(f"{name}/{i}").id
        for i, part in enumerate(OBJECTS[name].parts)
        if part.visible and part.colour_key == "main"
    ]
    return env.model.geom_rgba[geoms, :3].mean(axis=0)


def colour_name(rgb: np.ndarray) -> str | None:
    """The nearest palette name of `rgb`; None when the second nearest is about as near."""
    dist = np.linalg.norm(_PALETTE_RGB - np.asarray(rgb, float), axis=1)
    first, second = np.argsort(dist)[:2]
    return list(PALETTE)[first] if dist[first] <= COLOUR_RATIO * dist[second] else None


def whole_cm(distance: float) -> int | None:
    """`distance` [m] rounded to whole centimetres; None within ROUNDING_MARGIN of a rounding edge."""
    cm = distance * 100
    if abs(cm - np.floor(cm) - 0.5) < ROUNDING_MARGIN * 100:
        return None
    return round(cm)


def _box_distance(env: BridgeEnv, name: str, point_base: np.ndarray) -> float:
    """Distance [m] from a point to the object's reference box at its current pose (0 inside)."""
    m, d = env.model, env.data
    base = m.body(env.arm.base_body).id
    R_base_obj = d.xmat[base].reshape(3, 3).T @ d.xmat[m.body(name).id].reshape(3, 3)
    p_obj = R_base_obj.T @ (point_base - _pos(env, name))
    outside = np.maximum(np.abs(p_obj) - np.array(OBJECTS[name].half_extents), 0.0)
    return float(np.linalg.norm(outside))


def _pick(rng: np.random.Generator, options: list):
    return options[int(rng.integers(len(options)))]


def _the(name: str) -> str:
    return f"the {object_words(name)}"


def _a(name: str) -> str:
    words = object_words(name)
    return f"{'an' if words[0] in 'aeiou' else 'a'} {words}"


def _preposition(env: BridgeEnv) -> str:
    return "in" if env.task.target in _CONTAINERS else "on"


# --- the question types ----------------------------------------------------------------------------------
def object_colour(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """What colour is the plate? -> the palette name nearest to its current rgb."""
    named = [(n, c) for n in objects_on_table(env) if (c := colour_name(object_rgb(env, n))) is not None]
    if not named:
        return None
    name, colour = _pick(rng, named)
    return VQAItem("object_colour", f"What colour is {_the(name)}?", colour)


def left_or_right(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Is A to the left or to the right of B, from the robot's point of view? (base-frame y)"""
    on_table = objects_on_table(env)
    pairs = [
        (a, b, dy)
        for a in on_table
        for b in on_table
        if a != b and abs(dy := _pos(env, a)[1] - _pos(env, b)[1]) > SIDE_MARGIN
    ]
    if not pairs:
        return None
    a, b, dy = _pick(rng, pairs)
    question = f"From the robot's point of view, is {_the(a)} to the left or to the right of {_the(b)}?"
    return VQAItem("left_or_right", question, "left" if dy > 0 else "right")


def closer_to_robot(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Which is closer to the robot, A or B? Asked only where the base-frame x and the horizontal distance
    from the base agree, and x differs by more than SIDE_MARGIN."""
    on_table = objects_on_table(env)
    pairs = []
    for i, a in enumerate(on_table):
        for b in on_table[i + 1 :]:
            pa, pb = _pos(env, a), _pos(env, b)
            dx, dr = pa[0] - pb[0], np.linalg.norm(pa[:2]) - np.linalg.norm(pb[:2])
            if abs(dx) > SIDE_MARGIN and np.sign(dx) == np.sign(dr):
                pairs.append((a, b, a if dx < 0 else b))
    if not pairs:
        return None
    a, b, closer = _pick(rng, pairs)
    if rng.integers(2):  # either order in the question
        a, b = b, a
    return VQAItem(
        "closer_to_robot", f"Which is closer to the robot, {_the(a)} or {_the(b)}?", object_words(closer)
    )


def object_count(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """How many objects are on the table? Not asked while one is held or in the air."""
    on_table = objects_on_table(env)
    if any(_airborne(env, n) or fingers_touching(env, n) == 2 for n in on_table):
        return None
    return VQAItem("object_count", "How many objects are on the table?", str(len(on_table)))


def holding_source(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Is the gripper holding the carrot? BridgeEnv's grasp test (both fingers touch the source)."""
    source = env.task.source
    if fingers_touching(env, source) == 1:  # closing on it or letting go: neither answer is clear
        return None
    answer = YES if env.evaluate()["is_src_obj_grasped"] else NO
    return VQAItem("holding_source", f"Is the gripper holding {_the(source)}?", answer)


def source_on_target(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Is the carrot on the plate? The success rule's geometry (BridgeEnv.evaluate), in the task's words.
    Not asked near the rule's edges, nor while the source is held (held just above the target, the rule
    says yes where a person would say it is not yet there)."""
    t = env.task
    on_target = env.evaluate()["src_on_target"]
    if fingers_touching(env, t.source):
        return None
    src, tgt = _pos(env, t.source), _pos(env, t.target)
    # The success rule's xy radius: the norm of the target's xy half extents (SimplerEnv's, yaw-free).
    hx, hy, hz_tgt = OBJECTS[t.target].half_extents
    xy_limit = np.linalg.norm([hx, hy]) + SUCCESS_XY_MARGIN
    xy_slack = xy_limit - np.linalg.norm(src[:2] - tgt[:2])
    gap = src[2] - tgt[2] - hz_tgt - OBJECTS[t.source].half_extents[2]
    if abs(xy_slack) < ON_TARGET_XY_MARGIN or (
        xy_slack > 0 and abs(gap - t.z_tolerance) < ON_TARGET_Z_MARGIN
    ):
        return None
    question = f"Is {_the(t.source)} {_preposition(env)} {_the(t.target)}?"
    return VQAItem("source_on_target", question, YES if on_target else NO)


def gripper_height(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """How high above the table is the tool centre (between the fingertips)? Whole centimetres."""
    cm = whole_cm(float(env.tcp_pos()[2]))
    if cm is None:
        return None
    question = "How high above the table is the point between the gripper's fingertips?"
    return VQAItem("gripper_height", question, f"about {cm} cm")


def gripper_open(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Is the gripper open or closed? The measured opening against the middle of the finger travel; closed
    on an object counts as closed (a 3 cm block holds the pads past the middle)."""
    if fingers_touching(env, env.task.source) == 2:
        return VQAItem("gripper_open", "Is the gripper open or closed?", "closed")
    arm = env.arm
    opening = float(env.state()[C.STATE_GRIPPER_OPENING][0])  # [m]
    middle = arm.opening(0.5 * (arm.finger_closed + arm.finger_open))  # [m]
    if abs(opening - middle) < GRIPPER_MARGIN or any(fingers_touching(env, n) for n in scene_objects(env)):
        return None
    return VQAItem("gripper_open", "Is the gripper open or closed?", "open" if opening > middle else "closed")


def closest_to_gripper(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Which object is closest to the gripper? Distance from the tool centre to each object's box."""
    on_table = objects_on_table(env)
    if len(on_table) < 2:
        return None
    tcp = env.tcp_pos()
    dist = np.array([_box_distance(env, n, tcp) for n in on_table])
    first, second = np.argsort(dist)[:2]
    if dist[second] - dist[first] < CLOSEST_MARGIN:
        return None
    return VQAItem(
        "closest_to_gripper", "Which object is closest to the gripper?", object_words(on_table[first])
    )


def source_target_distance(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """How far apart are the centres of the source and the target, along the table? Whole centimetres."""
    t = env.task
    cm = whole_cm(float(np.linalg.norm(_pos(env, t.source)[:2] - _pos(env, t.target)[:2])))
    if cm is None:
        return None
    question = f"How far apart are the centres of {_the(t.source)} and {_the(t.target)}, along the table?"
    return VQAItem("source_target_distance", question, f"about {cm} cm")


def object_present(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Is there a red can on the table? Any catalogue object; yes and no drawn equally often where both
    are possible. An object in the air (held) is not asked about."""
    on_table = objects_on_table(env)
    present = [n for n in on_table if not _airborne(env, n) and not fingers_touching(env, n)]
    absent = [n for n in OBJECTS if n not in on_table]
    options = [o for o in (present, absent) if o]
    if not options:
        return None
    chosen = _pick(rng, options)
    name = _pick(rng, chosen)
    return VQAItem("object_present", f"Is there {_a(name)} on the table?", YES if chosen is present else NO)


def task_instruction(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """What is the robot asked to do? -> the episode's instruction."""
    return VQAItem("task_instruction", "What is the robot asked to do?", env.layout.instruction)


def side_of_gripper(env: BridgeEnv, rng: np.random.Generator) -> VQAItem | None:
    """Is the plate to the left or to the right of the gripper, from the robot's point of view?"""
    tcp = env.tcp_pos()
    options = [
        (n, dy)
        for n in objects_on_table(env)
        if not fingers_touching(env, n) and abs(dy := _pos(env, n)[1] - tcp[1]) > SIDE_MARGIN
    ]
    if not options:
        return None
    name, dy = _pick(rng, options)
    question = f"From the robot's point of view, is {_the(name)} to the left or to the right of the gripper?"
    return VQAItem("side_of_gripper", question, "left" if dy > 0 else "right")


BRIDGE_VQA_TYPES: dict[str, Callable[[BridgeEnv, np.random.Generator], VQAItem | None]] = {
    "object_colour": object_colour,
    "left_or_right": left_or_right,
    "closer_to_robot": closer_to_robot,
    "object_count": object_count,
    "holding_source": holding_source,
    "source_on_target": source_on_target,
    "gripper_height": gripper_height,
    "gripper_open": gripper_open,
    "closest_to_gripper": closest_to_gripper,
    "source_target_distance": source_target_distance,
    "object_present": object_present,
    "task_instruction": task_instruction,
    "side_of_gripper": side_of_gripper,
}
