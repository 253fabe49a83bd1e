"""Visual question answering about houses, answered from sim truth (the navigation registry of
sim/bridge/vqa.py's machinery: `questions_for_frame` picks it for a navigation env).

Each type is `(env, rng) -> VQAItem | None` on an unwrapped NavEnv; None where the question does not apply
or its answer would be arguable: in a doorway (which room?), a thing within `ANGLE_MARGIN` of the boundary
between "left" and "right" or "ahead", a ray ahead that hits different things a few degrees apart.

Frames: bearings are relative to the base's heading, counter-clockwise positive ("left"), as the robot's
camera sees them.
"""

import math
from collections.abc import Callable

import mujoco
import numpy as np

from onevla.assets.furniture import FURNITURE, SAID_COLOUR
from onevla.sim.nav.house import DOOR_WIDTH
from onevla.sim.nav.instructions import piece_name
from onevla.sim.nav.scene import COLLISION_GROUP
from onevla.sim.robots.diffdrive import BASE_BODY
from onevla.sim.vqa import VQAItem

ANGLE_MARGIN = math.radians(12)  # [rad] from a side boundary, a bearing is not asked about
AHEAD_RANGE = 4.0  # [m] the farthest hit "what is ahead" reports
AHEAD_HEIGHT = 0.6  # [m] the ray's height: meets beds, tables, sofas as well as tall things
AHEAD_SPREAD = math.radians(4)  # [rad] rays this far either side must hit the same thing
YES, NO = "yes", "no"


def _room(env):
    x, y, _ = env.pose()
    house = env.world.house
    index = house.room_at((x, y))
    if index is None:
        return None
    for door in house.doors_of(index):  # in a doorway: neither room's answer is clear
        if np.hypot(x - door.centre[0], y - door.centre[1]) < DOOR_WIDTH:
            return None
    return house.rooms[index]


def _bearing(env, xy) -> float:
    x, y, yaw = env.pose()
    return (math.atan2(xy[1] - y, xy[0] - x) - yaw + math.pi) % (2 * math.pi) - math.pi


def _pick(rng, options):
    return options[int(rng.integers(len(options)))]


def which_room(env, rng) -> VQAItem | None:
    room = _room(env)
    if room is None:
        return None
    return VQAItem("which_room", "Which room is the robot in?", room.type)


def _ray_hit(env, yaw: float) -> str | None:
    """What a horizontal ray from the base along `yaw` meets first within AHEAD_RANGE: a piece's index as
    'piece:N', 'wall', or None."""
    x, y, _ = env.pose()
    m, d = env.model, env.data
    groups = np.zeros(6, dtype=np.uint8)
    groups[0] = groups[COLLISION_GROUP] = 1  # walls and the furniture's collision boxes
    geomid = np.zeros(1, dtype=np.int32)
    dist = mujoco.mj_ray(
        m,
        d,
        np.array([x, y, AHEAD_HEIGHT]),
        np.array([math.cos(yaw), math.sin(yaw), 0.0]),
        groups,
        1,
        m.body(BASE_BODY).id,
        geomid,
    )
    if dist < 0 or dist > AHEAD_RANGE:
        return None
    name = m.geom(int(geomid[0])).name
    if name.startswith("furn"):
        return "piece:" + name.split("/")[0][len("furn") :]
    return "wall" if "/wall" in name else None


def what_is_ahead(env, rng) -> VQAItem | None:
    """What is straight ahead of the robot? The first thing a ray along the heading meets (the same for rays
    a few degrees either side, else not asked)."""
    _, _, yaw = env.pose()
    hits = {_ray_hit(env, yaw + k * AHEAD_SPREAD) for k in (-1, 0, 1)}
    if len(hits) != 1 or None in hits:
        return None
    hit = hits.pop()
    answer = (
        "a wall" if hit == "wall" else piece_name(env.world, int(hit.split(":")[1])).replace("the ", "a ", 1)
    )
    return VQAItem("what_is_ahead", "What is straight ahead of the robot?", answer)


def door_side(env, rng) -> VQAItem | None:
    """Is there a doorway to the robot's left (or right)? Doorways of the room it is in."""
    room = _room(env)
    if room is None:
        return None
    side = _pick(rng, ("left", "right"))
    sign = 1 if side == "left" else -1
    bearings = [sign * _bearing(env, d.centre) for d in env.world.house.doors_of(room.index)]
    if any(
        abs(b - math.radians(30)) < ANGLE_MARGIN or abs(b - math.radians(150)) < ANGLE_MARGIN
        for b in bearings
    ):
        return None
    yes = any(math.radians(30) < b < math.radians(150) for b in bearings)
    return VQAItem("door_side", f"Is there a doorway to the robot's {side}?", YES if yes else NO)


def furniture_colour(env, rng) -> VQAItem | None:
    """What colour is the sofa in this room? Pieces whose type is alone in the room and comes in colours."""
    room = _room(env)
    if room is None:
        return None
    pieces = [p for p in env.world.house.furniture if p.room == room.index]
    kinds = [p.type for p in pieces]
    options = [
        p
        for p in pieces
        if kinds.count(p.type) == 1 and len(FURNITURE[p.type].colours) > 1 and p.type != "plant"
    ]
    if not options:
        return None
    p = _pick(rng, options)
    return VQAItem("furniture_colour", f"What colour is the {p.type} in this room?", SAID_COLOUR[p.colour])


def furniture_count(env, rng) -> VQAItem | None:
    """How many chairs are in this room? A type present in the room, or (half the time) one that is not."""
    room = _room(env)
    if room is None:
        return None
    kinds = [p.type for p in env.world.house.furniture if p.room == room.index]
    absent = sorted(set(FURNITURE) - set(kinds))
    kind = _pick(rng, kinds) if kinds and (not absent or rng.uniform() < 0.5) else _pick(rng, absent)
    plural = kind + ("es" if kind.endswith("h") else "s")
    return VQAItem("furniture_count", f"How many {plural} are in this room?", str(kinds.count(kind)))


def object_side(env, rng) -> VQAItem | None:
    """Is the bed to the robot's left or right? Pieces of the room clearly to one side."""
    room = _room(env)
    if room is None:
        return None
    options = []
    for p in env.world.house.furniture:
        if p.room == room.index and FURNITURE[p.type].landmark:
            b = _bearing(env, p.pos)
            if ANGLE_MARGIN < abs(b) < math.pi - ANGLE_MARGIN:
                options.append((p, "left" if b > 0 else "right"))
    if not options:
        return None
    p, side = _pick(rng, options)
    name = piece_name(env.world, p.index)
    return VQAItem("object_side", f"Is {name} to the robot's left or to its right?", side)


def wall_colour(env, rng) -> VQAItem | None:
    room = _room(env)
    if room is None:
        return None
    return VQAItem("wall_colour", "What colour are the walls of this room?", room.wall)


def goal_room(env, rng) -> VQAItem | None:
    """Which room is the goal in? (the instruction's destination, from sim truth)"""
    episode = env.layout.episode
    return VQAItem(
        "goal_room", "Which room does the instruction lead to?", env.world.house.rooms[episode.goal_room].type
    )


NAV_VQA_TYPES: dict[str, Callable] = {
    "which_room": which_room,
    "what_is_ahead": what_is_ahead,
    "door_side": door_side,
    "furniture_colour": furniture_colour,
    "furniture_count": furniture_count,
    "object_side": object_side,
    "wall_colour": wall_colour,
    "goal_room": goal_room,
}
