"""MuJoCo -> meshcat: one place that turns a compiled MjModel into meshcat geometry and MjData into poses.

Every visible geom (rgba alpha > 0, group < 3) becomes one meshcat node `/meshcat/onevla/geoms/<name>`:
its geometry is sent once (`set_object`), then each frame only the node's rigid pose changes (a
`set_transform` on the live server, a keyframe of a `set_animation` in an exported page). The node's pose
is MuJoCo's `T_world_geom` (`data.geom_xpos`, `data.geom_xmat`); the fixed per-type correction
`T_geom_object` lives in the meshcat object's own matrix, because meshcat's animation tracks carry only a
position and a quaternion, never a scale. So meshcat's object lands at `T_world_geom @ T_geom_object`.

meshcat conventions that the corrections absorb: box sizes are full lengths (MuJoCo gives half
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

`html_page` lays that page out with the scene filling the window and the title and instruction as a
caption over it; `assemble_page` builds the same page around a caller's layout (its CSS, its HTML around
the viewer's pane, more embedded data, a script run after the replay). `LiveScene` is the live server: the
geometry sent once, then a `set_transform` per drawn geom per frame.

This module is the generic layer and knows nothing of any suite. The navigation drawing (the house from
above, the reference path and the path taken, the egocentric frames beside the scene, and `export_episode`,
the one page export for an episode of any suite) is sim/viewer/nav.py, built on this module.
"""

import base64
import html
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


def matrix_js(T: np.ndarray) -> list[float]:
    """A 4x4 matrix as three.js's `Matrix4.fromArray` reads it: column-major."""
    return [float(x) for x in np.asarray(T, dtype=float).T.flatten()]


def set_object_command(model: mujoco.MjModel, geom_id: int) -> dict:
    """The lowered meshcat `set_object` for one geom: geometry, colour and the correction matrix."""
    import meshcat.geometry as mg

    r, g, b, a = (float(c) for c in model.geom_rgba[geom_id])
    color = (round(r * 255) << 16) | (round(g * 255) << 8) | round(b * 255)
    material = mg.MeshPhongMaterial(color=color, opacity=a, transparent=a < 1)
    obj = mg.Mesh(_geometry(model, geom_id), material).lower()
    obj["object"]["matrix"] = matrix_js(geom_correction(model, geom_id))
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
    obj["object"]["matrix"] = matrix_js(T)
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
        {"type": "set_transform", "path": ROOT_PATH, "matrix": matrix_js(T_root)},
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


def check_states(model: mujoco.MjModel, states) -> np.ndarray:
    """`states` as (T, n) float64 full-physics states of `model`; another shape is a SceneError."""
    states = np.asarray(states, dtype=np.float64)
    size = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if states.ndim != 2 or states.shape[1] != size:
        raise SceneError(f"states must be (T, {size}) full-physics states; got {states.shape}")
    return states


def set_state(model: mujoco.MjModel, data: mujoco.MjData, state: np.ndarray) -> None:
    """Restore one full-physics state into `data` and recompute its kinematics (geom poses, cameras)."""
    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, data)


def poses_from_states(model: mujoco.MjModel, states: np.ndarray) -> np.ndarray:
    """Geom poses of each stored full-physics state (`mj_getState(..., mjSTATE_FULLPHYSICS)`).
    (T, G, 4, 4)"""
    states = check_states(model, states)
    data = mujoco.MjData(model)
    ids = visible_geoms(model)
    out = []
    for state in states:
        set_state(model, data, state)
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
        {"type": "set_transform", "path": geom_path(model, i), "matrix": matrix_js(poses[0, g])}
        for g, i in enumerate(ids)
        if still[g]
    ]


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


def page_caption(title: str, instruction: str = "") -> str:
    """The text a page shows over or beside its scene: the title and the instruction, HTML-escaped."""
    return html.escape(f"{title}: {instruction}" if instruction else title)


def assemble_page(
    commands: list[dict], title: str, style: str, body: str, data: str = "", script: str = ""
) -> str:
    """A self-contained page that replays `commands` in meshcat's viewer, laid out by the caller.

    `style`: CSS rules after the page's own; `body`: the HTML before the viewer's script, holding the
    `<div id="meshcat-pane">` the viewer draws into; `data`: HTML after the embedded commands (more embedded
    data); `script`: JS run after the commands are replayed, which may use the page's `viewer` and `seek`
    (the `#t=` match)."""
    return _PAGE.format(
        title=html.escape(title),
        viewer_js=viewer_js(),
        commands=encode_commands(commands),
        style=style,
        body=body,
        data=data,
        script=script,
    )


def html_page(commands: list[dict], title: str = "OneVLA", instruction: str = "") -> str:
    """A self-contained page that replays `commands` in meshcat's viewer: the scene fills the window, the
    title and instruction are a caption over its bottom edge."""
    return assemble_page(commands, title, _STYLE, _BODY.format(overlay=page_caption(title, instruction)))


def write_page(page: str, path: str | Path) -> Path:
    """Write `page` to `path` (UTF-8), creating its missing parent folders; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path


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
    path = write_page(html_page(commands, title, instruction), path)
    return ExportStats(path, len(poses), path.stat().st_size, time.perf_counter() - start)


# --- live server ------------------------------------------------------------------------------------------
class LiveScene:
    """A meshcat server showing one model: geometry sent once at start, then `update(data)` per frame.

    The scene is `scene_commands`' oblique view with the instruction on a billboard above it; a subclass
    that draws another scene overrides `_start` (and extends `update` and `close`), as sim/viewer/nav.py's
    `NavigationLiveScene` does. Never waits for a browser (meshcat's `Visualizer.wait()` blocks without
    one); `close()` (or the context manager) stops the server process and frees its ports."""

    def __init__(self, model: mujoco.MjModel, instruction: str = "", center=None):
        import meshcat

        self.model = model
        self.geom_ids = visible_geoms(model)
        self._paths = [geom_path(model, i) for i in self.geom_ids]
        self.vis = meshcat.Visualizer()
        self.url = self.vis.url()
        try:
            self._start(instruction, center)
        except BaseException:
            self.close()  # the server process is already running
            raise

    def _start(self, instruction: str, center) -> None:
        """Send what is drawn once: the geometry, the camera and the instruction billboard."""
        for command in scene_commands(self.model, instruction, center):
            self.send(command)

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
        """Move every geom to its pose in `data`; all poses are checked before the first is sent."""
        poses = frame_poses(self.model, data, self.geom_ids)
        for path, T in zip(self._paths, poses, strict=True):
            self.send({"type": "set_transform", "path": path, "matrix": matrix_js(T)})

    def close(self) -> None:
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
