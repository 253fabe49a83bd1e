"""The navigation view in meshcat (the house from above, the paths, the egocentric frames) and
`export_episode`, the one page export for an episode of any suite: it reads the env without changing it,
rejects a bad state before writing, and writes a page that needs no network and no server."""

import re
import socket
import subprocess

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from onevla.errors import SceneError
from onevla.sim import contracts as C
from onevla.sim.registry import SUITES
from onevla.sim.viewer import nav as mn
from onevla.sim.viewer import scene as ms

BRIDGE_ID = "OneVLA/WidowX-PutCarrotOnPlate-v0"
NAV_ID = "OneVLA/Nav-R2R-v0"


def _strip_uuids(value):
    """A decoded command without meshcat's random uuids (and the uuid references to geometry/material)."""
    if isinstance(value, dict):
        return {k: _strip_uuids(v) for k, v in value.items() if k not in ("uuid", "geometry", "material")}
    if isinstance(value, list):
        return [_strip_uuids(v) for v in value]
    return value


def _physics_state(model, data) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    return state


def test_export_episode_of_a_manipulation_env_writes_what_export_html_writes(bridge, tmp_path):
    model, data = bridge.model, bridge.data
    states = [_physics_state(model, data)] * 2
    ms.export_html(model, np.stack(states), tmp_path / "direct.html", fps=5, title="t", instruction="i")
    stats = mn.export_episode(bridge, states, tmp_path / "episode.html", fps=5, title="t", instruction="i")
    direct, episode = ((tmp_path / n).read_text() for n in ("direct.html", "episode.html"))
    assert stats.frames == 2 and mn.decode_ego_frames(episode) == []
    assert _strip_uuids(ms.decode_commands(direct)) == _strip_uuids(ms.decode_commands(episode))
    assert mn.navigation_view(bridge) is None


@pytest.fixture(scope="module")
def nav_episode():
    """A navigation env after a few random commands, and the full-physics state of each frame."""
    env = gym.make(NAV_ID, image_size=56)
    env.reset(seed=5)
    base = env.unwrapped
    states = [base.physics_state()]
    rng = np.random.default_rng(0)
    for _ in range(4):
        action = np.zeros(C.ACTION_DIM, dtype=np.float32)
        action[C.NAV_SLICE][rng.integers(3)] = 1.0  # FORWARD, TURN_LEFT or TURN_RIGHT
        env.step(action)
        states.append(base.physics_state())
    yield env, np.stack(states)
    env.close()


def test_navigation_export_reads_the_env_without_changing_it(nav_episode, tmp_path):
    env, states = nav_episode
    base = env.unwrapped
    before = base.physics_state()
    image_before = base.render_camera(C.CAM_EGO)
    stats = mn.export_episode(env, states, tmp_path / "nav.html", ego_size=28)
    assert stats.frames == len(states) == len(mn.decode_ego_frames(stats.path.read_text()))
    np.testing.assert_array_equal(base.physics_state(), before)  # the env's data is where it was
    np.testing.assert_array_equal(base.render_camera(C.CAM_EGO), image_before)  # renderer as before


def test_navigation_export_rejects_a_non_finite_state_before_writing(nav_episode, tmp_path):
    env, states = nav_episode
    bad = states.copy()
    bad[2, 1:4] = np.nan  # after the time: the first qpos values, the base's free-joint position
    out = tmp_path / "sub" / "nav.html"
    with pytest.raises(SceneError, match="frame 2"):
        mn.export_episode(env, bad, out, ego_size=28)
    with pytest.raises(SceneError, match="at least one frame"):
        mn.export_episode(env, [], out)
    assert not out.exists() and not out.parent.exists()


def test_navigation_view_needs_a_reset_env():
    env = gym.make(NAV_ID, image_size=56)
    try:
        with pytest.raises(SceneError, match="reset"):
            mn.navigation_view(env)
    finally:
        env.close()


def test_band_mesh_covers_its_polyline_and_draws_a_lone_point_as_a_dot():
    polyline = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 2.0]])  # a repeated point is skipped
    vertices, faces = mn.band_mesh(polyline, half_width=0.1, z=0.03)
    assert np.all(vertices[:, 2] == 0.03) and faces.max() < len(vertices)
    # Every vertex is within the half width of the polyline, and the band reaches both ends.
    to_first = np.hypot(vertices[:, 0] - np.clip(vertices[:, 0], 0, 1), vertices[:, 1])
    to_second = np.hypot(vertices[:, 0] - 1, vertices[:, 1] - np.clip(vertices[:, 1], 0, 2))
    assert np.minimum(to_first, to_second).max() <= 0.1 + 1e-9
    assert vertices[:, 0].min() == pytest.approx(-0.1) and vertices[:, 1].max() == pytest.approx(2.1)
    dot, dot_faces = mn.band_mesh(np.array([[2.0, 3.0], [2.0, 3.0]]), half_width=0.05, z=0.0)
    assert len(dot_faces) == mn.DISC_SIDES and np.hypot(*(dot[:, :2] - [2, 3]).T).max() == pytest.approx(0.05)


@pytest.mark.parametrize("suite", list(SUITES))
def test_export_of_every_suite_needs_no_network_and_no_server(suite, tmp_path, monkeypatch):
    """The first env of each suite, reset and stepped once, exported with connections and processes refused
    (the env is built before the refusal: only the export is under test)."""
    spec = SUITES[suite]
    navigation = spec.task_type == C.TASK_NAVI
    camera = C.CAM_EGO if navigation else C.CAM_THIRD_PERSON
    env = gym.make(spec.env_ids[0], image_size=56, cameras=(camera,))
    try:
        env.reset(seed=0)
        states = [env.unwrapped.physics_state()]
        action = np.zeros(C.ACTION_DIM, dtype=np.float32)  # Bridge: stay; navigation: FORWARD
        if navigation:
            action[C.NAV_SLICE][0] = 1.0
        env.step(action)
        states.append(env.unwrapped.physics_state())

        def refuse(*args, **kwargs):
            raise AssertionError("export_episode opened a connection or started a process")

        monkeypatch.setattr(socket.socket, "connect", refuse)
        monkeypatch.setattr(socket.socket, "connect_ex", refuse)
        monkeypatch.setattr(subprocess, "Popen", refuse)
        stats = mn.export_episode(env, np.stack(states), tmp_path / "ep.html", ego_size=16)
    finally:
        env.close()
    page = stats.path.read_text()
    assert stats.path.is_file() and stats.frames == 2
    assert len(mn.decode_ego_frames(page)) == (2 if navigation else 0)  # a navigation page, or not
    assert "<script src" not in page and "fetch(" not in page.split("<script id=")[-1]
    # No address anywhere in the page (viewer included) but XML namespace names, which are never fetched.
    urls = set(re.findall(r"https?://[\w./-]+", page))
    assert urls <= {"http://www.w3.org/1999/xhtml", "http://www.w3.org/2000/svg"}, urls
