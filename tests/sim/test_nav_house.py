"""Houses from seeds: reproducible, varied, connected, split-consistent; the occupancy grid is what MuJoCo
collides with; impossible requests are clear errors or recorded retries."""

import mujoco
import numpy as np
import pytest

from onevla.assets.furniture import UNSEEN_COMBOS
from onevla.assets.rooms import ROOM_TYPES
from onevla.errors import ConfigError, SceneError
from onevla.sim.nav.house import MAX_ROOMS, MIN_ROOMS, House, HouseConfig, generate_house
from onevla.sim.nav.world import build_world, house_seed, load_world
from onevla.sim.robots.diffdrive import CHASSIS_RADIUS

N_HOUSES = 40  # generated per test (about 15 ms each)


def _houses(split: str, n: int = N_HOUSES):
    out = []
    for i in range(n):
        try:
            out.append(generate_house(split, i, 5000 + i))
        except SceneError:
            continue  # a failed sub-seed; load_world retries those (tested below)
    return out


def test_same_seed_gives_the_same_house_and_another_seed_another():
    a = load_world("train", 3).house
    b = generate_house("train", 3, house_seed("train", 3), attempt=a.attempt)
    assert a.to_dict() == b.to_dict()
    assert House.from_dict(a.to_dict()) == a  # the scene description an episode stores rebuilds it
    assert load_world("train", 4).house.to_dict() != a.to_dict()


def test_houses_have_3_to_8_rooms_of_distinct_types_connected_by_doorways():
    houses = _houses("train")
    assert len(houses) >= N_HOUSES // 3
    for house in houses:
        types = [r.type for r in house.rooms]
        assert MIN_ROOMS <= len(types) <= MAX_ROOMS and len(set(types)) == len(types)
        for room in house.rooms:
            assert room.floor in ROOM_TYPES[room.type].floors and room.wall in ROOM_TYPES[room.type].walls
            required = {p.type for p in house.furniture if p.room == room.index}
            assert set(ROOM_TYPES[room.type].required) <= required, room.type
        reached, todo = {0}, [0]  # the doorways connect every room
        while todo:
            r = todo.pop()
            for d in house.doors_of(r):
                other = d.rooms[1] if d.rooms[0] == r else d.rooms[0]
                if other not in reached:
                    reached.add(other)
                    todo.append(other)
        assert reached == set(range(len(house.rooms)))


def test_layouts_vary_in_shape_and_connectivity():
    houses = _houses("train")
    n_rooms = {len(h.rooms) for h in houses}
    loops = [h for h in houses if len(h.doors) > len(h.rooms) - 1]  # more doorways than a tree
    shaped = [h for h in houses if sum(r.area for r in h.rooms) < 0.97 * h.size[0] * h.size[1]]  # L, T, U
    assert len(n_rooms) >= 4
    assert loops and shaped
    assert any(len(h.doors_of(r.index)) >= 3 for h in houses for r in h.rooms)  # hubs, not only corridors


def test_held_out_furniture_colours_appear_only_in_unseen_houses():
    train = [(p.type, p.colour) for h in _houses("train") for p in h.furniture]
    unseen = [(p.type, p.colour) for h in _houses("val_unseen") for p in h.furniture]
    assert not set(train) & UNSEEN_COMBOS
    assert set(unseen) & UNSEEN_COMBOS


def test_too_many_rooms_for_the_area_is_a_clear_error():
    config = HouseConfig(min_rooms=8, max_rooms=8, area_per_room=(6.0, 6.0), extra_cells=0)
    with pytest.raises(SceneError, match="too many rooms for the area"):
        generate_house("train", 0, 0, config)
    with pytest.raises(ConfigError, match="area_per_room"):
        HouseConfig(area_per_room=(2.0, 3.0))
    with pytest.raises(ConfigError, match="min_rooms"):
        HouseConfig(min_rooms=2)


def test_a_failed_sub_seed_is_retried_and_recorded():
    """Some house needs a retry; each earlier sub-seed of it fails with a SceneError (in the generator or
    in the world's reachability check), and the recorded one rebuilds the same house."""
    house = next(w.house for i in range(30) if (w := load_world("train", i)).house.attempt > 0)
    for attempt in range(house.attempt):
        with pytest.raises(SceneError):
            build_world(generate_house("train", house.index, house.seed, attempt=attempt))
    again = build_world(generate_house("train", house.index, house.seed, attempt=house.attempt)).house
    assert again.to_dict() == house.to_dict()


def test_occupancy_grid_is_what_mujoco_collides_with():
    """Teleport the base over the grid: where the grid leaves room for the chassis there is no contact,
    where it says the chassis would overlap an obstacle MuJoCo finds one."""
    world = load_world("train", 2)
    model, grid = world.model, world.grid
    data = mujoco.MjData(model)
    floor = model.geom("floor").id
    qadr = model.joint("base_free").qposadr[0]
    rng = np.random.default_rng(0)
    cells = np.argwhere(world.room_of_cell >= 0)
    free = blocked = 0
    for i, j in cells[rng.choice(len(cells), 300, replace=False)]:
        xy = grid.centre(i, j)
        c = float(grid.clearance_at(xy))
        if abs(c - CHASSIS_RADIUS) < 0.03:
            continue  # too close to call with the contact margin
        data.qpos[qadr : qadr + 7] = (*xy, 0.05, 1, 0, 0, 0)
        mujoco.mj_forward(model, data)
        hit = any(floor not in pair for pair in data.contact.geom[: data.ncon])
        assert hit == (c < CHASSIS_RADIUS), (xy, c)
        free += c > CHASSIS_RADIUS
        blocked += c < CHASSIS_RADIUS
    assert free > 50 and blocked > 10
