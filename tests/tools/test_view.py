"""`onevla view`: config checks, the live server's lifetime, and HTML export from a rollout and a dataset."""

import socket
from urllib.parse import urlparse

import pytest

from onevla.errors import ConfigError
from onevla.sim import meshcat_scene as ms
from onevla.tools.view import ViewConfig, view_main

TASK = "PutCarrotOnPlate"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One recorded expert episode (the generator, small images, no VQA)."""
    from onevla.sim.data.generate import GenerateConfig, generate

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
        ({"task": TASK, "policy": "oracle"}, "unknown policy"),
        ({"task": TASK, "html": "out.png"}, ".html"),
        ({"dataset": "/nonexistent/dataset"}, "meta/info.json"),
    ],
)
def test_invalid_view_config_is_a_clear_error(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        ViewConfig(**kwargs)


def test_env_id_and_task_name_are_both_accepted():
    ViewConfig(task=TASK)
    ViewConfig(task="OneVLA/WidowX-PutCarrotOnPlate-v0")


def test_rollout_to_html_creates_the_missing_parent_folder(tmp_path):
    out = tmp_path / "new" / "deeper" / "ep.html"
    result = view_main(ViewConfig(task=TASK, steps=4, html=str(out)))
    assert out.is_file() and result["frames"] == 5  # the reset state and one per step
    (anim,) = [c for c in ms.decode_commands(out.read_text()) if c["type"] == "set_animation"]
    assert all(len(track["keys"]) == 5 for a in anim["animations"] for track in a["clip"]["tracks"])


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
