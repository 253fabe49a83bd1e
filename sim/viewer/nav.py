"""The navigation view in meshcat: the house from above, the paths, the egocentric frames beside the scene.

A house seen from sim/viewer/scene.py's usual oblique camera shows walls and little else, so a navigation
episode (`export_navigation_html`, `NavigationLiveScene`, both given a `NavigationView`) is drawn
differently, on top of that module's geometry, poses and pages:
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

`export_episode`, the page export for an episode of any suite (what `onevla view --html` and the
evaluator's media pages call), lives here too: it is the one place that tells a navigation env from
another, and it hands the others to `scene.export_html`. The dependency goes one way: this module
imports sim/viewer/scene.py, never the reverse.
"""

import base64
import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from onevla.errors import SceneError
from onevla.sim.viewer.scene import (
    ROOT_PATH,
    ExportStats,
    LiveScene,
    animation_command,
    assemble_page,
    check_states,
    export_html,
    frame_poses,
    matrix_js,
    page_caption,
    scene_commands,
    set_state,
    still_commands,
    visible_geoms,
    write_page,
)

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


# --- the view: the house from above and the paths ---------------------------------------------------------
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
    from onevla.sim.nav.house import WALL_HEIGHT
    from onevla.sim.robots.diffdrive import BASE_BODY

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
    obj["object"]["matrix"] = matrix_js(np.eye(4))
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


# --- the egocentric camera and the episode's frames -------------------------------------------------------
class EgoCamera:
    """Renders the egocentric camera of any MjData as the navigation env observes it (its scene options:
    ceilings drawn, no shadows), with a renderer of its own, so that the env's data and renderer are
    untouched.  `render(data)` -> (size, size, 3) uint8"""

    def __init__(self, model: mujoco.MjModel, camera: str, size: int = EGO_FRAME_SIZE):
        from onevla.sim.gl import shadowless_renderer
        from onevla.sim.nav.env import EGO_SCENE_OPTION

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
    states = check_states(model, states)
    data = mujoco.MjData(model)
    ids = visible_geoms(model)
    camera = EgoCamera(model, nav.ego_camera, ego_size)
    poses, taken, jpegs = [], [], []
    try:
        for t, state in enumerate(states):
            set_state(model, data, state)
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
# The scene on the left (meshcat puts its controls in the top right corner of the pane's parent, so the
# pane gets a positioned parent of its own), the egocentric camera, the instruction and the colour legend in
# a panel on the right.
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


def navigation_page(
    commands: list[dict], ego_frames: list[bytes], fps: float, title: str = "OneVLA", instruction: str = ""
) -> str:
    """A self-contained page that replays `commands` with `ego_frames` (one JPEG per animation frame) in a
    panel beside the scene, the one of the animation's current time shown; `fps`  [Hz] of the animation."""
    if not fps or not fps > 0:
        raise SceneError(f"a page with egocentric frames needs the animation's fps > 0; got {fps}")
    colours = {"reference": REFERENCE_COLOR, "taken": TAKEN_COLOR, "goal": GOAL_COLOR}
    frames = "\n".join(base64.b64encode(f).decode("ascii") for f in ego_frames)
    return assemble_page(
        commands,
        title,
        style=_NAV_STYLE.format(width=EGO_PANEL_WIDTH),
        body=_NAV_BODY.format(overlay=page_caption(title, instruction), **colours),
        data=_EGO_DATA.format(fps=float(fps), frames=frames),
        script=_EGO_SCRIPT,
    )


def decode_ego_frames(page: str) -> list[bytes]:
    """The egocentric JPEG frames embedded in a navigation page (empty for a manipulation page)."""
    start = page.find('<script id="onevla-ego-frames"')
    if start < 0:
        return []
    body = page[page.index(">", start) + 1 : page.index("</script>", start)]
    return [base64.b64decode(line) for line in body.split()]


# --- export: a navigation page, the page of any episode ---------------------------------------------------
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
    path = write_page(navigation_page(commands, frames.ego_jpegs, fps, title, instruction), path)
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
    states = check_states(base.model, states)
    nav = navigation_view(env)
    if nav is None:
        return export_html(base.model, states, path, fps, title, instruction)
    return export_navigation_html(base.model, states, nav, path, fps, title, instruction, ego_size)


# --- live server ------------------------------------------------------------------------------------------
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
    obj["object"]["matrix"] = matrix_js(T)
    return {"type": "set_object", "path": EGO_PANEL_PATH, "object": obj}


class NavigationLiveScene(LiveScene):
    """A meshcat server showing a navigation episode: the house from above, the reference path, the path
    taken so far (re-sent each frame) and the egocentric frame on a plane beside the house (`ego_size` px,
    with the instruction under it; there is no instruction billboard). Started, updated and closed as a
    `LiveScene` is."""

    def __init__(
        self,
        model: mujoco.MjModel,
        navigation: NavigationView,
        instruction: str = "",
        ego_size: int = EGO_FRAME_SIZE,
    ):
        self.navigation = navigation
        self._instruction = instruction
        self._ego_size = ego_size
        self._taken_xy: list[np.ndarray] = []
        self._ego: EgoCamera | None = None
        super().__init__(model, instruction)

    def _start(self, instruction: str, center) -> None:
        """The top view framing the house and the egocentric plane right of it, and the reference path
        (`center` is not used: the view is framed on the house)."""
        nav = self.navigation
        self._ego = EgoCamera(self.model, nav.ego_camera, self._ego_size)
        (_, y0), (x1, y1) = _live_panel_box(nav)
        x_range, y_range = (0.0, x1), (min(0.0, y0), max(nav.house_size[1], y1))
        center, camera_offset = top_view(x_range, y_range, nav.house_height, LIVE_VIEW_ASPECT)
        scene = scene_commands(self.model, "", center, camera_offset, TOP_VIEW_FOVY)
        for command in [*scene, *navigation_commands(nav)]:
            self.send(command)

    def update(self, data: mujoco.MjData) -> None:
        """Move every geom to its pose in `data`, extend the path taken and show the egocentric frame of
        `data`."""
        super().update(data)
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
        super().close()
