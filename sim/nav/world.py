"""A house ready to navigate: its description, compiled model and occupancy grid, built once per house.

Houses come from fixed seeds per split: `train` houses are numbered 0 .. N_HOUSES["train"]-1
from their own seed range; `val_seen` episodes are new episodes in those same houses; `val_unseen` houses come
from a disjoint seed range and use the held-out furniture/colour combinations (assets/furniture.py), so their
layouts and some of their looks never appear in training. A house whose sub-seed fails (a layout that does
not partition, a required piece with no place, a doorway or room the base cannot reach on the occupancy
grid) is retried with the next sub-seed; `House.attempt` records which one was used.
"""

from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from onevla.errors import ConfigError, SceneError
from onevla.sim.nav.house import MAX_ATTEMPTS, House, HouseConfig, generate_house
from onevla.sim.nav.navgrid import NavGrid, build_grid
from onevla.sim.nav.scene import build_spec

SPLITS = ("train", "val_seen", "val_unseen")
N_HOUSES = {"train": 200, "val_seen": 200, "val_unseen": 40}  # houses each split's episodes are drawn from
HOUSE_SPLIT = {"train": "train", "val_seen": "train", "val_unseen": "val_unseen"}  # whose houses
HOUSE_SEED_BASE = {"train": 1_000_000, "val_unseen": 2_000_000}  # house seed = base + index
MIN_NAVIGABLE_CELLS = 30  # per room: a room the base can stand in at fewer places is rejected (0.3 m^2)


def check_split(split: str) -> None:
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {', '.join(SPLITS)}; got {split!r}")


@dataclass
class World:
    house: House
    model: mujoco.MjModel
    grid: NavGrid
    room_of_cell: np.ndarray  # (H, W) int room index of each cell (-1 outside every room)
    reachable: np.ndarray  # (H, W) bool: navigable and connected to the house's doorways


def house_seed(split: str, index: int) -> int:
    return HOUSE_SEED_BASE[HOUSE_SPLIT[split]] + int(index)


DEFAULT_HOUSES = HouseConfig()


@lru_cache(maxsize=8)
def load_world(split: str, index: int, config: HouseConfig = DEFAULT_HOUSES) -> World:
    """The world of house `index` of `split`'s houses (cached: building one takes about 0.1 s)."""
    check_split(split)
    kind = HOUSE_SPLIT[split]
    if not 0 <= index < N_HOUSES[kind]:
        raise ConfigError(f"house index must be in [0, {N_HOUSES[kind]}) for split {split}; got {index}")
    seed = house_seed(split, index)
    reasons = []
    for attempt in range(MAX_ATTEMPTS):
        try:
            house = generate_house(kind, index, seed, config, attempt)
            return build_world(house)
        except SceneError as exc:
            reasons.append(f"sub-seed {attempt}: {exc}")
    raise SceneError(
        f"no buildable house for {kind} house {index} after {MAX_ATTEMPTS} sub-seeds: "
        + "; ".join(reasons[-3:])
    )


def build_world(house: House) -> World:
    """Compile a house, derive its grid and check that the base can reach every room (SceneError if not)."""
    spec = build_spec(house)
    model = spec.compile()
    grid = build_grid(model, house.size)
    H, W = grid.clearance.shape
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    centres = grid.origin + (np.stack([jj, ii], -1) + 0.5) * grid.res
    room_of_cell = np.full((H, W), -1, dtype=int)
    for room in house.rooms:
        x0, y0, x1, y1 = room.rect
        inside = (
            (centres[..., 0] > x0) & (centres[..., 0] < x1) & (centres[..., 1] > y0) & (centres[..., 1] < y1)
        )
        room_of_cell[inside] = room.index
    door = house.doors[0]
    field = grid.distance_field(door.centre)
    reachable = np.isfinite(field) & (room_of_cell >= 0)
    for d in house.doors:
        if not np.isfinite(grid.geodesic(field, d.centre)):
            raise SceneError(f"the doorway between rooms {d.rooms} cannot be reached by the base")
    for room in house.rooms:
        n = int((reachable & (room_of_cell == room.index)).sum())
        if n < MIN_NAVIGABLE_CELLS:
            raise SceneError(
                f"room {room.index} ({room.type}) has {n} reachable cells, fewer than {MIN_NAVIGABLE_CELLS}"
            )
    return World(house, model, grid, room_of_cell, reachable)
