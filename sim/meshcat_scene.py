"""MuJoCo -> meshcat: one place that turns a compiled MjModel into meshcat geometry and MjData into poses.

Every visible geom (rgba alpha > 0, group < 3) becomes one meshcat node `/meshcat/onevla/geoms/<name>`:
its geometry is sent once (`set_object`), then each frame only the node's rigid pose changes (a
`set_transform` on the live server, a keyframe of a `set_animation` in an exported page). The node's pose
is MuJoCo's `T_world_geom` (`data.geom_xpos`, `data.geom_xmat`); the fixed per-type correction
`T_geom_object` lives in the meshcat object's own matrix, because meshcat's animation tracks carry only a
position and a quaternion, never a scale. So meshcat's object lands at `T_world_geom @ T_geom_object`.

meshcat conventions that the corrections absorb (DESIGN.md 4): box sizes are full lengths (MuJoCo gives half
sizes); three.js cylinders run along their Y axis (MuJoCo's along Z: rotate +90 deg about X); a matrix is
sent column-major (three.js `Matrix4.fromArray`); a quaternion is (x, y, z, w) in three.js (MuJoCo's is w
first). meshcat has no plane (a large thin box whose top face is the plane), no capsule (a trimesh capsule
mesh) and no ellipsoid (a unit sphere scaled by the object matrix). Meshes use the compiled vertices,
which MuJoCo has already recentred on the mesh's inertial frame, so they sit in the geom frame as they are.

The scene root `/meshcat/onevla` is translated by `-center` so that meshcat's orbit camera, which turns
around the origin, turns around the scene's centre; every pose below is in MuJoCo's world frame, the frame
of that root.

`export_html` writes a self-contained page (meshcat's viewer JS inlined, the lowered commands msgpack-encoded
and embedded as base64, replayed synchronously by the page's own script): no server, no network. Open it
with `#t=SECONDS` (or `?t=SECONDS`) to pause the animation at that time.

Navigation episodes (`export_episode` and `LiveScene(..., navigation=...)` with a `NavigationView`) are
drawn differently, because a house seen from the usual oblique camera shows walls and little else:
- the camera looks at the house from above (tilted TOP_VIEW_TILT from the vertical, towards +y), framed
  on the house's floor rectangle; the ceilings are in render group 3, so they are not drawn;
- the reference path (green band), the path the base took (orange band, its base-frame origin per frame),
  the start (white disc) and the goal (red disc, with a translucent disc of the success radius) lie flat
  just above the floor, as triangle meshes under `/meshcat/onevla/paths`; only geoms of bodies that can
  move (the base and its wheels) are animated, the house's geoms get one `set_transform` each;
- the egocentric camera of each frame (rendered from the stored state with the env's own scene options,
  ceilings included) is shown beside the 3-D scene. In an exported page it is a DOM panel to the right of
  the meshcat pane: the frames are embedded as base64 JPEG lines (`<script id="onevla-ego-frames">`) and
  the page's script shows frame `round(animator.time * fps)`, so the panel follows play, pause, the time
  slider and `#t=`. meshcat has no 2-D overlay, so on the live server the panel is a flat textured plane
  beside the house (a PNG of the frame with the instruction under it), re-sent each frame, and the
  orange path grows frame by frame.
"""

import base64
import html
import itertools
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from onevla.errors import SceneError

ROOT_PATH = "/meshcat/onevla"  # every node we create lives below it
GEOMS_PATH = ROOT_PATH + "/geoms"
INSTRUCTION_PATH = ROOT_PATH + "/instruction"
CAMERA_PATH = "/Cameras/default/rotated/<object>"  # meshcat's orbiting camera
MAX_GROUP = 3  # geoms in group >= 3 (collision-only by convention) are not drawn
PLANE_THICKNESS = 0.002  # [m] a MuJoCo plane is drawn as a box this thick below its surface
INFINITE_PLANE_HALF = 5.0  # [m] half size of the box drawn for an infinite plane (MuJoCo size 0)
CAPSULE_COUNT = (16, 16)  # trimesh capsule resolution (longitude, latitude)

_G = mujoco.mjtGeom
# As ints: a numpy int from model.geom_type is not found in a set of mjtGeom members.
_SUPPORTED = {
    int(g)
    for g in (
        _G.mjGEOM_PLANE,
        _G.mjGEOM_BOX,
        _G.mjGEOM_SPHERE,
        _G.mjGEOM_CAPSULE,
        _G.mjGEOM_CYLINDER,
        _G.mjGEOM_ELLIPSOID,
        _G.mjGEOM_MESH,
    )
}


# --- geometry: what each geom looks like in meshcat --------------------------------------------------------
def visible_geoms(model: mujoco.MjModel) -> list[int]:
    """Ids of the geoms we draw: alpha > 0, group < MAX_GROUP, a supported type (not hfield / sdf)."""
    return [
        i
        for i in range(model.ngeom)
        if model.geom_rgba[i, 3] > 0
        and model.geom_group[i] < MAX_GROUP
        and int(model.geom_type[i]) in _SUPPORTED
    ]


def geom_path(model: mujoco.MjModel, geom_id: int) -> str:
    """The meshcat path of a geom: its id (unique) and its name with '/' made safe (meshcat splits on it)."""
    name = model.geom(geom_id).name.replace("/", "_")
    return f"{GEOMS_PATH}/g{geom_id:03d}" + (f"_{name}" if name else "")


