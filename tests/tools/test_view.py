"""`onevla view`: config checks, the live server's lifetime, and HTML export from a rollout and a dataset,
for manipulation and navigation episodes."""

import io
import itertools
import socket
from urllib.parse import urlparse

import numpy as np
import pytest
from PIL import Image

from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.viewer import nav as mn
from onevla.sim.viewer import scene as ms
from onevla.tools.view import ViewConfig, view_main

TASK = "PutCarrotOnPlate"
NAV_TASK = "Nav-R2R"  # OneVLA/Nav-R2R-v0 without namespace and version
EGO_PX = 28  # [px] small egocentric frames keep the navigation tests fast


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One recorded expert episode (the generator, small images, no VQA)."""
    from onevla.sim.recording.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("ds")
    generate(
        GenerateConfig(
            tasks=(TASK,), episodes=1, out=str(root), image_size=56, vqa_per_frame=0, progress=False
        )
    )
    return root


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({}, "exactly one"),
        ({"task": TASK, "dataset": "x"}, "exactly one"),
        ({"task": "NoSuchTask"}, "unknown task"),
        ({"task": TASK, "episode": -1}, "episode"),
        ({"task": TASK, "steps": 0}, "steps"),
        ({"task": TASK, "seed": -2}, "seed"),
        ({"task": TASK, "split": "test"}, "split"),
        ({"task": NAV_TASK, "split": "benchmark"}, "split"),  # a Bridge split
        ({"task": NAV_TASK, "ego_size": 8}, "ego_size"),
        ({"task": TASK, "policy": "oracle"}, "unknown policy"),
        ({"task": TASK, "html": "out.png"}, ".html"),
        ({"dataset": "/nonexistent/dataset"}, "meta/info.json"),
    ],
)
def test_invalid_view_config_is_a_clear_error(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        ViewConfig(**kwargs)


def test_env_id_short_id_and_task_name_are_accepted_and_each_suite_takes_its_own_splits():
    ViewConfig(task=TASK)
    ViewConfig(task="OneVLA/WidowX-PutCarrotOnPlate-v0")
    ViewConfig(task="WidowX-PutCarrotOnPlate", split="benchmark")
    for task in ("OneVLA/Nav-R2R-v0", "Nav-R2R", "R2R", "Nav-RxR"):
        for split in ("train", "val_seen", "val_unseen"):
            ViewConfig(task=task, split=split)
    with pytest.raises(ConfigError, match="split"):
        ViewConfig(task=TASK, split="val_unseen")  # a navigation split is not Bridge's


@pytest.mark.parametrize("task", [TASK, "Franka-PutCarrotOnPlate"])
def test_rollout_to_html_creates_the_missing_parent_folder(tmp_path, task):
    """On either arm; the Franka's links are drawn from their visual meshes."""
    out = tmp_path / "new" / "deeper" / "ep.html"
    result = view_main(ViewConfig(task=task, steps=4, html=str(out)))
    assert out.is_file() and result["frames"] == 5  # the reset state and one per step
    (anim,) = [c for c in ms.decode_commands(out.read_text()) if c["type"] == "set_animation"]
    assert all(len(track["keys"]) == 5 for a in anim["animations"] for track in a["clip"]["tracks"])
    if task.startswith("Franka"):
        assert any(c.get("path", "").endswith("_link4_visual") for c in ms.decode_commands(out.read_text()))


def test_dataset_episode_replays_to_html_with_one_keyframe_per_stored_frame(dataset, tmp_path):
    from onevla.sim.data import schema as S
    from onevla.sim.data.reader import DatasetReader

    frames = DatasetReader(dataset).episodes[0][S.EPISODES_LENGTH]
    out = tmp_path / "replay.html"
    result = view_main(ViewConfig(dataset=str(dataset), episode=0, html=str(out)))
    assert result["frames"] == frames
    with pytest.raises(ConfigError, match="out of range"):
        view_main(ViewConfig(dataset=str(dataset), episode=1, html=str(out)))


def test_live_view_plays_the_episode_and_releases_the_port(capsys):
    result = view_main(ViewConfig(task=TASK, steps=3, realtime=False))
    assert result["frames"] == 4 and result["url"] in capsys.readouterr().out
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", urlparse(result["url"]).port), 2):
        pass


# --- navigation -------------------------------------------------------------------------------------------
def _set_objects(commands: list[dict]) -> dict[str, dict]:
    return {c["path"]: c for c in commands if c["type"] == "set_object"}


def _vertices(command: dict) -> np.ndarray:
    """The (V, 3) [m] vertices of a lowered triangle-mesh `set_object` (a packed float32 buffer)."""
    position = command["object"]["geometries"][0]["data"]["attributes"]["position"]
    return np.frombuffer(position["array"].data, dtype=np.float32).reshape(-1, 3).astype(float)


