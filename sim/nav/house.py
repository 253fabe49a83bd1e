"""Multi-room houses from a seed: rooms of distinct types, doorways, colours and furniture.

A house is pure data (`House`, JSON-able); `sim/nav/scene.py` builds its MuJoCo model. Generation:
1. A footprint of about `area_per_room` square metres per room, split recursively (binary space
   partition, each cut across the longer side at 35-65 %) into the rooms plus up to two extra cells; the
   extra cells are removed from the boundary while the rest stays connected, so footprints come out as
   rectangles, L, T and U shapes.
2. Rooms that share a wall of at least `DOOR_WIDTH + 2 * DOOR_MARGIN` are neighbours. A random spanning tree
   of the neighbour graph gets doorways, and each remaining neighbour pair one with probability
   `loop_door_prob`, so houses have loops and several routes, not only a corridor of boxes.
3. Room types are drawn without replacement (living room to the largest room, bathroom and laundry to the
   smallest), with floor and wall colours from the type's lists (assets/rooms.py).
4. Furniture from the type's list (assets/furniture.py): wall pieces with their back to a wall, others
   free-standing at least `CENTRE_MARGIN` from the walls; no piece within `DOOR_CLEARANCE` of a doorway.

Frames: world x east, y north, z up, metres; the footprint's lower-left corner at the origin. A room is the
axis-aligned rectangle between wall centre lines; its walls' inner faces are `WALL_HALF` inside it.
A layout that cannot be built (no split fits, a required piece finds no place, the occupancy check of
scene.py finds a room cut off) is retried with the next sub-seed, and the number of attempts is recorded in
`House.attempt`; `SceneError` only when every attempt fails or the request is impossible outright.
"""

from dataclasses import asdict, dataclass, field

import numpy as np

from onevla.assets.furniture import COLOURS, FURNITURE, UNSEEN_COMBOS
from onevla.assets.rooms import ROOM_TYPES, SURFACE_COLOURS
from onevla.errors import ConfigError, SceneError

WALL_HALF = 0.06  # [m] each room's own wall is this thick, inside its rectangle (two back to back: 0.12 m)
WALL_HEIGHT = 2.5  # [m]
DOOR_WIDTH = 1.0  # [m] clear opening between the wall ends
DOOR_HEIGHT = 2.1  # [m]
DOOR_MARGIN = 0.35  # [m] from a doorway to the corner of either room
DOOR_CLEARANCE = 0.9  # [m] kept free of furniture in front of a doorway (both sides)
MIN_ROOM = 2.4  # [m] shortest side of a room
CENTRE_MARGIN = 0.7  # [m] free-standing furniture keeps this much floor to every wall (a passage)
GAP = 0.12  # [m] between two pieces of furniture
PASSAGE = 0.5  # [m] kept between a free-standing piece and any other (the base is 0.35 m wide)
MAX_ROOMS = 8
MIN_ROOMS = 3
MAX_ATTEMPTS = 20  # sub-seeds tried before a house is declared impossible


@dataclass(frozen=True)
class HouseConfig:
    """How houses are drawn."""

    min_rooms: int = MIN_ROOMS  # rooms per house, drawn uniformly in [min_rooms, max_rooms]
    max_rooms: int = MAX_ROOMS
    area_per_room: tuple[float, float] = (12.0, 20.0)  # [m^2] range of the footprint's area per room
    loop_door_prob: float = 0.35  # doorway probability for a neighbour pair beyond the spanning tree
    extra_cells: int = 2  # at most this many partition cells removed to shape the footprint

    def __post_init__(self):
        if not MIN_ROOMS <= self.min_rooms <= self.max_rooms <= MAX_ROOMS:
            raise ConfigError(
                f"rooms per house must satisfy {MIN_ROOMS} <= min_rooms <= max_rooms <= {MAX_ROOMS}; got "
                f"min_rooms={self.min_rooms}, max_rooms={self.max_rooms}"
            )
        lo, hi = self.area_per_room
        if not 0 < lo <= hi:
            raise ConfigError(f"area_per_room must be a range 0 < lo <= hi [m^2]; got {self.area_per_room}")
        if lo < MIN_ROOM**2:
            raise ConfigError(
                f"area_per_room {self.area_per_room} is too small: a room needs at least "
                f"{MIN_ROOM}x{MIN_ROOM} = {MIN_ROOM**2:.2f} m^2"
            )
        if not 0 <= self.loop_door_prob <= 1:
            raise ConfigError(f"loop_door_prob must be in [0, 1]; got {self.loop_door_prob}")
        if self.extra_cells < 0:
            raise ConfigError(f"extra_cells must be >= 0; got {self.extra_cells}")


