"""Language from sim truth: the chain-of-thought string the Bridge expert says at each step.

Directions are in the robot base frame as a person behind the robot would say them: +x is "forward"
(away from the robot), +y is "left", +z is "up". Distances are rounded to whole centimetres.
"""

import numpy as np

_PHASE_TEXT = {
    "approach": ("reach above the {src}", "move above it with the gripper open, turned to its long axis"),
    "descend": ("reach the {src}", "lower the open gripper around it"),
    "grasp": ("grasp the {src}", "close the gripper on it"),
    "lift": ("lift the {src}", "raise it clear of the table"),
    "carry": ("carry the {src} to the {tgt}", "move it above the {tgt}"),
    "place": ("place the {src} on the {tgt}", "lower it onto the {tgt}"),
    "release": ("release the {src}", "open the gripper to let it go"),
    "retreat": ("retreat", "move the gripper up and away"),
    "done": ("done", "stay still; the {src} is on the {tgt}"),
}
PHASES = tuple(_PHASE_TEXT)


def object_words(name: str) -> str:
    """How an object type is said: "green_cube" -> "green block"."""
    return name.replace("_cube", " block").replace("_", " ")


def relative_position(delta: np.ndarray) -> str:
    """Where a point `delta` [m] (point - gripper, base frame) is relative to the gripper, as a phrase:
    '4 cm left and 9 cm down from the gripper', or 'at the gripper'."""
    parts = []
    for value, pos, neg in (
        (delta[0], "forward", "back"),
        (delta[1], "left", "right"),
        (delta[2], "up", "down"),
    ):
        cm = round(abs(float(value)) * 100)
        if cm >= 1:
            parts.append(f"{cm} cm {pos if value > 0 else neg}")
    if not parts:
        return "at the gripper"
    joined = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    return f"{joined} from the gripper"


def chain_of_thought(phase: str, source: str, target: str, focus_name: str, focus_delta: np.ndarray) -> str:
    """One step's reasoning: the subtask, where the object that matters is, and why the next motion."""
    subtask, motion = _PHASE_TEXT[phase]
    src, tgt = object_words(source), object_words(target)
    where = f"the {object_words(focus_name)} is {relative_position(focus_delta)}"
    head, tail = f"Subtask: {subtask.format(src=src, tgt=tgt)}.", f"Next: {motion.format(src=src, tgt=tgt)}."
    if phase in ("done", "retreat"):
        return f"{head} {tail}"
    return f"{head} {where.capitalize()}. {tail}"
