"""`onevla generate --suite r2r|rxr`: navigation datasets through the same writer; they check, and an episode
replays from its stored states and scene description to the stored images."""

import json

import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.check import check_dataset
from onevla.sim.data.reader import DatasetReader
from onevla.sim.nav.vqa import NAV_VQA_TYPES
from onevla.sim.recording.generate import GenerateConfig, generate
from onevla.sim.recording.replay import replay_episode


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("nav") / "r2r"
    config = GenerateConfig(suite="r2r", episodes=2, seed=3, out=str(root), image_size=56, p_random=0.2,
                            progress=False)  # fmt: skip
    report = generate(config)
    return root, config, report


def test_generated_navigation_dataset_checks(dataset):
    root, _, report = dataset
    assert report["written"] == 2 and check_dataset(root) == []
    reader = DatasetReader(root)
    assert reader.fps == 1 and reader.info["robot_type"] == "diffdrive"
    assert (
        json.loads((root / "meta" / "generation.json").read_text())["config"]["max_steps"] == C.NAV_MAX_STEPS
    )


def test_frames_hold_one_hot_labels_stop_last_and_the_executed_command(dataset):
    reader = DatasetReader(dataset[0])
    for i in range(reader.num_episodes):
        ep = reader.episode(i, decode_images=False)
        labels, executed = ep[S.ACTION], ep[S.ACTION_EXECUTED]
        assert np.all(labels[:, C.NAV_SLICE].sum(axis=1) == 1) and not labels[:, C.MANI_SLICE].any()
        assert labels[-1, C.NAV_STOP_INDEX] == 1 and labels[:-1, C.NAV_STOP_INDEX].sum() == 0
        assert np.array_equal(np.ravel(ep[S.ACTION_NATIVE]), labels[:, C.NAV_SLICE].argmax(axis=1))
        assert (labels != executed).any()  # p_random = 0.2: some commands were random
        assert set(ep[S.TASK_TYPE]) == {C.TASK_NAVI} and all(c.startswith("I am in") for c in ep[S.COT])
        scene = reader.episodes[i][S.EP_SCENE]
        assert {"config", "episode_seed", "house", "episode", "instruction"} <= set(scene)
        assert reader.episodes[i][S.EP_METRICS][C.INFO_SUCCESS]
    chunk, mask = reader.action_chunk(reader.num_frames - 1, 3)  # padded past the end with STOP
    assert mask.tolist() == [True, False, False] and chunk[1:, C.NAV_STOP_INDEX].tolist() == [1, 1]


def test_frames_hold_where_the_path_runs_in_the_image(dataset):
    reader = DatasetReader(dataset[0])
    assert reader.info["features"][S.KEYPOINTS]["names"] == list(C.NAV_KEYPOINT_NAMES)
    keypoints = reader.episode(0, decode_images=False)[S.KEYPOINTS]
    assert keypoints.shape[1] == len(C.NAV_KEYPOINT_NAMES) and np.all(np.abs(keypoints) <= 1)
    # At the goal every point is the goal, under the camera: the bottom of the image, or below it.
    np.testing.assert_allclose(keypoints[-1, 1::2], 1.0)
    assert len(np.unique(keypoints[:, 0::2].round(2), axis=0)) > 3  # the way on moves as the base turns


def test_vqa_rows_are_house_questions(dataset):
    rows = DatasetReader(dataset[0]).vqa()
    assert rows and {r[S.VQA_QUESTION_TYPE] for r in rows} <= set(NAV_VQA_TYPES)
    assert all(r[S.VQA_CAMERA] == C.CAM_EGO for r in rows)


def test_a_generated_navigation_episode_replays_to_its_images(dataset):
    reader = DatasetReader(dataset[0])
    replayed = replay_episode(reader, 1)
    stored = reader.episode(1)[S.IMAGE_PREFIX + C.CAM_EGO]
    assert np.array_equal(replayed[C.CAM_EGO], stored)


def test_rerun_skips_committed_episodes(dataset):
    _, config, _ = dataset
    assert generate(config)["attempted"] == 0