@dataclass(frozen=True)
class Room:
    index: int
    type: str  # a key of assets.rooms.ROOM_TYPES
    rect: tuple[float, float, float, float]  # [m] x0, y0, x1, y1 (wall centre lines)
    floor: str  # SURFACE_COLOURS name
    wall: str

    @property
    def centre(self) -> np.ndarray:
        x0, y0, x1, y1 = self.rect
        return np.array([(x0 + x1) / 2, (y0 + y1) / 2])

    @property
    def area(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)

    def contains(self, xy, margin: float = 0.0) -> bool:
        x0, y0, x1, y1 = self.rect
        return x0 + margin <= xy[0] <= x1 - margin and y0 + margin <= xy[1] <= y1 - margin


@dataclass(frozen=True)
class Door:
    rooms: tuple[int, int]  # the two room indices
    centre: tuple[float, float]  # [m] on the shared wall's centre line
    axis: int  # 0: the wall runs along x (a door in a horizontal wall), 1: along y

    def normal(self) -> np.ndarray:
        """Unit vector across the doorway (from one room into the other)."""
        return np.array([0.0, 1.0]) if self.axis == 0 else np.array([1.0, 0.0])


@dataclass(frozen=True)
class Piece:
    """One placed piece of furniture."""

    index: int
    type: str  # a key of assets.furniture.FURNITURE
    colour: str  # a COLOURS name ("main" parts)
    room: int
    pos: tuple[float, float]  # [m] footprint centre, world
    yaw: float  # [rad] the piece's +y (its front) points along (-sin yaw, cos yaw)

    def footprint(self) -> np.ndarray:
        """(4, 2) corners of the footprint [m], world."""
        w, d, _ = FURNITURE[self.type].size
        return _rect_corners(np.array(self.pos), w / 2, d / 2, self.yaw)


@dataclass(frozen=True)
class House:
    split: str
    index: int  # house number within its split
    seed: int  # the house seed (from split and index)
    attempt: int  # sub-seed that produced it (attempts before it failed and were retried)
    size: tuple[float, float]  # [m] footprint bounding box (x, y)
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    furniture: tuple[Piece, ...] = field(default=())

    def room_at(self, xy) -> int | None:
        """Index of the room whose rectangle holds `xy` (None outside every room)."""
        for room in self.rooms:
            if room.contains(xy):
                return room.index
        return None

    def doors_of(self, room: int) -> list[Door]:
        return [d for d in self.doors if room in d.rooms]

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "House":
        return House(
            split=d["split"],
            index=int(d["index"]),
            seed=int(d["seed"]),
            attempt=int(d["attempt"]),
            size=tuple(d["size"]),
            rooms=tuple(
                Room(r["index"], r["type"], tuple(r["rect"]), r["floor"], r["wall"]) for r in d["rooms"]
            ),
            doors=tuple(Door(tuple(o["rooms"]), tuple(o["centre"]), int(o["axis"])) for o in d["doors"]),
            furniture=tuple(
                Piece(p["index"], p["type"], p["colour"], p["room"], tuple(p["pos"]), float(p["yaw"]))
                for p in d["furniture"]
            ),
        )