def geom_correction(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """`T_geom_object`  (4, 4): where meshcat's object sits in the MuJoCo geom frame."""
    T = np.eye(4)
    kind, size = _G(int(model.geom_type[geom_id])), model.geom_size[geom_id]
    if kind == _G.mjGEOM_PLANE:
        T[2, 3] = -PLANE_THICKNESS / 2  # the box's top face is the plane
    elif kind == _G.mjGEOM_CYLINDER:
        T[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # +90 deg about X: three.js Y -> MuJoCo Z
    elif kind == _G.mjGEOM_ELLIPSOID:
        T[:3, :3] = np.diag(size[:3])  # a unit sphere scaled to the semi-axes
    return T


def _geometry(model: mujoco.MjModel, geom_id: int):
    """The meshcat geometry of a geom, in the object's own frame (before `geom_correction`)."""
    import meshcat.geometry as mg

    kind, size = _G(int(model.geom_type[geom_id])), model.geom_size[geom_id]
    if kind == _G.mjGEOM_PLANE:
        half = [s if s > 0 else INFINITE_PLANE_HALF for s in size[:2]]
        return mg.Box([2 * half[0], 2 * half[1], PLANE_THICKNESS])
    if kind == _G.mjGEOM_BOX:
        return mg.Box(list(2 * size[:3]))  # meshcat: full lengths
    if kind == _G.mjGEOM_SPHERE:
        return mg.Sphere(float(size[0]))
    if kind == _G.mjGEOM_ELLIPSOID:
        return mg.Sphere(1.0)
    if kind == _G.mjGEOM_CYLINDER:
        return mg.Cylinder(height=float(2 * size[1]), radius=float(size[0]))
    if kind == _G.mjGEOM_CAPSULE:
        import trimesh

        capsule = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=list(CAPSULE_COUNT))
        return mg.TriangularMeshGeometry(capsule.vertices, capsule.faces)  # trimesh's runs along Z too
    if kind == _G.mjGEOM_MESH:
        mesh = model.geom_dataid[geom_id]
        v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        return mg.TriangularMeshGeometry(model.mesh_vert[v0 : v0 + nv], model.mesh_face[f0 : f0 + nf])
    raise SceneError(f"geom {model.geom(geom_id).name!r}: type {_G(kind).name} has no meshcat shape")


def _matrix_js(T: np.ndarray) -> list[float]:
    """A 4x4 matrix as three.js's `Matrix4.fromArray` reads it: column-major."""
    return [float(x) for x in np.asarray(T, dtype=float).T.flatten()]


def set_object_command(model: mujoco.MjModel, geom_id: int) -> dict:
    """The lowered meshcat `set_object` for one geom: geometry, colour and the correction matrix."""
    import meshcat.geometry as mg

    r, g, b, a = (float(c) for c in model.geom_rgba[geom_id])
    color = (round(r * 255) << 16) | (round(g * 255) << 8) | round(b * 255)
    material = mg.MeshPhongMaterial(color=color, opacity=a, transparent=a < 1)
    obj = mg.Mesh(_geometry(model, geom_id), material).lower()
    obj["object"]["matrix"] = _matrix_js(geom_correction(model, geom_id))
    return {"type": "set_object", "path": geom_path(model, geom_id), "object": obj}


def _text_command(text: str, center: np.ndarray, extent: float) -> dict:
    """A billboard above the scene with `text` drawn on it (meshcat's `_text` canvas texture)."""
    import meshcat.geometry as mg

    texture = mg.GenericTexture({"type": "_text", "text": text, "font_size": 40, "font_face": "sans-serif"})
    material = mg.MeshBasicMaterial(map=texture, transparent=True, side=2)
    width = 0.6 * extent  # [m]
    obj = mg.Mesh(mg.Box([width, 1e-4, width]), material).lower()  # a thin square in the XZ plane
    T = np.eye(4)
    T[:3, 3] = np.asarray(center, dtype=float) + np.array([0.0, 0.0, 0.45 * extent])  # above the centre
    obj["object"]["matrix"] = _matrix_js(T)
    return {"type": "set_object", "path": INSTRUCTION_PATH, "object": obj}


def _view_center(model: mujoco.MjModel, center) -> np.ndarray:
    return np.asarray(model.stat.center if center is None else center, dtype=float)


def scene_commands(
    model: mujoco.MjModel, instruction: str = "", center=None, camera_offset=None, camera_fovy=None
) -> list[dict]:
    """Everything that is sent once: the root offset, the camera, every visible geom's `set_object`, and
    the instruction billboard. `center`  [m] world point the camera orbits (default `model.stat.center`);
    `camera_offset`  (3,) [m] world-frame position of the camera relative to `center` (default: an oblique
    view from -x, -y and above, scaled by the model's extent); `camera_fovy`  [deg] its vertical field of
    view (default: meshcat's, 75)."""
    center = _view_center(model, center)
    extent = float(model.stat.extent)
    T_root = np.eye(4)
    T_root[:3, 3] = -center
    # The camera node is Y-up (meshcat rotates it +90 deg about X): world offset (x, y, z) -> (x, z, -y).
    if camera_offset is None:
        offset_world = np.array([-0.3, -0.45, 0.35]) * extent
    else:
        offset_world = np.asarray(camera_offset, dtype=float)
    camera_position = [offset_world[0], offset_world[2], -offset_world[1]]
    commands: list[dict] = [
        {"type": "set_property", "path": "/Grid", "property": "visible", "value": False},
        {"type": "set_property", "path": "/Axes", "property": "visible", "value": False},
        {"type": "set_transform", "path": ROOT_PATH, "matrix": _matrix_js(T_root)},
        {
            "type": "set_property",
            "path": CAMERA_PATH,
            "property": "position",
            "value": [float(x) for x in camera_position],
        },
    ]
    if camera_fovy is not None:
        commands.append(
            {"type": "set_property", "path": CAMERA_PATH, "property": "fov", "value": float(camera_fovy)}
        )
    commands += [set_object_command(model, i) for i in visible_geoms(model)]
    if instruction:
        commands.append(_text_command(instruction, center, extent))
    return commands


# --- poses: where each geom is ----------------------------------------------------------------------------
def geom_pose(model: mujoco.MjModel, data: mujoco.MjData, geom_id: int) -> np.ndarray:
    """`T_world_geom`  (4, 4) from `data.geom_xpos` / `geom_xmat`; a non-finite pose is a SceneError."""
    T = np.eye(4)
    T[:3, :3] = data.geom_xmat[geom_id].reshape(3, 3)
    T[:3, 3] = data.geom_xpos[geom_id]
    if not np.all(np.isfinite(T)):
        raise SceneError(
            f"geom {geom_id} ({model.geom(geom_id).name or 'unnamed'}) has a non-finite pose {T[:3, 3]}; "
            "nothing was sent or written (the simulation diverged?)"
        )
    return T


def meshcat_world_transform(model: mujoco.MjModel, data: mujoco.MjData, geom_id: int) -> np.ndarray:
    """`T_world_object`  (4, 4): the transform meshcat's object for this geom gets (pose x correction)."""
    return geom_pose(model, data, geom_id) @ geom_correction(model, geom_id)


def frame_poses(model: mujoco.MjModel, data: mujoco.MjData, geom_ids: list[int] | None = None) -> np.ndarray:
    """`T_world_geom` of every drawn geom for the current data.  (G, 4, 4)"""
    ids = visible_geoms(model) if geom_ids is None else geom_ids
    return np.stack([geom_pose(model, data, i) for i in ids]) if ids else np.zeros((0, 4, 4))


def _check_states(model: mujoco.MjModel, states) -> np.ndarray:
    """`states` as (T, n) float64 full-physics states of `model`; another shape is a SceneError."""
    states = np.asarray(states, dtype=np.float64)
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if states.ndim != 2 or states.shape[1] != size:
        raise SceneError(f"states must be (T, {size}) full-physics states; got {states.shape}")
    return states


def _set_state(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    """Restore one full-physics state into `data` and recompute its kinematics (geom poses, cameras)."""
    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, data)


def poses_from_states(model: mujoco.MjModel, states: np.ndarray) -> np.ndarray:
    """Geom poses of each stored full-physics state (`mj_getState(..., mjSTATE_FULLPHYSICS)`).
    (T, G, 4, 4)"""
    states = _check_states(model, states)
    data = mujoco.MjData(model)
    ids = visible_geoms(model)
    out = []
    for state in states:
        _set_state(model, data, state)
        out.append(frame_poses(model, data, ids))
    return np.stack(out) if out else np.zeros((0, len(ids), 4, 4))


def moving_geoms(model: mujoco.MjModel, geom_ids: list[int]) -> np.ndarray:
    """Which of `geom_ids` can move: their body is not welded to the world, or is a mocap body.  (G,) bool"""
    bodies = model.geom_bodyid[geom_ids]
    return (model.body_weldid[bodies] != 0) | (model.body_mocapid[bodies] >= 0)


def _quat_js(R: np.ndarray) -> list[float]:
    """A rotation as three.js's quaternion (x, y, z, w); MuJoCo's `mju_mat2Quat` gives w first."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).flatten())
    return [float(q[1]), float(q[2]), float(q[3]), float(q[0])]


def _check_poses(model: mujoco.MjModel, poses: np.ndarray, geom_ids: list[int]) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 4 or poses.shape[1:] != (len(geom_ids), 4, 4):
        raise SceneError(f"poses must be (T, {len(geom_ids)}, 4, 4) (one per drawn geom); got {poses.shape}")
    bad = ~np.isfinite(poses).all(axis=(2, 3))  # (T, G)
    if bad.any():
        t, g = np.argwhere(bad)[0]
        raise SceneError(
            f"frame {t}: geom {geom_ids[g]} ({model.geom(geom_ids[g]).name or 'unnamed'}) has a non-finite "
            "pose; nothing was written"
        )
    return poses


def animation_command(
    model: mujoco.MjModel, poses: np.ndarray, fps: float, play: bool = True, moving_only: bool = False
) -> dict:
    """The lowered meshcat `set_animation`: one keyframe per frame of every drawn geom's pose.

    `poses`  (T, G, 4, 4) `T_world_geom` for `visible_geoms(model)`; keyframe times are frame numbers and
    the clip's `fps`  [Hz] turns them into seconds (three.js `AnimationClip.parse`). `moving_only`: animate
    only the geoms that can move (`moving_geoms`); the others then need `still_commands`."""
    from meshcat.animation import AnimationClip

    ids = visible_geoms(model)
    poses = _check_poses(model, poses, ids)
    animated = moving_geoms(model, ids) if moving_only else np.ones(len(ids), dtype=bool)
    animations = []
    for g, geom_id in enumerate(ids):
        if not animated[g]:
            continue
        clip = AnimationClip(fps=fps)
        for t, T in enumerate(poses[:, g]):
            clip.set_property(t, "position", "vector3", [float(x) for x in T[:3, 3]])
            clip.set_property(t, "quaternion", "quaternion", _quat_js(T[:3, :3]))
        animations.append({"path": geom_path(model, geom_id), "clip": clip.lower()})
    return {
        "type": "set_animation",
        "path": "",
        "animations": animations,
        "options": {"play": play, "repetitions": 1},
    }


def still_commands(model: mujoco.MjModel, poses: np.ndarray) -> list[dict]:
    """A `set_transform` to its first-frame pose for each drawn geom that cannot move (`moving_geoms`): what
    places them when `animation_command(..., moving_only=True)` leaves them out.  `poses`  (T, G, 4, 4)"""
    ids = visible_geoms(model)
    poses = _check_poses(model, poses, ids)
    still = ~moving_geoms(model, ids)
    return [
        {"type": "set_transform", "path": geom_path(model, i), "matrix": _matrix_js(poses[0, g])}
        for g, i in enumerate(ids)
        if still[g]
    ]


# --- navigation: the house from above, the paths, the egocentric camera -----------------------------------
PATHS_PATH = ROOT_PATH + "/paths"
REFERENCE_PATH = PATHS_PATH + "/reference"  # the episode's reference path
TAKEN_PATH = PATHS_PATH + "/taken"  # the path the base took
START_PATH = PATHS_PATH + "/start"
GOAL_PATH = PATHS_PATH + "/goal"
SUCCESS_AREA_PATH = PATHS_PATH + "/success_radius"
EGO_PANEL_PATH = ROOT_PATH + "/ego_panel"  # live server only: the egocentric frame on a plane
REFERENCE_COLOR = 0x1F9E3A  # green
TAKEN_COLOR = 0xFF7F0E  # orange
GOAL_COLOR = 0xD62728  # red
START_COLOR = 0xFFFFFF
REFERENCE_HALF_WIDTH = 0.08  # [m] half width of the reference band
TAKEN_HALF_WIDTH = 0.05  # [m] narrower, drawn over the reference band
# [m] heights above the floor of the flat drawings: a higher one is drawn over a lower one.
SUCCESS_AREA_Z, REFERENCE_Z, TAKEN_Z, MARKER_Z = 0.01, 0.02, 0.04, 0.05
MARKER_RADIUS = 0.18  # [m] start and goal discs
DISC_SIDES = 24  # polygon sides of a drawn disc
EGO_FRAME_SIZE = 160  # [px] egocentric frames of a navigation page (square)
EGO_JPEG_QUALITY = 85  # the embedded frames' JPEG quality (about 7 kB a frame at 160 px)
# The top view: a narrower field of view than meshcat's default 75 deg, from further away, so that the
# walls lean out less towards the edges of the picture.
TOP_VIEW_FOVY = 40.0  # [deg] vertical field of view
TOP_VIEW_TILT = 15.0  # [deg] the view leans this far from the vertical (seen from -y) to show the walls
TOP_VIEW_MARGIN = 1.08  # the house's top outline fills 1 / TOP_VIEW_MARGIN of the view's height
LIVE_PANEL_FRACTION = 0.6  # live server: the egocentric plane's side, as a fraction of the house's larger one
LIVE_PANEL_GAP = 0.5  # [m] between the house and the live egocentric plane
LIVE_VIEW_ASPECT = 1.6  # live server: the width / height of the browser window the top view is framed for
PANEL_PX = 320  # [px] width of the live egocentric plane's picture
PANEL_ASPECT = 1.5  # its height / width: the frame (square) on top, the caption and instruction under it
PANEL_FONT_PX = 15  # [px] the picture's text


@dataclass(frozen=True)
class NavigationView:
    """What a navigation page draws besides the geoms, all in the world frame."""

    reference_xy: np.ndarray  # (K, 2) [m] the episode's reference path, start to goal
    goal_xy: np.ndarray  # (2,) [m]
    success_radius: float  # [m] an episode ending this close to the goal succeeds
    house_size: tuple[float, float]  # [m] the house's floor spans [0, w] x [0, h]
    house_height: float  # [m] its walls' height: the view from above frames their tops
    base_body: int  # body id of the base: its origin, per frame, is the path taken
    ego_camera: str  # camera name of the egocentric view


def navigation_view(env) -> NavigationView | None:
    """The navigation drawing of a reset navigation env (its episode's reference path and goal, its house),
    read from what the env exposes (`layout.episode`, `world.house`, `config`); None for any other env."""
    from onevla.sim import contracts as C

    base = env.unwrapped
    if getattr(base, "task_type", None) != C.TASK_NAVI:
        return None
    if base.layout is None:
        raise SceneError("the navigation env has no episode yet: reset it before drawing it")
    from onevla.sim.nav.base_robot import BASE_BODY
    from onevla.sim.nav.house import WALL_HEIGHT

    episode = base.layout.episode
    w, h = base.world.house.size
    return NavigationView(
        reference_xy=np.asarray(episode.reference_path, dtype=float).reshape(-1, 2),
        goal_xy=np.asarray(episode.goal, dtype=float),
        success_radius=float(base.config.success_radius),
        house_size=(float(w), float(h)),
        house_height=float(WALL_HEIGHT),
        base_body=int(base.model.body(BASE_BODY).id),
        ego_camera=C.CAM_EGO,
    )


def top_view(x_range, y_range, top_z: float, aspect: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """`center`  (3,) [m] and `camera_offset`  (3,) [m] (see `scene_commands`) of a TOP_VIEW_FOVY view
    from above that frames the box `x_range` x `y_range` x [0, `top_z`]  [m] in a pane `aspect` (width /
    height) wide: its top face, the nearest to the camera, fits with a margin."""
    (x0, x1), (y0, y1) = x_range, y_range
    center = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    half_height = max((y1 - y0) / 2, (x1 - x0) / 2 / aspect) * TOP_VIEW_MARGIN  # [m] to fit vertically
    distance = half_height / np.tan(np.radians(TOP_VIEW_FOVY / 2)) + top_z  # [m] from the centre
    tilt = np.radians(TOP_VIEW_TILT)
    return center, distance * np.array([0.0, -np.sin(tilt), np.cos(tilt)])


def _polyline(xy: np.ndarray) -> np.ndarray:
    """`xy`  (N, 2) [m] without consecutive repeats (a turn on the spot adds no point).  (M, 2), M >= 1"""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    if len(xy) == 0:
        raise SceneError("a path needs at least one point")
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-4]
    return xy[keep]


def _disc(center_xy, radius: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat disc (a DISC_SIDES-gon fan) at height `z`  [m].  -> vertices (S + 1, 3), faces (S, 3)"""
    angles = np.linspace(0, 2 * np.pi, DISC_SIDES, endpoint=False)
    rim = np.asarray(center_xy, dtype=float) + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    vertices = np.vstack([[*center_xy, z], np.column_stack([rim, np.full(DISC_SIDES, z)])])
    k = np.arange(DISC_SIDES)
    return vertices, np.stack([np.zeros(DISC_SIDES, int), 1 + k, 1 + (k + 1) % DISC_SIDES], axis=1)


def band_mesh(xy: np.ndarray, half_width: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A flat band `half_width`  [m] wide on each side of the polyline `xy`  (N, 2) [m] at height `z` [m]:
    a rectangle per segment and a disc at every point (round joints; a single point is a dot).
    -> vertices (V, 3) [m], faces (F, 3)"""
    points = _polyline(xy)
    vertices, faces = [], []

    def add(v, f):
        faces.append(f + sum(len(x) for x in vertices))
        vertices.append(v)

    for p in points:
        add(*_disc(p, half_width, z))
    for a, b in itertools.pairwise(points):
        along = (b - a) / np.linalg.norm(b - a)
        side = half_width * np.array([-along[1], along[0]])
        corners = np.array([a - side, b - side, b + side, a + side])
        add(np.column_stack([corners, np.full(4, z)]), np.array([[0, 1, 2], [0, 2, 3]]))
    return np.vstack(vertices), np.vstack(faces)


def _flat_command(path: str, mesh: tuple[np.ndarray, np.ndarray], color: int, opacity: float = 1.0) -> dict:
    """The `set_object` of a flat unlit mesh in the world frame (both sides drawn: seen from above)."""
    import meshcat.geometry as mg

    material = mg.MeshBasicMaterial(color=color, opacity=opacity, transparent=opacity < 1, side=2)
    obj = mg.Mesh(mg.TriangularMeshGeometry(*mesh), material).lower()
    obj["object"]["matrix"] = _matrix_js(np.eye(4))
    return {"type": "set_object", "path": path, "object": obj}


def navigation_commands(nav: NavigationView) -> list[dict]:
    """What a navigation scene draws once over the floor: the reference path, the start, the goal and its
    success radius."""
    success_area = _disc(nav.goal_xy, nav.success_radius, SUCCESS_AREA_Z)
    reference = band_mesh(nav.reference_xy, REFERENCE_HALF_WIDTH, REFERENCE_Z)
    return [
        _flat_command(SUCCESS_AREA_PATH, success_area, GOAL_COLOR, opacity=0.25),
        _flat_command(REFERENCE_PATH, reference, REFERENCE_COLOR),
        _flat_command(START_PATH, _disc(nav.reference_xy[0], MARKER_RADIUS, MARKER_Z), START_COLOR),
        _flat_command(GOAL_PATH, _disc(nav.goal_xy, MARKER_RADIUS, MARKER_Z), GOAL_COLOR),
    ]


def taken_path_command(taken_xy: np.ndarray) -> dict:
    """The `set_object` of the path the base took: `taken_xy`  (T, 2) [m] its position at each frame."""
    return _flat_command(TAKEN_PATH, band_mesh(taken_xy, TAKEN_HALF_WIDTH, TAKEN_Z), TAKEN_COLOR)


class EgoCamera:
    """Renders the egocentric camera of any MjData as the navigation env observes it (its scene options:
    ceilings drawn, no shadows), with a renderer of its own, so that the env's data and renderer are
    untouched.  `render(data)` -> (size, size, 3) uint8"""

    def __init__(self, model: mujoco.MjModel, camera: str, size: int = EGO_FRAME_SIZE):
        from onevla.sim.gl import shadowless_renderer
        from onevla.sim.nav.nav_env import EGO_SCENE_OPTION

        if size <= 0:
            raise SceneError(f"the egocentric frame size must be positive [px]; got {size}")
        self.camera = camera
        self._option = EGO_SCENE_OPTION
        self._renderer = shadowless_renderer(model, size)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, camera=self.camera, scene_option=self._option)
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()


def _encode_image(image: np.ndarray, kind: str) -> bytes:
    """An (H, W, 3) uint8 image as JPEG or PNG bytes."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    options = {"quality": EGO_JPEG_QUALITY} if kind == "JPEG" else {}
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, kind, **options)
    return buffer.getvalue()


def panel_image(ego: np.ndarray, instruction: str, caption: str) -> np.ndarray:
    """The live egocentric plane's picture: `ego`  (H, W, 3) uint8 scaled to PANEL_PX square, and under it
    `caption` and the word-wrapped `instruction`.  (PANEL_PX * PANEL_ASPECT, PANEL_PX, 3) uint8"""
    import textwrap

    from PIL import Image, ImageDraw, ImageFont

    panel = Image.new("RGB", (PANEL_PX, round(PANEL_PX * PANEL_ASPECT)), (32, 32, 32))
    panel.paste(Image.fromarray(np.ascontiguousarray(ego)).resize((PANEL_PX, PANEL_PX)), (0, 0))
    draw = ImageDraw.Draw(panel)
    font = ImageFont.load_default(size=PANEL_FONT_PX)
    chars = int(PANEL_PX / (0.5 * PANEL_FONT_PX))  # about this many characters fit a line
    lines = [caption, *textwrap.wrap(instruction, chars)]
    for k, line in enumerate(lines):
        y = PANEL_PX + 6 + k * (PANEL_FONT_PX + 3)
        if y + PANEL_FONT_PX > panel.height:
            break
        draw.text((8, y), line, fill=(187, 187, 187) if k == 0 else (238, 238, 238), font=font)
    return np.asarray(panel)


def _live_panel_box(nav: NavigationView) -> tuple[tuple[float, float], tuple[float, float]]:
    """Where the live egocentric plane lies, right of the house: its (x, y) corners (min, max)  [m]."""
    w, h = nav.house_size
    side = LIVE_PANEL_FRACTION * max(w, h)  # [m] its width
    x0, y_mid = w + LIVE_PANEL_GAP, h / 2
    return (x0, y_mid - side * PANEL_ASPECT / 2), (x0 + side, y_mid + side * PANEL_ASPECT / 2)


def ego_panel_command(png: bytes, box) -> dict:
    """The `set_object` of the live egocentric plane: the `png` picture on a flat box's top face spanning
    `box` ((x0, y0), (x1, y1)) [m] just above the floor, image up = world +y (upright in the top view).
    meshcat 0.3 has no plane geometry, so a thin box carries the texture; only the faces' front sides are
    drawn, else its bottom face (the picture mirrored) can show through the top one."""
    import meshcat.geometry as mg

    (x0, y0), (x1, y1) = box
    material = mg.MeshBasicMaterial(map=mg.ImageTexture(image=mg.PngImage(png)), side=0)  # front side
    obj = mg.Mesh(mg.Box([x1 - x0, y1 - y0, 0.01]), material).lower()
    T = np.eye(4)
    T[:3, 3] = [(x0 + x1) / 2, (y0 + y1) / 2, TAKEN_Z]
    obj["object"]["matrix"] = _matrix_js(T)
    return {"type": "set_object", "path": EGO_PANEL_PATH, "object": obj}


@dataclass(frozen=True)
class NavigationFrames:
    """A navigation episode's frames as a page needs them."""

    poses: np.ndarray  # (T, G, 4, 4) T_world_geom of the drawn geoms
    taken_xy: np.ndarray  # (T, 2) [m] the base's position, world frame
    ego_jpegs: list[bytes]  # T egocentric frames, JPEG


def navigation_frames(
    model: mujoco.MjModel, states: np.ndarray, nav: NavigationView, ego_size: int = EGO_FRAME_SIZE
) -> NavigationFrames:
    """Poses, base positions and egocentric frames of each stored full-physics state, in a MjData of their
    own. A non-finite pose is a SceneError naming the frame and the geom, raised before anything is kept."""
    states = _check_states(model, states)
    data = mujoco.MjData(model)
    ids = visible_geoms(model)
    camera = EgoCamera(model, nav.ego_camera, ego_size)
    poses, taken, jpegs = [], [], []
    try:
        for t, state in enumerate(states):
            _set_state(model, data, state)
            try:
                poses.append(frame_poses(model, data, ids))
            except SceneError as exc:
                raise SceneError(f"frame {t}: {exc}") from None
            taken.append(data.xpos[nav.base_body, :2].copy())
            jpegs.append(_encode_image(camera.render(data), "JPEG"))
    finally:
        camera.close()
    if not poses:
        raise SceneError("an episode needs at least one frame to export")
    return NavigationFrames(np.stack(poses), np.stack(taken), jpegs)


# --- offline page -----------------------------------------------------------------------------------------
def viewer_js() -> str:
    """meshcat's bundled viewer (three.js and msgpack included): the page needs nothing from a network."""
    return (resources.files("meshcat") / "viewer" / "dist" / "main.min.js").read_text(encoding="utf-8")


def encode_commands(commands: list[dict]) -> str:
    """One base64 line per msgpack-encoded command: the page decodes and replays them in order."""
    import umsgpack

    return "\n".join(base64.b64encode(umsgpack.packb(c)).decode("ascii") for c in commands)


def decode_commands(page: str) -> list[dict]:
    """The commands embedded in a page written by `export_html` (for tests and tools)."""
    import umsgpack

    start = page.index('<script id="onevla-commands" type="application/octet-stream">')
    body = page[page.index(">", start) + 1 : page.index("</script>", start)]
    return [umsgpack.unpackb(base64.b64decode(line)) for line in body.split()]


_PAGE = """<!DOCTYPE html>
<html>
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ margin: 0; }}
{style}</style>
</head>
<body>
{body}<script>
{viewer_js}
</script>
<script id="onevla-commands" type="application/octet-stream">
{commands}
</script>
{data}<script>
// Replay the embedded meshcat commands (base64 msgpack, one per line) synchronously: no server, no fetch.
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
var lines = document.getElementById("onevla-commands").textContent.split("\\n");
for (var k = 0; k < lines.length; k++) {{
  var line = lines[k].trim();
  if (!line) continue;
  var bin = atob(line), bytes = new Uint8Array(bin.length);
  for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  viewer.handle_command_bytearray(bytes);
}}
// "#t=SECONDS" or "?t=SECONDS": pause the animation at that time (for stills and browser tests).
var seek = /[?#&]t=([0-9.]+)/.exec(location.search + location.hash);
if (seek) {{ viewer.animator.pause(); viewer.animator.seek(parseFloat(seek[1])); }}
{script}</script>
</body>
</html>
"""
# The scene fills the window, the instruction is a caption over its bottom edge.
_STYLE = """#meshcat-pane { width: 100vw; height: 100vh; overflow: hidden; }
#onevla-instruction { position: absolute; left: 0; right: 0; bottom: 0; padding: 8px 12px;
  font: 16px sans-serif; color: #fff; background: rgba(0, 0, 0, 0.55); pointer-events: none; }
"""
_BODY = '<div id="meshcat-pane"></div>\n<div id="onevla-instruction">{overlay}</div>\n'
# Navigation: the scene on the left (meshcat puts its controls in the top right corner of the pane's
# parent, so the pane gets a positioned parent of its own), the egocentric camera, the instruction and the
# colour legend in a panel on the right.
EGO_PANEL_WIDTH = "34vw"  # CSS width of a navigation page's egocentric panel
_NAV_STYLE = """#onevla-scene {{ position: absolute; left: 0; top: 0; bottom: 0; right: {width}; }}
#meshcat-pane {{ width: 100%; height: 100vh; overflow: hidden; }}
#onevla-side {{ position: absolute; right: 0; top: 0; bottom: 0; width: {width}; overflow-y: auto;
  background: #202020; color: #eee; font: 14px sans-serif; }}
#onevla-ego-image {{ display: block; width: 100%; aspect-ratio: 1; background: #000; }}
#onevla-ego-label, #onevla-legend {{ padding: 6px 12px; color: #bbb; }}
#onevla-instruction {{ padding: 8px 12px; font: 16px sans-serif; }}
"""
_NAV_BODY = """<div id="onevla-scene"><div id="meshcat-pane"></div></div>
<div id="onevla-side">
<img id="onevla-ego-image" alt="egocentric camera">
<div id="onevla-ego-label">egocentric camera</div>
<div id="onevla-instruction">{overlay}</div>
<div id="onevla-legend"><span style="color: #{reference:06x}">&#9632;</span> reference path &nbsp;
<span style="color: #{taken:06x}">&#9632;</span> path taken &nbsp;
<span style="color: #{goal:06x}">&#9632;</span> goal (and success radius)</div>
</div>
"""
_EGO_DATA = """<script id="onevla-ego-frames" type="application/octet-stream" data-fps="{fps}">
{frames}
</script>
"""
_EGO_SCRIPT = """// The egocentric frame of the animation's time, round(time * fps) of the embedded JPEGs,
// swapped as the animation plays, pauses, seeks or is scrubbed (`animator.time` is what its slider shows).
if (seek) viewer.animator.display_progress(parseFloat(seek[1]));
var egoBlock = document.getElementById("onevla-ego-frames");
var egoFrames = egoBlock.textContent.split("\\n").filter(function (s) { return s.trim(); });
var egoFps = parseFloat(egoBlock.dataset.fps), egoShown = -1;
var egoImage = document.getElementById("onevla-ego-image");
var egoLabel = document.getElementById("onevla-ego-label");
function showEgoFrame() {
  var k = Math.round(viewer.animator.time * egoFps);
  k = Math.min(egoFrames.length - 1, Math.max(0, isFinite(k) ? k : 0));
  if (k !== egoShown) {
    egoImage.src = "data:image/jpeg;base64," + egoFrames[k].trim();
    egoLabel.textContent = "egocentric camera: frame " + k + " of " + (egoFrames.length - 1);
    egoShown = k;
  }
  requestAnimationFrame(showEgoFrame);
}
showEgoFrame();
"""


def html_page(
    commands: list[dict],
    title: str = "OneVLA",
    instruction: str = "",
    ego_frames: list[bytes] | None = None,
    fps: float | None = None,
) -> str:
    """A self-contained page that replays `commands` in meshcat's viewer. With `ego_frames` (one JPEG per
    animation frame) and the animation's `fps`  [Hz], a navigation page: the frames in a panel beside the
    scene, the one of the animation's current time shown."""
    overlay = html.escape(f"{title}: {instruction}" if instruction else title)
    parts = {"style": _STYLE, "body": _BODY.format(overlay=overlay), "data": "", "script": ""}
    if ego_frames is not None:
        if not fps or not fps > 0:
            raise SceneError(f"a page with egocentric frames needs the animation's fps > 0; got {fps}")
        colours = {"reference": REFERENCE_COLOR, "taken": TAKEN_COLOR, "goal": GOAL_COLOR}
        frames = "\n".join(base64.b64encode(f).decode("ascii") for f in ego_frames)
        parts = {
            "style": _NAV_STYLE.format(width=EGO_PANEL_WIDTH),
            "body": _NAV_BODY.format(overlay=overlay, **colours),
            "data": _EGO_DATA.format(fps=float(fps), frames=frames),
            "script": _EGO_SCRIPT,
        }
    return _PAGE.format(
        title=html.escape(title), viewer_js=viewer_js(), commands=encode_commands(commands), **parts
    )


def decode_ego_frames(page: str) -> list[bytes]:
    """The egocentric JPEG frames embedded in a navigation page (empty for a manipulation page)."""
    start = page.find('<script id="onevla-ego-frames"')
    if start < 0:
        return []
    body = page[page.index(">", start) + 1 : page.index("</script>", start)]
    return [base64.b64decode(line) for line in body.split()]


@dataclass(frozen=True)
class ExportStats:
    path: Path
    frames: int
    size_bytes: int
    seconds: float  # [s] wall time of the export


def export_html(
    model: mujoco.MjModel,
    frames: np.ndarray,
    path: str | Path,
    fps: float,
    title: str = "OneVLA",
    instruction: str = "",
    center=None,
) -> ExportStats:
    """Write an episode as a self-contained meshcat animation page (plays offline, never blocks).

    `frames`: (T, G, 4, 4) geom poses (`frame_poses` per step) or (T, n) full-physics states. `model` gives
    the geometry and colours, so pass the model as it was during the episode (colours are per episode).
    Every pose is checked before the file is opened; a non-finite one is a SceneError naming the geom."""
    start = time.perf_counter()
    frames = np.asarray(frames, dtype=float)
    poses = poses_from_states(model, frames) if frames.ndim == 2 else frames
    if len(poses) == 0:
        raise SceneError("an episode needs at least one frame to export")
    if not fps > 0:
        raise SceneError(f"fps must be positive; got {fps}")
    # The page shows the instruction as a DOM overlay, so no billboard in the scene.
    commands = [*scene_commands(model, "", center), animation_command(model, poses, fps)]
    page = html_page(commands, title, instruction)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return ExportStats(path, len(poses), path.stat().st_size, time.perf_counter() - start)


def export_navigation_html(
    model: mujoco.MjModel,
    states: np.ndarray,
    nav: NavigationView,
    path: str | Path,
    fps: float,
    title: str = "OneVLA",
    instruction: str = "",
    ego_size: int = EGO_FRAME_SIZE,
) -> ExportStats:
    """Write a navigation episode as a self-contained page: the house from above with the reference path
    and the path taken, the animated base, and the egocentric frame of each animation time beside it.

    `states`  (T, n) full-physics states, one per frame; `fps`  [Hz] of the frames; `ego_size`  [px] of the
    embedded egocentric frames. Every pose is checked before the file is opened (a SceneError)."""
    start = time.perf_counter()
    if not fps > 0:
        raise SceneError(f"fps must be positive; got {fps}")
    frames = navigation_frames(model, states, nav, ego_size)
    w, h = nav.house_size
    center, camera_offset = top_view((0.0, w), (0.0, h), nav.house_height)
    commands = [
        *scene_commands(model, "", center, camera_offset, TOP_VIEW_FOVY),
        *still_commands(model, frames.poses),
        *navigation_commands(nav),
        taken_path_command(frames.taken_xy),
        animation_command(model, frames.poses, fps, moving_only=True),
    ]
    page = html_page(commands, title, instruction, ego_frames=frames.ego_jpegs, fps=fps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return ExportStats(path, len(frames.poses), path.stat().st_size, time.perf_counter() - start)


def export_episode(
    env,
    states,
    path: str | Path,
    fps: float | None = None,
    title: str = "OneVLA",
    instruction: str | None = None,
    ego_size: int = EGO_FRAME_SIZE,
) -> ExportStats:
    """Write the page of an episode of any suite from the env it ran in and its recorded full-physics
    states (`env.unwrapped.physics_state()` at each frame, the reset state first): a manipulation episode
    as `export_html` writes it, a navigation one as `export_navigation_html` does.

    `fps`  [Hz] of the frames (default: the env's `render_fps`); `instruction` (default: the episode's,
    `env.unwrapped.layout.instruction`). The env is only read (its data and renderer are left as they are),
    so call it after the episode, before the next reset."""
    base = env.unwrapped
    fps = float(base.metadata["render_fps"] if fps is None else fps)
    instruction = base.layout.instruction if instruction is None else instruction
    if len(states) == 0:
        raise SceneError("an episode needs at least one frame to export")
    states = _check_states(base.model, states)
    nav = navigation_view(env)
    if nav is None:
        return export_html(base.model, states, path, fps, title, instruction)
    return export_navigation_html(base.model, states, nav, path, fps, title, instruction, ego_size)


# --- live server ------------------------------------------------------------------------------------------
class LiveScene:
    """A meshcat server showing one model: geometry sent once at start, then `update(data)` per frame.

    With `navigation` (a `NavigationView`), the navigation drawing instead of the oblique view: the house
    from above, the reference path, the path taken so far (re-sent each frame) and the egocentric frame on
    a plane beside the house (`ego_size` px, with the instruction under it; the instruction billboard is
    then left out). Never waits for a browser (meshcat's `Visualizer.wait()` blocks without one);
    `close()` (or the context manager) stops the server process and frees its ports."""

    def __init__(
        self,
        model: mujoco.MjModel,
        instruction: str = "",
        center=None,
        navigation: NavigationView | None = None,
        ego_size: int = EGO_FRAME_SIZE,
    ):
        import meshcat

        self.model = model
        self.geom_ids = visible_geoms(model)
        self._paths = [geom_path(model, i) for i in self.geom_ids]
        self.navigation = navigation
        self._instruction = instruction
        self._taken_xy: list[np.ndarray] = []
        self._ego = None
        self.vis = meshcat.Visualizer()
        self.url = self.vis.url()
        try:
            if navigation is not None:
                self._ego = EgoCamera(model, navigation.ego_camera, ego_size)
            for command in self._scene_commands(instruction, center):
                self.send(command)
        except BaseException:
            self.close()  # the server process is already running
            raise

    def _scene_commands(self, instruction: str, center) -> list[dict]:
        nav = self.navigation
        if nav is None:
            return scene_commands(self.model, instruction, center)
        # The top view frames the house and the egocentric plane right of it.
        (_, y0), (x1, y1) = _live_panel_box(nav)
        x_range, y_range = (0.0, x1), (min(0.0, y0), max(nav.house_size[1], y1))
        center, camera_offset = top_view(x_range, y_range, nav.house_height, LIVE_VIEW_ASPECT)
        scene = scene_commands(self.model, "", center, camera_offset, TOP_VIEW_FOVY)
        return [*scene, *navigation_commands(nav)]

    @property
    def server_process(self):
        return self.vis.window.server_proc

    def send(self, command: dict) -> None:
        """Send one lowered command over meshcat's zmq socket (what `Visualizer.window.send` does)."""
        import umsgpack

        socket = self.vis.window.zmq_socket
        socket.send_multipart([command["type"].encode(), command["path"].encode(), umsgpack.packb(command)])
        socket.recv()

    def update(self, data: mujoco.MjData) -> None:
        """Move every geom to its pose in `data`; all poses are checked before the first is sent. A
        navigation scene also extends the path taken and shows the egocentric frame of `data`."""
        poses = frame_poses(self.model, data, self.geom_ids)
        for path, T in zip(self._paths, poses, strict=True):
            self.send({"type": "set_transform", "path": path, "matrix": _matrix_js(T)})
        if self.navigation is not None:
            self._taken_xy.append(data.xpos[self.navigation.base_body, :2].copy())
            self.send(taken_path_command(np.stack(self._taken_xy)))
            self.send(self._panel_command(self._ego.render(data), len(self._taken_xy) - 1))

    def _panel_command(self, ego: np.ndarray, frame: int) -> dict:
        picture = panel_image(ego, self._instruction, f"egocentric camera: frame {frame}")
        return ego_panel_command(_encode_image(picture, "PNG"), _live_panel_box(self.navigation))

    def close(self) -> None:
        if self._ego is not None:
            self._ego.close()
            self._ego = None
        # meshcat 0.3's Visualizer.close() calls a ViewerWindow.close() that does not exist: do it here.
        window = self.vis.window
        window.zmq_socket.close(linger=0)
        if window.server_proc is not None and window.server_proc.poll() is None:
            window.server_proc.kill()
            window.server_proc.wait(timeout=10)
        if window.server_proc is None:  # connected to a server someone else started
            return
        for pipe in (window.server_proc.stdout, window.server_proc.stderr):
            if pipe is not None:
                pipe.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
