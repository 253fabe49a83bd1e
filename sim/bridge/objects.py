"""Catalogue of the tabletop objects, built from primitives at the sizes of SimplerEnv's Bridge assets.

Every object is a free body whose origin is its reference point for the success rule: the centre of its
bounding box, except the basket, whose reference is a thin plane on its floor (as in SimplerEnv, whose
eggplant target is a plane in the sink). `half_extents` are the half sizes of that reference box in the
object's own frame. Collision geometry is boxes and cylinders (stable when resting); where the real shape
is round, a visual-only capsule or ellipsoid dresses it.

Sizes are the bounding boxes of the models SimplerEnv's Bridge tasks load (ManiSkill2_real2sim
`data/custom/info_bridge_custom_v0.json`): spoon 14 x 3.46 x 2.6 cm (`bridge_spoon_generated_modified`),
towel 10 x 10 x 1 cm (`table_cloth_generated_shorter`), carrot 11.5 x 3.2 x 3.8 cm
(`bridge_carrot_generated_modified`), plate 11 x 11 x 0.6 cm (`bridge_plate_objaverse_larger`), cubes
3 cm, eggplant 7.83 x 3.74 x 3.8 cm, and the basket's reference plane 13 x 8 cm (`dummy_sink_target_plane`).
This is geometry version 2 (`contracts.BRIDGE_GEOMETRY_VERSION`): bump it with any change of a size or
shape here. docs/protocols.md has the table and what still differs.
"""

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np
import trimesh

BOX = mujoco.mjtGeom.mjGEOM_BOX
CYL = mujoco.mjtGeom.mjGEOM_CYLINDER
CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE
ELLIPSOID = mujoco.mjtGeom.mjGEOM_ELLIPSOID
SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE
MESH = mujoco.mjtGeom.mjGEOM_MESH

VISUAL_GROUP = 1  # geoms that are seen but never collide
COLLISION_GROUP = 0


@dataclass(frozen=True)
class Part:
    """One geom of an object: type, MuJoCo size, position in the object frame  [m], role."""

    type: int
    size: tuple[float, float, float]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    collide: bool = True
    colour_key: str = "main"  # which of the object's colours paints it
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mesh: str | None = None  # for MESH parts: a name in MESHES (visual only)
    visible: bool = True  # False: a collision proxy hidden under the visual parts that dress it


@dataclass(frozen=True)
class ObjectType:
    """A kind of object: its parts, mass, reference box and how a top-down gripper takes it."""

    name: str
    parts: tuple[Part, ...]
    mass: float  # [kg]
    half_extents: tuple[float, float, float]  # [m] reference box for the success rule, object frame
    colours: dict[str, tuple[float, float, float, float]]  # colour key -> rgba
    grasp_offset: tuple[float, float] = (0.0, 0.0)  # [m] grasp point in the object frame (x, y)
    grasp_height: float = 0.0  # [m] tool-centre height above the table at grasp
    friction: float = 1.0
    graspable: bool = True

    @property
    def footprint_half(self) -> tuple[float, float]:
        """Half sizes  [m] of the collision geometry's footprint on the table, object frame."""
        hx = hy = 0.0
        for p in self.parts:
            if p.collide:
                sx, sy = (p.size[0], p.size[1]) if p.type == BOX else (p.size[0], p.size[0])
                hx, hy = max(hx, abs(p.pos[0]) + sx), max(hy, abs(p.pos[1]) + sy)
        return hx, hy

    @property
    def rest_height(self) -> float:
        """Height  [m] of the body origin above the table when the object rests on it."""
        return -min(p.pos[2] - _half_z(p) for p in self.parts if p.collide)


def _half_z(p: Part) -> float:
    if p.type == BOX:
        return p.size[2]
    if p.type == CYL:
        return p.size[1]
    if p.type == SPHERE:
        return p.size[0]
    return p.size[2]


@cache
def _carrot_cone() -> trimesh.Trimesh:
    """A tapered carrot, tip toward +x: 10.5 cm long, 3.2 cm across the top, the top 4.75 cm behind the
    centre (the leaves stand behind it) and 3 mm below it (the leaves reach higher than the root)."""
    cone = trimesh.creation.cone(radius=0.016, height=0.105, sections=24)
    cone.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    cone.apply_translation([-0.0475, 0, -0.003])
    return cone


