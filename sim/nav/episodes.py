"""Navigation episodes: a house, a start pose, a goal near a landmark or in a room, the reference path.

`sample_episode(split, seed)` is a function of its arguments alone. The seed picks the house (of the
split's houses) and, from a stream of its own, the goal and the start; a draw whose start and goal are too
close, too far or not connected is redrawn with the next sub-seed, and the number of redraws is recorded
(`NavEpisode.attempt`), so a dataset never holds an unsolvable episode.

The reference path is the shortest path on the house's navigation graph (navgrid.py), from the start to
the goal; its length is the geodesic distance, the `l` of SPL.
"""

from dataclasses import dataclass

import numpy as np

from onevla.assets.furniture import FURNITURE
from onevla.errors import SceneError
from onevla.sim.nav.world import HOUSE_SPLIT, N_HOUSES, World, check_split, load_world

MIN_GEODESIC = 3.0  # [m] shortest start-goal distance of an episode
MAX_GEODESIC = 16.0  # [m] longest (R2R-CE's paths are 5-20 m in larger houses)
LANDMARK_GOAL_PROB = 0.7  # otherwise the goal is a point in a room
GOAL_NEAR_PIECE = (0.35, 0.9)  # [m] a landmark goal lies this far from the piece's footprint
MAX_ATTEMPTS = 50
_SPLIT_TAG = {"train": 11, "val_seen": 12, "val_unseen": 13}  # keeps the splits' episode streams apart


@dataclass(frozen=True)
class NavEpisode:
    split: str
    seed: int
    house_index: int
    attempt: int  # redraws before this start/goal pair was accepted
    start: tuple[float, float, float]  # x [m], y [m], yaw [rad]
    goal: tuple[float, float]  # [m]
    goal_room: int
    goal_piece: int | None  # index of the landmark the goal is at (None: a room goal)
    reference_path: np.ndarray  # (K, 2) [m] waypoints, start to goal
    reference_length: float  # [m] geodesic start -> goal

    def to_dict(self) -> dict:
        return {
            "split": self.split,
            "seed": self.seed,
            "house_index": self.house_index,
            "attempt": self.attempt,
            "start": list(self.start),
            "goal": list(self.goal),
            "goal_room": self.goal_room,
            "goal_piece": self.goal_piece,
            "reference_path": np.round(self.reference_path, 4).tolist(),
            "reference_length": self.reference_length,
        }


def house_for_seed(split: str, seed: int) -> int:
    """The house an episode seed uses (the same house for a seed in train and val_seen)."""
    check_split(split)
    return int(np.random.default_rng([_SPLIT_TAG[HOUSE_SPLIT[split]], 7, seed]).integers(N_HOUSES[split]))


def sample_episode(split: str, seed: int, house_index: int | None = None) -> tuple[World, NavEpisode]:
    """The episode of (split, seed): its world and its start, goal and reference path."""
    house_index = house_for_seed(split, seed) if house_index is None else house_index
    world = load_world(split, house_index)
    rng = np.random.default_rng([_SPLIT_TAG[split], seed])
    reasons = []
    for attempt in range(MAX_ATTEMPTS):
        try:
            return world, _draw(world, split, seed, house_index, attempt, rng)
        except SceneError as exc:
            reasons.append(str(exc))
    raise SceneError(
        f"{split} seed {seed}: no valid start and goal in house {house_index} after "
        f"{MAX_ATTEMPTS} draws ({'; '.join(reasons[-3:])})"
    )


def landmark_goal_cells(world: World, piece_index: int) -> np.ndarray:
    """Reachable cells (N, 2) of the piece's room within GOAL_NEAR_PIECE of its footprint."""
    piece = world.house.furniture[piece_index]
    grid = world.grid
    cells = np.argwhere(world.reachable & (world.room_of_cell == piece.room))
    centres = grid.origin + (cells[:, ::-1] + 0.5) * grid.res
    d = footprint_distance(piece, centres)
    return cells[(d >= GOAL_NEAR_PIECE[0]) & (d <= GOAL_NEAR_PIECE[1])]


def footprint_distance(piece, points: np.ndarray) -> np.ndarray:
    """Distance [m] from points (N, 2) to a piece's footprint rectangle (0 inside)."""
    w, d, _ = FURNITURE[piece.type].size
    c, s = np.cos(piece.yaw), np.sin(piece.yaw)
    R = np.array([[c, -s], [s, c]])
    local = (np.atleast_2d(points) - np.array(piece.pos)) @ R
    return np.linalg.norm(np.maximum(np.abs(local) - np.array([w / 2, d / 2]), 0.0), axis=1)


def _draw(world: World, split: str, seed: int, house_index: int, attempt: int, rng) -> NavEpisode:
    house, grid = world.house, world.grid
    landmarks = [p.index for p in house.furniture if FURNITURE[p.type].landmark]
    goal_piece = None
    if landmarks and rng.uniform() < LANDMARK_GOAL_PROB:
        goal_piece = landmarks[int(rng.integers(len(landmarks)))]
        cells = landmark_goal_cells(world, goal_piece)
        goal_room = house.furniture[goal_piece].room
    else:
        goal_room = int(rng.integers(len(house.rooms)))
        room_cells = np.argwhere(world.reachable & (world.room_of_cell == goal_room))
        centre = house.rooms[goal_room].centre
        centres = grid.origin + (room_cells[:, ::-1] + 0.5) * grid.res
        near = np.linalg.norm(centres - centre, axis=1)
        cells = room_cells[near <= np.quantile(near, 0.3)] if len(room_cells) else room_cells
    if len(cells) == 0:
        raise SceneError(f"no reachable goal cell near piece {goal_piece} / in room {goal_room}")
    goal = grid.centre(*cells[int(rng.integers(len(cells)))])
    field = grid.distance_field(goal)
    other_room = rng.uniform() < 0.85
    mask = world.reachable & np.isfinite(field)
    if other_room:
        mask &= world.room_of_cell != goal_room
    starts = np.argwhere(mask)
    if len(starts) == 0:
        raise SceneError("no reachable start cell")
    si, sj = starts[int(rng.integers(len(starts)))]
    start_xy = grid.centre(si, sj)
    length = grid.geodesic(field, start_xy)
    if not MIN_GEODESIC <= length <= MAX_GEODESIC:
        raise SceneError(
            f"geodesic start-goal distance {length:.1f} m outside [{MIN_GEODESIC}, {MAX_GEODESIC}]"
        )
    path = grid.shortest_path(field, start_xy, goal)
    # Both are lengths of feasible routes, so upper bounds of the geodesic; the shorter is the better one.
    length = min(length, float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()))
    yaw = float(rng.uniform(-np.pi, np.pi))
    return NavEpisode(
        split=split,
        seed=int(seed),
        house_index=int(house_index),
        attempt=attempt,
        start=(round(float(start_xy[0]), 4), round(float(start_xy[1]), 4), round(yaw, 6)),
        goal=(round(float(goal[0]), 4), round(float(goal[1]), 4)),
        goal_room=int(goal_room),
        goal_piece=goal_piece,
        reference_path=path,
        reference_length=round(float(length), 4),
    )
