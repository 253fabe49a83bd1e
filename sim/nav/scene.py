"""The MuJoCo model of a house with the base in it (compiled once per house; episodes only move the base).

Collision geometry is what the robot meets: each room's four walls (split at doorways, with a lintel above
each), and one box per piece of furniture over its footprint and height (the visible parts dress it, in
render group 1, never colliding). Floors and ceilings are visual only; one floor plane carries the wheels.
The occupancy grid (navgrid.py) is rasterised from the compiled model's collision geoms, not from the
`House` description, so it is what MuJoCo collides with.
"""

import mujoco
import numpy as np

from onevla.assets.furniture import COLOURS, FURNITURE
from onevla.sim.nav.house import DOOR_HEIGHT, DOOR_WIDTH, WALL_HALF, WALL_HEIGHT, House, colour_rgb
from onevla.sim.robots.diffdrive import add_base

PHYSICS_DT = 0.005  # [s] 200 Hz: a rolling base with soft contacts is stable and accurate at this step
VISUAL_GROUP = 1  # rendered, never colliding
# Ceilings: the egocentric camera draws them (NavEnv enables the group), MuJoCo's default views and the
# meshcat export (groups < 3) leave them out, so a house can be looked at from above.
CEILING_GROUP = 3
COLLISION_GROUP = 4  # colliding, never rendered
WALL_FRICTION = (0.1, 0.005, 0.0001)  # low, so the base slides along a wall it meets at an angle
_SHAPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
}


def _rgba(name: str) -> list[float]:
    return [*colour_rgb(name), 1.0]


def build_spec(house: House) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = f"house_{house.split}_{house.index}"
    spec.compiler.degree = False
    spec.option.timestep = PHYSICS_DT
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # Software GL: shadows and multisampling are 40x the cost of a frame.
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 640
    spec.visual.map.znear = 0.01  # fraction of the model extent: near plane a few cm from the camera

    world = spec.worldbody
    w, h = house.size
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[w + 2, h + 2, 0.1],
        pos=[w / 2, h / 2, 0],
        rgba=[0.3, 0.3, 0.3, 1],
        friction=[1.0, 0.005, 0.0001],
    )
    world.add_light(
        name="sun",
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[w / 2, h / 2, 10],
        dir=[0.3, 0.2, -1],
        diffuse=[0.4, 0.4, 0.4],
        specular=[0, 0, 0],
        castshadow=False,
    )
    for room in house.rooms:
        _add_room(world, house, room)
    for piece in house.furniture:
        _add_piece(world, piece)
    add_base(spec)
    return spec


def _box(parent, name: str | None, centre, half, rgba, collide: bool, group: int = 0) -> None:
    kwargs = {"name": name} if name else {}
    parent.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(half),
        pos=list(centre),
        rgba=rgba,
        contype=int(collide),
        conaffinity=int(collide),
        group=group,
        friction=list(WALL_FRICTION),
        **kwargs,
    )


def _add_room(world, house: House, room) -> None:
    i = room.index
    x0, y0, x1, y1 = room.rect
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    _box(
        world,
        f"room{i}/floor",
        (cx, cy, 0.001),
        ((x1 - x0) / 2, (y1 - y0) / 2, 0.001),
        _rgba(room.floor),
        collide=False,
        group=VISUAL_GROUP,
    )
    _box(
        world,
        f"room{i}/ceiling",
        (cx, cy, WALL_HEIGHT + 0.01),
        ((x1 - x0) / 2, (y1 - y0) / 2, 0.01),
        [0.95, 0.95, 0.93, 1],
        collide=False,
        group=CEILING_GROUP,
    )
    rgba = _rgba(room.wall)
    # Each side: (axis along which it runs, fixed coordinate of its inner half, from, to).
    sides = [
        (0, y0 + WALL_HALF / 2, y0),
        (0, y1 - WALL_HALF / 2, y1),
        (1, x0 + WALL_HALF / 2, x0),
        (1, x1 - WALL_HALF / 2, x1),
    ]
    k = 0
    for axis, fixed, line in sides:
        lo, hi = (x0, x1) if axis == 0 else (y0, y1)
        gaps = sorted(
            (d.centre[0] if axis == 0 else d.centre[1])
            for d in house.doors_of(i)
            if d.axis == axis and abs((d.centre[1] if axis == 0 else d.centre[0]) - line) < 1e-6
        )
        cuts = [lo]
        for g in gaps:
            cuts += [g - DOOR_WIDTH / 2, g + DOOR_WIDTH / 2]
        cuts.append(hi)
        for a, b in zip(cuts[::2], cuts[1::2], strict=True):  # wall pieces between the doorways
            if b - a > 1e-6:
                _wall(world, f"room{i}/wall{k}", axis, fixed, a, b, 0.0, WALL_HEIGHT, rgba)
                k += 1
        for g in gaps:  # lintels above the doorways
            _wall(
                world,
                f"room{i}/wall{k}",
                axis,
                fixed,
                g - DOOR_WIDTH / 2,
                g + DOOR_WIDTH / 2,
                DOOR_HEIGHT,
                WALL_HEIGHT,
                rgba,
            )
            k += 1


def _wall(world, name, axis, fixed, a, b, z0, z1, rgba) -> None:
    mid, half_len = (a + b) / 2, (b - a) / 2
    centre = (mid, fixed, (z0 + z1) / 2) if axis == 0 else (fixed, mid, (z0 + z1) / 2)
    half = (half_len, WALL_HALF / 2, (z1 - z0) / 2) if axis == 0 else (WALL_HALF / 2, half_len, (z1 - z0) / 2)
    _box(world, name, centre, half, rgba, collide=True)


def _add_piece(world, piece) -> None:
    f = FURNITURE[piece.type]
    body = world.add_body(
        name=f"furn{piece.index}",
        pos=[*piece.pos, 0.0],
        quat=[np.cos(piece.yaw / 2), 0, 0, np.sin(piece.yaw / 2)],
    )
    w, d, h = f.size
    _box(
        body,
        f"furn{piece.index}/collision",
        (0, 0, h / 2),
        (w / 2, d / 2, h / 2),
        [1, 0, 1, 0.3],
        collide=True,
        group=COLLISION_GROUP,
    )
    for shape, size, pos, colour in f.parts:
        rgba = [*COLOURS[piece.colour if colour == "main" else colour], 1.0]
        body.add_geom(
            type=_SHAPES[shape],
            size=list(size),
            pos=list(pos),
            rgba=rgba,
            contype=0,
            conaffinity=0,
            group=VISUAL_GROUP,
        )