def _segment(p0, p1, axis: str) -> tuple[tuple[float, float, float], tuple[float, ...], float]:
    """Centre, quaternion and half length of a geom whose own `axis` ("x" for a box, "z" for a capsule)
    runs from p0 to p1, points (x, z)  [m] of the object's x-z plane."""
    (x0, z0), (x1, z1) = p0, p1
    # The rotation about y that takes the geom's axis along p1 - p0.
    angle = np.arctan2(z0 - z1, x1 - x0) if axis == "x" else np.arctan2(x1 - x0, z1 - z0)
    quat = (float(np.cos(angle / 2)), 0.0, float(np.sin(angle / 2)), 0.0)
    return ((x0 + x1) / 2, 0.0, (z0 + z1) / 2), quat, float(np.hypot(x1 - x0, z1 - z0) / 2)


def _bar(p0, p1, half_width: float, half_thickness: float) -> Part:
    """A collision box from p0 to p1 (see `_segment`)."""
    pos, quat, half_len = _segment(p0, p1, "x")
    return Part(BOX, (half_len, half_width, half_thickness), pos, quat=quat)


def _stick(p0, p1, radius: float, colour_key: str) -> Part:
    """A visual capsule from p0 to p1 (see `_segment`)."""
    pos, quat, half_len = _segment(p0, p1, "z")
    return Part(CAPSULE, (radius, half_len, 0), pos, collide=False, colour_key=colour_key, quat=quat)


def _spoon_parts() -> tuple[Part, ...]:
    """A spoon as it lies on a table: the bowl flat on it, the handle arched over it from the bowl's neck
    to its tip, which rests on the table too, so the spoon stands on two supports whatever its balance.
    The arch peaks 2.6 cm above the table (SimplerEnv's spoon is 2.6 cm high); its peak is the grasp."""
    bottom, top, t = -0.013, 0.013, 0.0025  # [m] the reference box's floor and top; bar half thickness
    peak = (-0.012, top - t)
    return (
        Part(BOX, (0.022, 0.0165, 0.004), (0.048, 0, bottom + 0.004)),  # bowl (collision)
        Part(ELLIPSOID, (0.022, 0.0173, 0.0045), (0.048, 0, bottom + 0.0045), collide=False),
        _bar((0.028, bottom + 0.006), peak, 0.006, t),  # neck
        _bar(peak, (-0.069, bottom + t), 0.007, t),  # handle, its tip on the table
    )


MESHES = {"carrot_cone": _carrot_cone}  # name -> builder of a watertight visual mesh  [m]

_ORANGE = (0.93, 0.45, 0.1, 1.0)
_BASKET_INNER = (0.065, 0.04)  # [m] inner half sizes of the basket floor: SimplerEnv's 13 x 8 cm plane
_BASKET_WALL = 0.05  # [m] wall height above the floor
_BASKET_FOOT = 0.02  # [m] height of the floor plate's underside above the table
_BASKET_FLOOR = 0.004  # [m] floor half thickness


def _basket_parts() -> tuple[Part, ...]:
    """Four walls standing on the table around a floor plate raised _BASKET_FOOT above it. The plate's centre
    is the body origin; raised, it puts anything inside above the reference and anything on the table beside
    the basket below it, so the `0 < dz` term of the success rule tells them apart."""
    hx, hy, t = *_BASKET_INNER, 0.004
    bottom = -(_BASKET_FOOT + _BASKET_FLOOR)  # the table, relative to the body origin
    h, z = (_BASKET_WALL - bottom) / 2, (_BASKET_WALL + bottom) / 2
    return (
        Part(BOX, (hx, hy, _BASKET_FLOOR)),
        Part(BOX, (t, hy + 2 * t, h), (hx + t, 0, z)),
        Part(BOX, (t, hy + 2 * t, h), (-hx - t, 0, z)),
        Part(BOX, (hx, t, h), (0, hy + t, z)),
        Part(BOX, (hx, t, h), (0, -hy - t, z)),
    )


