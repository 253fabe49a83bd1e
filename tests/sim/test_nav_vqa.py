"""House VQA from sim truth, in a hand-built house where every answer is known."""

import math

import numpy as np
import pytest

from onevla.sim.nav import vqa as V
from onevla.sim.nav.env import NavEnv
from onevla.sim.nav.episodes import NavEpisode
from onevla.sim.nav.house import Door, House, Piece, Room
from onevla.sim.nav.world import build_world
from onevla.sim.vqa import VQAItem, questions_for_frame


@pytest.fixture(scope="module")
def env():
    """An 8 x 5 m hallway with a red sofa against its north wall, a doorway east into an office."""
    house = House("train", 0, 0, 0, (12.0, 5.0),
                  (Room(0, "hallway", (0, 0, 8, 5), "grey tile", "white"),
                   Room(1, "office", (8, 0, 12, 5), "dark wood", "grey")),
                  (Door((0, 1), (8.0, 2.5), 1),),
                  (Piece(0, "sofa", "red", 0, (2.0, 4.49), math.pi),))  # fmt: skip
    episode = NavEpisode("train", 0, 0, 0, (5.0, 2.5, 0.0), (10.0, 2.5), 1, None,
                         np.array([[5.0, 2.5], [10.0, 2.5]]), 5.0)  # fmt: skip
    e = NavEnv(image_size=56)
    e.start_episode(build_world(house), episode)
    yield e
    e.close()


def _ask(fn, env, seed=0):
    return fn(env, np.random.default_rng(seed))


def test_room_wall_colour_and_goal_room_come_from_the_house(env):
    env.place_base(5.0, 2.5, math.pi / 2)
    assert _ask(V.which_room, env).answer == "hallway"
    assert _ask(V.wall_colour, env).answer == "white"
    assert _ask(V.goal_room, env).answer == "office"
    env.place_base(7.9, 2.5, 0.0)  # in the doorway: which room is not asked
    assert _ask(V.which_room, env) is None


def test_what_is_ahead_is_the_first_thing_a_ray_meets(env):
    env.place_base(2.0, 2.5, math.pi / 2)  # facing north, toward the sofa
    assert _ask(V.what_is_ahead, env).answer == "a red sofa"
    env.place_base(5.0, 2.5, -math.pi / 2)  # facing the south wall, 2.4 m away
    assert _ask(V.what_is_ahead, env).answer == "a wall"


def test_door_side_and_object_side_follow_the_heading(env):
    env.place_base(5.0, 2.5, math.pi / 2)  # facing north: the doorway (east) is on the right, the sofa left
    answers = {}
    for seed in range(8):
        item = _ask(V.door_side, env, seed)
        answers[item.question] = item.answer
    assert answers == {"Is there a doorway to the robot's left?": "no",
                       "Is there a doorway to the robot's right?": "yes"}  # fmt: skip
    assert _ask(V.object_side, env).answer == "left"
    assert _ask(V.furniture_colour, env).answer == "red"


def test_counts_and_the_machinery_draw_nav_types(env):
    env.place_base(5.0, 2.5, 0.0)
    counts = {(i := _ask(V.furniture_count, env, s)).question: i.answer for s in range(10)}
    assert counts.get("How many sofas are in this room?", "1") == "1"
    assert all(a == "0" for q, a in counts.items() if "sofas" not in q)
    items = questions_for_frame(env, np.random.default_rng(0))
    assert items and all(isinstance(i, VQAItem) and i.question_type in V.NAV_VQA_TYPES for i in items)
