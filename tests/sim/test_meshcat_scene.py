"""The MuJoCo -> meshcat bridge puts meshcat's objects exactly on MuJoCo's geoms, and exports offline pages.

Each check maps meshcat's object back through meshcat's own conventions (three.js geometry parameters, a
column-major object matrix, (x, y, z, w) keyframe quaternions) and compares characteristic points with the
ones computed from MuJoCo's `geom_xpos` / `geom_xmat` / `geom_size` directly.
"""

import re
import socket
import subprocess
import urllib.request

import mujoco
import numpy as np
import pytest

from onevla.errors import SceneError
from onevla.sim import contracts as C
from onevla.sim.viewer import scene as ms

BRIDGE_ID = "OneVLA/WidowX-PutCarrotOnPlate-v0"
G = mujoco.mjtGeom
# Mesh vertices away from their centroid: MuJoCo recentres them, the bridge must still land on the user's.
MESH_VERTS = np.array([[0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.1, 0.15, 0.0], [0.1, 0.0, 0.12], [0.2, 0.1, 0.1]])
MESH_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 4], [1, 4, 3], [2, 3, 4]])


def _quat(axis, angle_deg):
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float) / np.linalg.norm(axis), np.deg2rad(angle_deg))
    return q


def _all_types_scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    """One geom of each drawn type, in a hinged body at a non-trivial pose (and a plane on the world)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.add_mesh(
        name="wedge", uservert=MESH_VERTS.flatten().tolist(), userface=MESH_FACES.flatten().tolist()
    )
    spec.worldbody.add_geom(
        name="plane",
        type=G.mjGEOM_PLANE,
        size=[1.5, 0.8, 0.1],
        pos=[0.1, 0.2, -0.3],
        quat=_quat([1, 1, 0], 10),
    )
    body = spec.worldbody.add_body(name="link", pos=[0.3, -0.2, 0.5], quat=_quat([0.2, 1, 0.4], 35))
    body.add_joint(name="hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0.3, 0.5, 1])
    shapes = [
        ("box", G.mjGEOM_BOX, [0.05, 0.1, 0.2]),
        ("sphere", G.mjGEOM_SPHERE, [0.07, 0, 0]),
        ("capsule", G.mjGEOM_CAPSULE, [0.03, 0.12, 0]),
        ("cylinder", G.mjGEOM_CYLINDER, [0.04, 0.09, 0]),
        ("ellipsoid", G.mjGEOM_ELLIPSOID, [0.05, 0.08, 0.13]),
    ]
    for k, (name, kind, size) in enumerate(shapes):
        body.add_geom(
            name=name, type=kind, size=size, pos=[0.1 * k, 0.05 * k - 0.1, 0.02 * k],
            quat=_quat([1, 0.3 * k, 0.7], 20 + 25 * k), rgba=[0.2 * k, 0.5, 1 - 0.2 * k, 1],
        )  # fmt: skip
    body.add_geom(
        name="mesh", type=G.mjGEOM_MESH, meshname="wedge", pos=[-0.1, 0.1, 0.05], quat=_quat([0, 1, 1], 50)
    )
    body.add_geom(name="hidden", type=G.mjGEOM_BOX, size=[0.1, 0.1, 0.1], rgba=[1, 0, 0, 0])
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[0] = 0.7
    mujoco.mj_forward(model, data)
    return model, data


def _user_mesh_world(model, data) -> np.ndarray:
    """The wedge's user vertices in the world, from the spec's pose alone (not MuJoCo's recentred ones)."""
    body = model.body("link").id
    R_world_body, p_world_body = data.xmat[body].reshape(3, 3), data.xpos[body]
    R_body_geom = np.empty(9)
    mujoco.mju_quat2Mat(R_body_geom, _quat([0, 1, 1], 50))
    v_body = np.array([-0.1, 0.1, 0.05]) + MESH_VERTS @ R_body_geom.reshape(3, 3).T
    return p_world_body + v_body @ R_world_body.T


def _matrix_from_js(values) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(4, 4).T  # three.js arrays are column-major


def _pose_from_keyframe(position, quat_xyzw) -> np.ndarray:
    T = np.eye(4)
    R = np.empty(9)
    x, y, z, w = quat_xyzw
    mujoco.mju_quat2Mat(R, np.array([w, x, y, z]))
    T[:3, :3], T[:3, 3] = R.reshape(3, 3), position
    return T


def _array(attr) -> np.ndarray:
    """A packed three.js buffer attribute (umsgpack Ext, column-major `itemSize` rows) -> (n, itemSize)."""
    dtype = np.float32 if attr["type"] == "Float32Array" else np.uint32
    return np.frombuffer(attr["array"].data, dtype=dtype).reshape(-1, attr["itemSize"])


def _meshcat_points(cmd: dict, T_world_node: np.ndarray) -> np.ndarray:
    """Characteristic points of meshcat's object, in the world: T_world_node @ object matrix @ geometry."""
    obj = cmd["object"]
    geometry = obj["geometries"][0]
    T = T_world_node @ _matrix_from_js(obj["object"]["matrix"])
    kind = geometry["type"]
    if kind == "BoxGeometry":  # full lengths along x, y, z
        half = np.array([geometry["width"], geometry["height"], geometry["depth"]]) / 2
        local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    elif kind == "SphereGeometry":  # centre and the six poles
        r = geometry["radius"]
        local = np.vstack([np.zeros(3), r * np.eye(3), -r * np.eye(3)])
    elif kind == "CylinderGeometry":  # along Y: the two cap centres and a rim point of each
        h, r = geometry["height"] / 2, geometry["radiusTop"]
        local = np.array([[0, h, 0], [0, -h, 0], [r, h, 0], [0, -h, r]])
    else:  # BufferGeometry: the vertices
        local = _array(geometry["data"]["attributes"]["position"]).astype(float)
    return local @ T[:3, :3].T + T[:3, 3]


def _mujoco_points(model, data, i: int) -> np.ndarray | None:
    """The same points from MuJoCo's pose and size, by MuJoCo's conventions."""
    p, R, size = data.geom_xpos[i], data.geom_xmat[i].reshape(3, 3), model.geom_size[i]
    kind = G(int(model.geom_type[i]))
    if kind in (G.mjGEOM_BOX, G.mjGEOM_PLANE):
        half = size.copy()
        if kind == G.mjGEOM_PLANE:  # a thin box under the plane's surface
            half[2] = ms.PLANE_THICKNESS / 2
            p = p - R[:, 2] * half[2]
        local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    elif kind == G.mjGEOM_SPHERE:
        r = size[0]
        local = np.vstack([np.zeros(3), r * np.eye(3), -r * np.eye(3)])
    elif kind == G.mjGEOM_ELLIPSOID:
        local = np.vstack([np.zeros(3), np.diag(size), -np.diag(size)])
    elif kind == G.mjGEOM_CYLINDER:  # along Z: cap centres at +-half-height, rim points at the radius
        r, h = size[0], size[1]
        local = np.array([[0, 0, h], [0, 0, -h], [r, 0, h], [0, -r, -h]])
    else:
        return None  # meshes and capsules: checked by their vertices below
    return local @ R.T + p


def _check_geom(model, data, i: int, cmd: dict, T_world_node: np.ndarray) -> None:
    got = _meshcat_points(cmd, T_world_node)
    expected = _mujoco_points(model, data, i)
    kind = G(int(model.geom_type[i]))
    if expected is not None:
        np.testing.assert_allclose(got, expected, atol=1e-9, err_msg=model.geom(i).name)
    elif kind == G.mjGEOM_CAPSULE:  # every vertex within the radius of the axis segment, the ends touched
        p, axis, (r, h) = data.geom_xpos[i], data.geom_xmat[i].reshape(3, 3)[:, 2], model.geom_size[i][:2]
        along = (got - p) @ axis
        nearest = p + np.clip(along, -h, h)[:, None] * axis
        np.testing.assert_allclose(np.linalg.norm(got - nearest, axis=1), r, atol=1e-6)
        np.testing.assert_allclose([along.min(), along.max()], [-h - r, h + r], atol=1e-6)
    else:  # mesh: the compiled vertices in the geom frame are MuJoCo's world vertices
        v0, nv = model.mesh_vertadr[model.geom_dataid[i]], model.mesh_vertnum[model.geom_dataid[i]]
        R = data.geom_xmat[i].reshape(3, 3)
        world = model.mesh_vert[v0 : v0 + nv] @ R.T + data.geom_xpos[i]
        np.testing.assert_allclose(got, world, atol=1e-6)


def _commands_by_path(commands: list[dict]) -> dict[str, dict]:
    return {c["path"]: c for c in commands if c["type"] == "set_object"}


@pytest.fixture(scope="module")
def all_types():
    return _all_types_scene()


def test_every_geom_type_lands_on_mujocos_pose_and_extent(all_types):
    model, data = all_types
    ids = ms.visible_geoms(model)
    assert {model.geom(i).name for i in ids} == {
        "plane", "box", "sphere", "capsule", "cylinder", "ellipsoid", "mesh"
    }  # fmt: skip
    cmds = _commands_by_path(ms.scene_commands(model))
    for i in ids:
        _check_geom(model, data, i, cmds[ms.geom_path(model, i)], ms.geom_pose(model, data, i))
        # the pure transform is the node pose times the object matrix
        obj_matrix = _matrix_from_js(cmds[ms.geom_path(model, i)]["object"]["object"]["matrix"])
        np.testing.assert_allclose(
            ms.meshcat_world_transform(model, data, i), ms.geom_pose(model, data, i) @ obj_matrix, atol=1e-12
        )


def test_mesh_lands_on_the_users_vertices_despite_recentring(all_types):
    model, data = all_types
    i = model.geom("mesh").id
    cmd = _commands_by_path(ms.scene_commands(model))[ms.geom_path(model, i)]
    got = _meshcat_points(cmd, ms.geom_pose(model, data, i))
    expected = _user_mesh_world(model, data)
    distances = np.linalg.norm(got[:, None] - expected[None], axis=2).min(axis=1)
    assert len(got) == len(expected) and distances.max() < 1e-5


def test_keyframes_land_on_the_geoms_at_every_frame(all_types):
    """Through the animation track (position + xyzw quaternion), not only the pure function."""
    model, _ = all_types
    ids = ms.visible_geoms(model)
    poses, datas = [], []
    for angle in (0.0, 0.7, -1.3):
        d = mujoco.MjData(model)
        d.qpos[0] = angle
        mujoco.mj_forward(model, d)
        datas.append(d)
        poses.append(ms.frame_poses(model, d, ids))
    anim = ms.animation_command(model, np.stack(poses), fps=5)
    cmds = _commands_by_path(ms.scene_commands(model))
    for track_set, i in zip(anim["animations"], ids, strict=True):
        assert track_set["path"] == ms.geom_path(model, i)
        pos, quat = (t["keys"] for t in track_set["clip"]["tracks"])
        for t, d in enumerate(datas):
            T = _pose_from_keyframe(pos[t]["value"], quat[t]["value"])
            _check_geom(model, d, i, cmds[track_set["path"]], T)


def test_bridge_scene_geoms_land_on_mujocos_poses(bridge):
    model, data = bridge.model, bridge.data
    ids = ms.visible_geoms(model)
    assert len(ids) >= 20  # table, legs, arm links, fingers, objects
    kinds = {int(model.geom_type[i]) for i in ids}
    assert {int(G.mjGEOM_BOX), int(G.mjGEOM_CYLINDER), int(G.mjGEOM_CAPSULE), int(G.mjGEOM_MESH)} <= kinds
    cmds = _commands_by_path(ms.scene_commands(model))
    for i in ids:
        _check_geom(model, data, i, cmds[ms.geom_path(model, i)], ms.geom_pose(model, data, i))
        r, g, b, a = model.geom_rgba[i]
        material = cmds[ms.geom_path(model, i)]["object"]["materials"][0]
        color = material["color"]
        channels = np.array([color >> 16, (color >> 8) & 255, color & 255])
        np.testing.assert_allclose(channels / 255, [r, g, b], atol=0.5 / 255 + 1e-6)
        assert material["opacity"] == pytest.approx(a)


def test_non_finite_pose_is_rejected_before_a_file_is_written(all_types, tmp_path):
    model, data = all_types
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    d.geom_xpos[model.geom("capsule").id, 1] = np.nan
    with pytest.raises(SceneError, match="capsule"):
        ms.frame_poses(model, d)
    poses = np.stack([ms.frame_poses(model, data)] * 3)
    poses[2, 1, 0, 3] = np.inf
    out = tmp_path / "sub" / "ep.html"
    with pytest.raises(SceneError, match="frame 2"):
        ms.export_html(model, poses, out, fps=5)
    assert not out.exists() and not out.parent.exists()


@pytest.fixture(scope="module")
def exported(bridge, tmp_path_factory):
    """A short Bridge episode exported from poses, with the poses the page must hold."""
    model, data = bridge.model, bridge.data
    action = np.zeros(C.ACTION_DIM, dtype=np.float32)
    action[C.ACTION_NAMES.index("dz")] = -0.02
    poses = [ms.frame_poses(model, data)]
    for _ in range(5):
        bridge.step(action)
        poses.append(ms.frame_poses(model, data))
    path = tmp_path_factory.mktemp("html") / "ep.html"
    stats = ms.export_html(
        model, np.stack(poses), path, fps=5, title="t", instruction="put <carrot> on plate"
    )
    return model, np.stack(poses), path, stats


def test_html_embeds_geometry_and_one_keyframe_per_frame(exported):
    model, poses, path, stats = exported
    page = path.read_text()
    commands = ms.decode_commands(page)
    ids = ms.visible_geoms(model)
    assert set(_commands_by_path(commands)) == {ms.geom_path(model, i) for i in ids}
    (anim,) = [c for c in commands if c["type"] == "set_animation"]
    assert len(anim["animations"]) == len(ids) and stats.frames == len(poses) == 6
    for g, track_set in enumerate(anim["animations"]):
        assert track_set["clip"]["fps"] == 5
        for track in track_set["clip"]["tracks"]:
            times = [k["time"] for k in track["keys"]]
            assert len(times) == len(poses) and np.all(np.diff(times) > 0)
        pos, quat = (t["keys"] for t in track_set["clip"]["tracks"])
        for t in range(len(poses)):
            np.testing.assert_allclose(
                _pose_from_keyframe(pos[t]["value"], quat[t]["value"]), poses[t, g], atol=1e-9
            )
    assert "put &lt;carrot&gt; on plate" in page  # the caption, escaped


def test_export_needs_no_network_and_no_server(bridge, tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("export_html opened a connection or started a process")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(subprocess, "Popen", refuse)
    path = tmp_path / "ep.html"
    ms.export_html(bridge.model, np.stack([ms.frame_poses(bridge.model, bridge.data)] * 2), path, fps=5)
    page = path.read_text()
    assert "<script src" not in page and "fetch(" not in page.split("<script id=")[-1]
    # No address anywhere in the page (viewer included) but XML namespace names, which are never fetched.
    urls = set(re.findall(r"https?://[\w./-]+", page))
    assert urls <= {"http://www.w3.org/1999/xhtml", "http://www.w3.org/2000/svg"}, urls


def test_export_from_stored_states_equals_export_from_poses(bridge, tmp_path):
    model, data = bridge.model, bridge.data
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    from_states = ms.poses_from_states(model, np.stack([state, state]))
    np.testing.assert_allclose(from_states[0], ms.frame_poses(model, data), atol=1e-9)


def test_live_server_answers_and_frees_its_port_on_close(all_types):
    model, data = all_types
    scene = ms.LiveScene(model, instruction="look")
    try:
        with urllib.request.urlopen(scene.url, timeout=10) as response:
            assert response.status == 200 and b"MeshCat" in response.read()
        scene.update(data)
        port = urllib.request.urlparse(scene.url).port
        process = scene.server_process
        assert process.poll() is None
    finally:
        scene.close()
    assert process.poll() is not None
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=2):
        pass