OBJECTS: dict[str, ObjectType] = {
    o.name: o
    for o in (
        ObjectType(
            "spoon",
            parts=_spoon_parts(),
            mass=0.03,
            half_extents=(0.07, 0.0173, 0.013),
            colours={"main": (0.75, 0.75, 0.78, 1.0)},
            grasp_offset=(-0.012, 0.0),  # the arch's peak
            grasp_height=0.021,
        ),
        ObjectType(
            "towel",
            parts=(Part(BOX, (0.05, 0.05, 0.005)),),
            mass=0.05,
            half_extents=(0.05, 0.05, 0.005),
            colours={"main": (0.2, 0.35, 0.75, 1.0)},
            friction=1.2,
            graspable=False,
        ),
        ObjectType(
            "carrot",
            parts=(
                Part(BOX, (0.05, 0.016, 0.016), (0.0025, 0, -0.003), visible=False),
                Part(MESH, (0, 0, 0), collide=False, mesh="carrot_cone"),
                _stick((-0.048, -0.001), (-0.0525, 0.0135), 0.0052, "leaves"),  # up to 3.8 cm above the table
            ),
            mass=0.04,
            half_extents=(0.0575, 0.016, 0.019),
            colours={"main": _ORANGE, "leaves": (0.2, 0.6, 0.2, 1)},
            grasp_height=0.019,
        ),
        ObjectType(
            "plate",
            parts=(Part(CYL, (0.055, 0.003, 0)),),
            mass=0.25,
            half_extents=(0.055, 0.055, 0.003),
            colours={"main": (0.95, 0.95, 0.92, 1.0)},
            graspable=False,
        ),
        ObjectType(
            "green_cube",
            parts=(Part(BOX, (0.015, 0.015, 0.015)),),
            mass=0.03,
            half_extents=(0.015, 0.015, 0.015),
            colours={"main": (0.15, 0.7, 0.2, 1.0)},
            grasp_height=0.02,
        ),
        ObjectType(
            "yellow_cube",
            parts=(Part(BOX, (0.015, 0.015, 0.015)),),
            mass=0.03,
            half_extents=(0.015, 0.015, 0.015),
            colours={"main": (0.95, 0.85, 0.1, 1.0)},
            grasp_height=0.02,
        ),
        ObjectType(
            "eggplant",
            parts=(
                Part(BOX, (0.03, 0.016, 0.019), visible=False),
                Part(ELLIPSOID, (0.0375, 0.0187, 0.019), collide=False),
                Part(
                    CYL,
                    (0.006, 0.0025, 0),
                    (-0.0365, 0, 0.002),
                    collide=False,
                    colour_key="stem",
                    quat=(0.7071068, 0, 0.7071068, 0),
                ),
            ),
            mass=0.05,
            half_extents=(0.039, 0.0187, 0.019),
            colours={"main": (0.35, 0.1, 0.4, 1.0), "stem": (0.25, 0.45, 0.15, 1.0)},
            grasp_height=0.02,
        ),
        ObjectType(
            "basket",
            parts=_basket_parts(),
            mass=0.2,
            half_extents=(*_BASKET_INNER, _BASKET_FLOOR),
            colours={"main": (0.85, 0.7, 0.3, 1.0)},
            graspable=False,
        ),
        # Distractors: never the source or target of a task.
        ObjectType(
            "red_can",
            parts=(Part(CYL, (0.025, 0.035, 0)),),
            mass=0.1,
            half_extents=(0.025, 0.025, 0.035),
            colours={"main": (0.8, 0.1, 0.1, 1.0)},
        ),
        ObjectType(
            "blue_block",
            parts=(Part(BOX, (0.02, 0.02, 0.02)),),
            mass=0.04,
            half_extents=(0.02, 0.02, 0.02),
            colours={"main": (0.1, 0.25, 0.8, 1.0)},
        ),
        ObjectType(
            "white_cup",
            parts=(Part(CYL, (0.03, 0.03, 0)),),
            mass=0.08,
            half_extents=(0.03, 0.03, 0.03),
            colours={"main": (0.92, 0.92, 0.92, 1.0)},
        ),
    )
}
DISTRACTORS = ("red_can", "blue_block", "white_cup")


def add_object(spec: mujoco.MjSpec, obj: ObjectType, body_name: str) -> mujoco.MjsBody:
    """Add a free body for `obj` to the world; its geoms are named `{body_name}/{i}`."""
    body = spec.worldbody.add_body(name=body_name)
    body.add_freejoint(name=f"{body_name}/free")
    mass_each = obj.mass / sum(p.collide for p in obj.parts)
    for i, p in enumerate(obj.parts):
        if p.mesh is not None and spec.mesh(p.mesh) is None:
            mesh = MESHES[p.mesh]()
            spec.add_mesh(
                name=p.mesh, uservert=mesh.vertices.ravel().tolist(), userface=mesh.faces.ravel().tolist()
            )
        g = body.add_geom(
            name=f"{body_name}/{i}",
            type=p.type,
            size=list(p.size),
            pos=list(p.pos),
            quat=list(p.quat),
            rgba=[*obj.colours[p.colour_key][:3], obj.colours[p.colour_key][3] if p.visible else 0.0],
        )
        if p.mesh is not None:
            g.meshname = p.mesh
        if p.collide:
            g.mass = mass_each
            g.friction = [obj.friction, 0.01, 0.001]
            g.condim = 4
            g.group = COLLISION_GROUP
        else:
            g.contype = g.conaffinity = 0
            g.mass = 0.0
            g.density = 0.0
            g.group = VISUAL_GROUP
    return body