def _rect_corners(centre: np.ndarray, hx: float, hy: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return centre + local @ R.T


# --- generation -------------------------------------------------------------------------------------------
def generate_house(
    split: str,
    index: int,
    seed: int,
    config: HouseConfig = HouseConfig(),
    attempt: int = 0,
    n_rooms: int | None = None,
) -> House:
    """The house of sub-seed `attempt` (one try; a SceneError says why it failed). `n_rooms` fixes the room
    count (else drawn from the config's range)."""
    rng = np.random.default_rng([seed, attempt])
    if n_rooms is None:
        n_rooms = int(rng.integers(config.min_rooms, config.max_rooms + 1))
    if not MIN_ROOMS <= n_rooms <= MAX_ROOMS:
        raise ConfigError(f"n_rooms must be in [{MIN_ROOMS}, {MAX_ROOMS}]; got {n_rooms}")
    extra = int(rng.integers(0, config.extra_cells + 1)) if n_rooms + config.extra_cells <= 10 else 0
    area = n_rooms * rng.uniform(*config.area_per_room)
    aspect = rng.uniform(0.75, 1.33)
    width = round(float(np.sqrt(area * aspect)), 1)
    height = round(float(area / width), 1)
    cells = _partition(rng, (0.0, 0.0, width, height), n_rooms + extra)
    cells = _carve(rng, cells, extra)
    neighbours = _neighbours(cells)
    doors = _doors(rng, cells, neighbours, config.loop_door_prob)
    types = _room_types(rng, cells, split)
    rooms = []
    for i, (rect, kind) in enumerate(zip(cells, types, strict=True)):
        rt = ROOM_TYPES[kind]
        floor = rt.floors[int(rng.integers(len(rt.floors)))]
        wall = rt.walls[int(rng.integers(len(rt.walls)))]
        rooms.append(Room(i, kind, tuple(round(v, 3) for v in rect), floor, wall))
    house = House(split, index, seed, attempt, (width, height), tuple(rooms), tuple(doors))
    furniture = _furnish(rng, house, split)
    return House(split, index, seed, attempt, (width, height), tuple(rooms), tuple(doors), tuple(furniture))


def _partition(rng, rect, n: int) -> list[tuple]:
    """Split `rect` into n cells, each side at least MIN_ROOM (SceneError if it cannot)."""
    cells = [rect]
    while len(cells) < n:
        splittable = [c for c in cells if max(c[2] - c[0], c[3] - c[1]) >= 2 * MIN_ROOM]
        if not splittable:
            x0, y0, x1, y1 = rect
            raise SceneError(
                f"{n} cells of at least {MIN_ROOM} m do not fit a {x1 - x0:.1f} x {y1 - y0:.1f} m footprint "
                "(too many rooms for the area)"
            )
        cell = max(splittable, key=lambda c: (c[2] - c[0]) * (c[3] - c[1]) * rng.uniform(0.8, 1.2))
        cells.remove(cell)
        x0, y0, x1, y1 = cell
        along_x = (x1 - x0) >= (y1 - y0)
        lo, hi = (x0, x1) if along_x else (y0, y1)
        cut_lo, cut_hi = max(lo + MIN_ROOM, lo + 0.35 * (hi - lo)), min(hi - MIN_ROOM, lo + 0.65 * (hi - lo))
        cut = round(float(rng.uniform(cut_lo, max(cut_lo, cut_hi))), 1)
        cut = min(max(cut, lo + MIN_ROOM), hi - MIN_ROOM)
        if along_x:
            cells += [(x0, y0, cut, y1), (cut, y0, x1, y1)]
        else:
            cells += [(x0, y0, x1, cut), (x0, cut, x1, y1)]
    cells.sort(key=lambda c: (c[1], c[0]))
    return cells


def _shared(a, b) -> tuple[int, float, float, float] | None:
    """The wall a and b share: (axis, fixed coordinate, from, to); None if they share less than a door."""
    need = DOOR_WIDTH + 2 * DOOR_MARGIN
    for axis in (0, 1):  # axis 0: a horizontal wall (y fixed), 1: a vertical wall (x fixed)
        lo_i, hi_i = (0, 2) if axis == 0 else (1, 3)  # the coordinates along the wall
        fix_a = (a[1], a[3]) if axis == 0 else (a[0], a[2])
        fix_b = (b[3], b[1]) if axis == 0 else (b[2], b[0])
        for fa, fb in zip(fix_a, fix_b, strict=True):
            if abs(fa - fb) < 1e-6:
                lo, hi = max(a[lo_i], b[lo_i]), min(a[hi_i], b[hi_i])
                if hi - lo >= need:
                    return axis, fa, lo, hi
    return None


def _neighbours(cells) -> dict[tuple[int, int], tuple]:
    return {
        (i, j): s
        for i in range(len(cells))
        for j in range(i + 1, len(cells))
        if (s := _shared(cells[i], cells[j])) is not None
    }


def _connected(n: int, edges) -> bool:
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for a, b in edges:
            for u, v in ((a, b), (b, a)):
                if u == i and v not in seen:
                    seen.add(v)
                    todo.append(v)
    return len(seen) == n


def _carve(rng, cells, extra: int) -> list[tuple]:
    """Remove `extra` cells at the footprint's corners, keeping the rest connected by doorable walls."""
    x_max, y_max = max(c[2] for c in cells), max(c[3] for c in cells)
    for _ in range(extra):
        candidates = []
        for i, c in enumerate(cells):
            on_corner = (c[0] == 0 or c[2] == x_max) and (c[1] == 0 or c[3] == y_max)
            rest = [d for j, d in enumerate(cells) if j != i]
            if on_corner and _connected(len(rest), _neighbours(rest)):
                candidates.append(i)
        if not candidates:
            raise SceneError("no boundary cell can be removed without cutting the footprint in two")
        drop = candidates[int(rng.integers(len(candidates)))]
        cells = [c for j, c in enumerate(cells) if j != drop]
    if not _connected(len(cells), _neighbours(cells)):
        raise SceneError("the partition's cells are not connected by walls long enough for a doorway")
    return cells


def _doors(rng, cells, neighbours: dict, loop_prob: float) -> list[Door]:
    """A random spanning tree of the neighbour graph, plus loop doors."""
    pairs = list(neighbours)
    order = rng.permutation(len(pairs))
    parent = list(range(len(cells)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen = []
    for k in order:
        a, b = pairs[k]
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[ra] = rb
            chosen.append(pairs[k])
        elif rng.uniform() < loop_prob:
            chosen.append(pairs[k])
    doors = []
    for a, b in sorted(chosen):
        axis, fixed, lo, hi = neighbours[(a, b)]
        c = round(float(rng.uniform(lo + DOOR_MARGIN + DOOR_WIDTH / 2, hi - DOOR_MARGIN - DOOR_WIDTH / 2)), 2)
        centre = (c, fixed) if axis == 0 else (fixed, c)
        doors.append(Door((a, b), centre, axis))
    return doors


def _room_types(rng, cells, split: str) -> list[str]:
    """Distinct types; the living room to the largest cell, bathroom and laundry room to the smallest."""
    names = list(ROOM_TYPES)
    weights = np.array([ROOM_TYPES[n].weight for n in names])
    drawn = list(rng.choice(names, size=len(cells), replace=False, p=weights / weights.sum()))
    by_area = sorted(
        range(len(cells)), key=lambda i: (cells[i][2] - cells[i][0]) * (cells[i][3] - cells[i][1])
    )
    out: list[str | None] = [None] * len(cells)
    free = list(by_area)
    for kind, pick in (("living room", -1), ("bathroom", 0), ("laundry room", 0)):
        if kind in drawn:
            out[free.pop(pick)] = kind
            drawn.remove(kind)
    rng.shuffle(drawn)
    for i, kind in zip(free, drawn, strict=True):
        out[i] = str(kind)
    return [str(k) for k in out]


def _colour_for(rng, kind: str, split: str) -> str:
    """A drawn colour: training houses never use the held-out combinations; unseen houses prefer them."""
    options = FURNITURE[kind].colours
    unseen = [c for c in options if (kind, c) in UNSEEN_COMBOS]
    seen = [c for c in options if (kind, c) not in UNSEEN_COMBOS]
    if split == "val_unseen" and unseen and rng.uniform() < 0.6:
        return unseen[int(rng.integers(len(unseen)))]
    return seen[int(rng.integers(len(seen)))]


def _overlaps(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two convex polygons (k, 2) overlap (separating axis test)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for e in edges:
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def _door_zones(house: House, room: Room) -> list[np.ndarray]:
    """Squares in front of each of the room's doorways, kept free of furniture."""
    zones = []
    half = DOOR_WIDTH / 2 + 0.3
    for door in house.doors_of(room.index):
        c = np.array(door.centre)
        zones.append(
            _rect_corners(c, half, DOOR_CLEARANCE, 0.0)
            if door.axis == 0
            else _rect_corners(c, DOOR_CLEARANCE, half, 0.0)
        )
    return zones


def _furnish(rng, house: House, split: str) -> list[Piece]:
    pieces: list[Piece] = []
    for room in house.rooms:
        rt = ROOM_TYPES[room.type]
        k = int(rng.integers(1, 3 + (room.area > 14)))
        optional = [rt.optional[i] for i in rng.permutation(len(rt.optional))[:k]]
        zones = _door_zones(house, room)
        placed: list[np.ndarray] = []
        for kind in (*rt.required, *optional):
            piece = _place(rng, house, room, kind, split, len(pieces), zones, placed)
            if piece is None:
                if kind in rt.required:
                    raise SceneError(f"no place for the {kind} of the {room.type} (room {room.index})")
                continue
            pieces.append(piece)
            placed.append(_grown(piece.footprint(), GAP))
            if kind in ("dining table", "desk"):  # chairs beside it, facing it (not checked against it)
                for chair in _chairs(rng, house, room, piece, split, len(pieces), zones, placed[:-1]):
                    pieces.append(chair)
                    placed.append(_grown(chair.footprint(), GAP))
    return pieces


def _grown(poly: np.ndarray, margin: float) -> np.ndarray:
    c = poly.mean(axis=0)
    d = poly - c
    return c + d + margin * np.sign(d)


def _fits(room: Room, poly: np.ndarray, zones, placed, wall_margin: float) -> bool:
    x0, y0, x1, y1 = room.rect
    inner = WALL_HALF + wall_margin
    if poly[:, 0].min() < x0 + inner - 1e-6 or poly[:, 0].max() > x1 - inner + 1e-6:
        return False
    if poly[:, 1].min() < y0 + inner - 1e-6 or poly[:, 1].max() > y1 - inner + 1e-6:
        return False
    return not any(_overlaps(poly, z) for z in zones) and not any(_overlaps(poly, p) for p in placed)


def _place(rng, house, room, kind, split, index, zones, placed, tries: int = 60) -> Piece | None:
    f = FURNITURE[kind]
    w, d, _ = f.size
    x0, y0, x1, y1 = room.rect
    colour = _colour_for(rng, kind, split)
    for _ in range(tries):
        if f.against_wall:
            side = int(rng.integers(4))  # the wall its back is to: 0 south, 1 east, 2 north, 3 west
            yaw = side * np.pi / 2  # front along (-sin yaw, cos yaw): north for side 0, west for side 1 ...
            off = WALL_HALF + d / 2 + 0.02
            if side == 0:
                pos = (rng.uniform(x0 + w / 2, x1 - w / 2), y0 + off)
            elif side == 1:
                pos = (x1 - off, rng.uniform(y0 + w / 2, y1 - w / 2))
            elif side == 2:
                pos = (rng.uniform(x0 + w / 2, x1 - w / 2), y1 - off)
            else:
                pos = (x0 + off, rng.uniform(y0 + w / 2, y1 - w / 2))
            margin = 0.0
        else:
            yaw = float(rng.integers(4)) * np.pi / 2
            reach = CENTRE_MARGIN + max(w, d) / 2 + WALL_HALF
            if x1 - x0 < 2 * reach or y1 - y0 < 2 * reach:
                return None
            pos = (rng.uniform(x0 + reach, x1 - reach), rng.uniform(y0 + reach, y1 - reach))
            margin = CENTRE_MARGIN
        pos = (round(float(pos[0]), 3), round(float(pos[1]), 3))
        piece = Piece(index, kind, colour, room.index, pos, round(float(yaw), 6))
        # A free-standing piece keeps a passage to the others as well as to the walls.
        poly = piece.footprint() if f.against_wall else _grown(piece.footprint(), PASSAGE)
        if _fits(room, piece.footprint(), zones, [], margin) and not any(_overlaps(poly, p) for p in placed):
            return piece
    return None


def _chairs(rng, house, room, table: Piece, split, index, zones, placed) -> list[Piece]:
    """One to four chairs around a dining table, one at a desk, where they fit."""
    w, d, _ = FURNITURE[table.type].size
    c, s = np.cos(table.yaw), np.sin(table.yaw)
    R = np.array([[c, -s], [s, c]])
    colour = _colour_for(rng, "chair", split)
    if table.type == "desk":
        slots = [((0.0, d / 2 + 0.3), np.pi)]
    else:
        slots = [
            ((sx * w / 4, sy * (d / 2 + 0.3)), 0.0 if sy < 0 else np.pi) for sx in (-1, 1) for sy in (-1, 1)
        ]
        slots = [slots[i] for i in rng.permutation(4)[: int(rng.integers(2, 5))]]
    chairs = []
    for local, turn in slots:
        pos = np.array(table.pos) + R @ np.array(local)
        yaw = float((table.yaw + turn) % (2 * np.pi))
        chair = Piece(
            index + len(chairs),
            "chair",
            colour,
            room.index,
            (round(float(pos[0]), 3), round(float(pos[1]), 3)),
            round(yaw, 6),
        )
        poly = chair.footprint()
        if _fits(room, poly, zones, placed + [_grown(ch.footprint(), GAP) for ch in chairs], 0.3):
            chairs.append(chair)
    return chairs


def colour_rgb(name: str) -> tuple[float, float, float]:
    """rgb of a furniture colour or a surface colour name."""
    return COLOURS[name] if name in COLOURS else SURFACE_COLOURS[name]