def _distance_to_polyline(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance [m] of each point (N, 2) to the polyline (K, 2)."""
    best = np.linalg.norm(points - polyline[0], axis=1)
    for a, b in itertools.pairwise(polyline):
        ab = b - a
        t = np.clip((points - a) @ ab / max(ab @ ab, 1e-12), 0, 1)
        best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * ab), axis=1))
    return best


def _assert_band_follows(command: dict, polyline: np.ndarray, half_width: float) -> None:
    """The band lies flat within `half_width` of the polyline, and every point of the polyline is drawn."""
    v = _vertices(command)
    assert np.ptp(v[:, 2]) < 1e-6 and 0 < v[0, 2] < 0.1  # flat, just above the floor
    assert _distance_to_polyline(v[:, :2], polyline).max() < half_width + 1e-4
    assert np.linalg.norm(polyline[:, None] - v[None, :, :2], axis=2).min(axis=1).max() < 1e-4


def _chassis_xy(commands: list[dict]) -> np.ndarray:
    """(T, 2) [m] the chassis geom's keyframe positions: where the base was at each frame."""
    (anim,) = [c for c in commands if c["type"] == "set_animation"]
    (track_set,) = [a for a in anim["animations"] if a["path"].endswith("_chassis")]
    position = track_set["clip"]["tracks"][0]
    assert position["name"] == ".position"
    return np.array([k["value"][:2] for k in position["keys"]])


def _jpeg(data: bytes) -> np.ndarray:
    image = Image.open(io.BytesIO(data))
    assert image.format == "JPEG"
    return np.asarray(image.convert("RGB"), dtype=np.int16)


@pytest.fixture(scope="module")
def nav_rollout_page(tmp_path_factory):
    """A 12-step expert navigation rollout (seed 0: it turns, then drives) exported to HTML; its episode."""
    from onevla.sim.nav.episodes import sample_episode

    out = tmp_path_factory.mktemp("nav_page") / "nav.html"
    result = view_main(ViewConfig(task=NAV_TASK, steps=12, html=str(out), ego_size=EGO_PX))
    _, episode = sample_episode("train", 0)  # the episode of reset(seed=0) on the train split
    return result, out.read_text(), episode


def test_view_html_of_a_navigation_rollout_shows_the_path_and_the_egocentric_frames(nav_rollout_page):
    result, page, episode = nav_rollout_page
    assert result["frames"] == 13  # the reset state and one per step
    commands = ms.decode_commands(page)
    objects = _set_objects(commands)
    _assert_band_follows(objects[mn.REFERENCE_PATH], episode.reference_path, mn.REFERENCE_HALF_WIDTH)
    taken_xy = _chassis_xy(commands)
    assert len(taken_xy) == 13 and np.linalg.norm(taken_xy[-1] - taken_xy[0]) > 0.4  # the base drove
    np.testing.assert_allclose(taken_xy[0], episode.start[:2], atol=1e-3)
    _assert_band_follows(objects[mn.TAKEN_PATH], taken_xy, mn.TAKEN_HALF_WIDTH + 1e-3)
    goal_disc = _vertices(objects[mn.GOAL_PATH])
    np.testing.assert_allclose(goal_disc[0, :2], episode.goal, atol=1e-6)
    # The egocentric frames: one JPEG per animation frame, at the asked size, not all the same picture.
    frames = [_jpeg(f) for f in mn.decode_ego_frames(page)]
    assert len(frames) == result["frames"] and frames[0].shape == (EGO_PX, EGO_PX, 3)
    assert max(np.abs(f - frames[0]).mean() for f in frames[1:]) > 5
    assert 'id="onevla-ego-image"' in page and 'data-fps="2.0"' in page  # the env's render_fps


def test_navigation_page_looks_at_the_house_from_above_and_animates_only_the_base(nav_rollout_page):
    _, page, _ = nav_rollout_page
    commands = ms.decode_commands(page)
    (position,) = [c for c in commands if c.get("property") == "position" and c["path"] == ms.CAMERA_PATH]
    x, up, minus_y = position["value"]  # the camera node is Y-up: world (x, y, z) -> (x, z, -y)
    assert up > 10 and abs(x) < 1e-9 and 0 < minus_y < 0.3 * up  # above, leaning towards +y
    (fov,) = [c for c in commands if c.get("property") == "fov"]
    assert fov["path"] == ms.CAMERA_PATH and fov["value"] == mn.TOP_VIEW_FOVY
    (anim,) = [c for c in commands if c["type"] == "set_animation"]
    animated = {a["path"] for a in anim["animations"]}
    placed = {c["path"] for c in commands if c["type"] == "set_transform" and c["path"] != ms.ROOT_PATH}
    drawn = {p for p in _set_objects(commands) if p.startswith(ms.GEOMS_PATH)}
    # Every drawn geom is either animated (the base's few) or placed once (the house's many).
    assert animated | placed == drawn and not animated & placed and len(animated) < 10 < len(placed)
    assert any(p.endswith("_chassis") for p in animated) and not any(p.endswith("_floor") for p in animated)


@pytest.fixture(scope="module")
def nav_dataset(tmp_path_factory):
    """One recorded R2R expert episode (no random commands, small images, no VQA)."""
    from onevla.sim.recording.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("nav_ds")
    config = GenerateConfig(suite="r2r", episodes=1, out=str(root), image_size=56, p_random=0.0,
                            vqa_per_frame=0, progress=False)  # fmt: skip
    assert generate(config)["written"] == 1
    return root


def test_view_html_of_a_navigation_dataset_episode_shows_its_path_and_its_recorded_views(
    nav_dataset, tmp_path
):
    from onevla.sim.data import schema as S
    from onevla.sim.data.reader import DatasetReader

    reader = DatasetReader(nav_dataset)
    scene = reader.episodes[0][S.EP_SCENE]
    stored = reader.episode(0)[S.IMAGE_PREFIX + C.CAM_EGO]  # (T, 56, 56, 3) the recorded egocentric views
    out = tmp_path / "nav_replay.html"
    result = view_main(ViewConfig(dataset=str(nav_dataset), episode=0, html=str(out), ego_size=56))
    page = out.read_text()
    commands = ms.decode_commands(page)
    objects = _set_objects(commands)
    assert result["frames"] == len(stored) == reader.episodes[0][S.EPISODES_LENGTH]
    reference = np.array(scene["episode"]["reference_path"])
    _assert_band_follows(objects[mn.REFERENCE_PATH], reference, mn.REFERENCE_HALF_WIDTH + 1e-4)
    taken_xy = _chassis_xy(commands)
    assert len(taken_xy) == len(stored)
    _assert_band_follows(objects[mn.TAKEN_PATH], taken_xy, mn.TAKEN_HALF_WIDTH + 1e-3)
    # The expert ends within the success radius of the goal, and so does the drawn path.
    assert np.linalg.norm(taken_xy[-1] - scene["episode"]["goal"]) < scene["config"]["success_radius"]
    # Frame k of the page is the view recorded at frame k (JPEG aside), not another frame's.
    frames = np.stack([_jpeg(f) for f in mn.decode_ego_frames(page)])
    assert frames.shape == stored.shape and 'data-fps="1.0"' in page  # the dataset's fps
    error = np.abs(frames[:, None] - stored[None].astype(np.int16)).mean(axis=(2, 3, 4))  # (T, T)
    assert np.all(np.diag(error) < 6) and np.all(np.diag(error) <= error.min(axis=1)) and error[0, -1] > 6


def test_live_view_of_a_navigation_episode_draws_the_paths_and_each_egocentric_frame(monkeypatch, capsys):
    sent = []
    send = ms.LiveScene.send

    def record(scene, command):
        sent.append(command)
        send(scene, command)

    monkeypatch.setattr(ms.LiveScene, "send", record)
    result = view_main(ViewConfig(task=NAV_TASK, steps=2, realtime=False, ego_size=EGO_PX))
    assert result["frames"] == 3 and result["url"] in capsys.readouterr().out
    paths = [c["path"] for c in sent if c["type"] == "set_object"]
    assert paths.count(mn.REFERENCE_PATH) == paths.count(mn.GOAL_PATH) == 1
    assert paths.count(mn.TAKEN_PATH) == paths.count(mn.EGO_PANEL_PATH) == 3  # re-sent each frame
    assert ms.INSTRUCTION_PATH not in paths  # the instruction is on the egocentric panel instead
    panels = [c for c in sent if c["path"] == mn.EGO_PANEL_PATH]
    pictures = [
        np.asarray(Image.open(io.BytesIO(_data_url_bytes(p["object"]["images"][0]["url"])))) for p in panels
    ]
    assert pictures[0].shape == (round(mn.PANEL_PX * mn.PANEL_ASPECT), mn.PANEL_PX, 3)
    views = [p[: mn.PANEL_PX].astype(int) for p in pictures]  # the frame, above the text
    assert np.abs(views[-1] - views[0]).mean() > 3  # the base turned: another view
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", urlparse(result["url"]).port), 2):
        pass


def _data_url_bytes(url: str) -> bytes:
    import base64

    assert url.startswith("data:image/png;base64,")
    return base64.b64decode(url.split(",", 1)[1])
