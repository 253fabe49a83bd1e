"""The reader: round trips, random access, action chunks with terminal padding, and file faults."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from tiny_dataset import LENGTHS, TINY_SPEC, write_tiny_dataset

from onevla.errors import DataError
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.check import check_dataset
from onevla.sim.data.reader import DatasetReader

CAM = S.IMAGE_PREFIX + C.CAM_WRIST
DATA_1 = "data/chunk-000/file-001.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny dataset (episodes: mani, navi, mani) and the frames written, for read-only tests."""
    root = tmp_path_factory.mktemp("tiny")
    frames = write_tiny_dataset(root, task_types=(C.TASK_MANI, C.TASK_NAVI, C.TASK_MANI))
    return root, frames


def test_episode_round_trips_every_feature(tiny):
    root, written = tiny
    reader = DatasetReader(root)
    assert (reader.num_episodes, reader.num_frames) == (3, sum(LENGTHS))
    for i, frames in enumerate(written):
        episode = reader.episode(i)
        for key in TINY_SPEC.frame_keys():
            expected = [f[key] for f in frames]
            if isinstance(expected[0], str):
                assert episode[key] == expected, key
            else:
                assert episode[key].dtype == expected[0].dtype, key
                np.testing.assert_array_equal(episode[key], np.stack(expected), err_msg=key)
        assert episode[S.FRAME_INDEX].tolist() == list(range(len(frames)))
        np.testing.assert_allclose(episode[S.TIMESTAMP], np.arange(len(frames)) / TINY_SPEC.fps, atol=1e-6)
    assert reader.episodes[1][S.EP_SCENE]["episode_seed"] == 1  # the JSON columns come back decoded
    assert reader.episodes[1][S.EP_METRICS] == {"success": True, "elapsed_steps": 1}


def test_random_access_frame_equals_the_episode_row(tiny):
    root, _ = tiny
    reader = DatasetReader(root)
    episodes = [reader.episode(i) for i in range(reader.num_episodes)]
    for index in range(reader.num_frames):
        frame = reader.frame(index)
        episode = episodes[frame[S.EPISODE_INDEX]]
        t = frame[S.FRAME_INDEX]
        assert episode[S.INDEX][t] == index
        for key, values in episode.items():
            if isinstance(values, list):
                assert frame[key] == values[t], key
            else:
                np.testing.assert_array_equal(frame[key], values[t], err_msg=key)
    with pytest.raises(IndexError):
        reader.frame(reader.num_frames)


def test_images_can_be_read_undecoded(tiny):
    root, written = tiny
    data = DatasetReader(root).episode(0, decode_images=False)[CAM]
    assert isinstance(data[0], bytes) and data[0][:4] == b"\x89PNG" and len(data) == len(written[0])


@pytest.mark.parametrize(("episode_index", "task_type"), [(0, C.TASK_MANI), (1, C.TASK_NAVI)])
def test_chunk_past_the_end_is_padded_with_the_terminal_action(tiny, episode_index, task_type):
    root, written = tiny
    reader = DatasetReader(root)
    last = reader.episodes[episode_index][S.EPISODES_TO] - 1
    actions, mask = reader.action_chunk(last, horizon=5)
    assert actions.shape == (5, C.ACTION_DIM) and actions.dtype == np.float32
    assert mask.tolist() == [True, False, False, False, False]
    np.testing.assert_array_equal(actions[0], written[episode_index][-1][S.ACTION])
    terminal = np.zeros(C.ACTION_DIM, np.float32)
    if task_type == C.TASK_NAVI:
        terminal[C.NAV_STOP_INDEX] = 1.0  # STOP
    else:
        terminal[C.GRIPPER_INDEX] = C.GRIPPER_CLOSED  # zero deltas, the last gripper command
    np.testing.assert_array_equal(actions[1:], np.tile(terminal, (4, 1)))


def test_chunk_inside_an_episode_holds_the_next_actions(tiny):
    root, written = tiny
    reader = DatasetReader(root)
    start = reader.episodes[1][S.EPISODES_FROM]
    actions, mask = reader.action_chunk(start + 2, horizon=3)
    assert mask.all()
    np.testing.assert_array_equal(actions, np.stack([f[S.ACTION] for f in written[1][2:5]]))
    actions, mask = reader.action_chunk(start + 5, horizon=4)  # 7 frames: 2 real, 2 padded
    assert mask.tolist() == [True, True, False, False]


def test_horizon_below_one_is_refused(tiny):
    with pytest.raises(ValueError, match="horizon must be >= 1; got 0"):
        DatasetReader(tiny[0]).action_chunk(0, horizon=0)


def test_vqa_rows_carry_episode_and_global_index(tiny):
    root, _ = tiny
    reader = DatasetReader(root)
    rows = reader.vqa()
    assert len(rows) == reader.info["onevla"]["total_vqa"] == 3 + 4 + 2
    for row in rows:
        ep = reader.episodes[row[S.EPISODE_INDEX]]
        assert row[S.INDEX] == ep[S.EPISODES_FROM] + row[S.VQA_FRAME_INDEX]
    assert {r[S.EPISODE_INDEX] for r in reader.vqa(2)} == {2}


def test_stats_are_loaded_as_arrays(tiny):
    stats = DatasetReader(tiny[0]).stats
    assert stats[S.ACTION]["mean"].shape == (C.ACTION_DIM,) and stats[CAM]["std"].shape == (3, 1, 1)
    assert stats[S.STATE]["count"].tolist() == [sum(LENGTHS)]
    assert S.COT not in stats and S.TASK_TYPE not in stats


# --- faults: damaged files, missing or other codebase_version -----------------------------------------------
def test_missing_info_json_is_an_error_naming_it(tmp_path):
    with pytest.raises(DataError, match=r"meta/info.json: no such file"):
        DatasetReader(tmp_path)


@pytest.mark.parametrize(
    ("version", "message"),
    [(None, "has no codebase_version; this reader needs codebase_version 'v3.0'"),
     ("v2.1", "codebase_version is 'v2.1', this reader needs 'v3.0'")],
)  # fmt: skip
def test_codebase_version_missing_or_different_is_refused(tmp_path, version, message):
    write_tiny_dataset(tmp_path, lengths=(3,))
    path = tmp_path / S.INFO_PATH
    info = json.loads(path.read_text())
    if version is None:
        del info["codebase_version"]
    else:
        info["codebase_version"] = version
    path.write_text(json.dumps(info))
    with pytest.raises(DataError, match=message):
        DatasetReader(tmp_path)


@pytest.mark.parametrize("damage", ["truncate", "flip_bytes"])
@pytest.mark.parametrize("rel", [DATA_1, EPISODES_FILE, S.TASKS_PATH])
def test_damaged_parquet_is_an_error_naming_the_file(tmp_path, rel, damage):
    write_tiny_dataset(tmp_path)
    path = tmp_path / rel
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:  # flip bytes of the first data page (the page checksums catch what the decoder would not)
        for k in range(24, 28):
            data[k] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match=rf"{path}: unreadable parquet"):
        DatasetReader(tmp_path).episode(1)


@pytest.mark.parametrize("count", ["absent", []])
def test_stats_json_with_a_broken_count_is_an_error_naming_the_file(tmp_path, count):
    write_tiny_dataset(tmp_path, lengths=(3,))
    path = tmp_path / S.STATS_PATH
    stats = json.loads(path.read_text())
    if count == "absent":
        del stats[S.STATE]["count"]
    else:
        stats[S.STATE]["count"] = count
    path.write_text(json.dumps(stats))
    expected = rf"{path}: feature 'observation.state': count .*, expected \[total_frames\]"
    with pytest.raises(DataError, match=expected):
        DatasetReader(tmp_path)


def test_episodes_row_with_invalid_json_is_an_error_naming_the_file(tmp_path):
    write_tiny_dataset(tmp_path, lengths=(3,))
    path = tmp_path / EPISODES_FILE
    table = pq.read_table(path)
    i = table.schema.get_field_index(S.EP_SCENE)
    table = table.set_column(i, table.schema.field(i), pa.array(["{not json"], table.schema.field(i).type))
    pq.write_table(table, path)
    with pytest.raises(DataError, match=rf"{tmp_path / S.EPISODES_DIR}: episode 0: {S.EP_SCENE} is not JSON"):
        DatasetReader(tmp_path)


def test_reader_ignores_what_info_json_does_not_count(tmp_path):
    write_tiny_dataset(tmp_path)
    path = tmp_path / S.INFO_PATH
    info = json.loads(path.read_text())
    info.update(total_episodes=2, total_frames=LENGTHS[0] + LENGTHS[1], total_tasks=2)
    path.write_text(json.dumps(info))
    reader = DatasetReader(tmp_path)
    assert (reader.num_episodes, reader.num_frames) == (2, 12)
    with pytest.raises(IndexError):
        reader.episode(2)


def test_files_packing_several_episodes_read_as_well(tmp_path):
    """LeRobot's own writer packs episodes into one data file; the reader follows each episode's
    data/file_index and dataset_from_index, so such a file reads the same as ours."""
    written = write_tiny_dataset(tmp_path)
    data = tmp_path / "data/chunk-000"
    packed = pa.concat_tables([pq.read_table(data / f"file-00{i}.parquet") for i in (0, 1)])
    pq.write_table(packed, data / "file-000.parquet")
    (data / "file-001.parquet").unlink()
    episodes_file = tmp_path / EPISODES_FILE
    rows = pq.read_table(episodes_file)
    file_index = rows.schema.get_field_index(S.EPISODES_DATA_FILE)
    rows = rows.set_column(file_index, S.EPISODES_DATA_FILE, pa.array([0, 0, 2], pa.int64()))
    pq.write_table(rows, episodes_file)
    reader = DatasetReader(tmp_path)
    np.testing.assert_array_equal(reader.episode(1)[CAM], np.stack([f[CAM] for f in written[1]]))
    np.testing.assert_array_equal(reader.frame(6)[S.STATE], written[1][1][S.STATE])
    assert reader.action_chunk(11, 2)[1].tolist() == [True, False]
    assert check_dataset(tmp_path) == []


def test_info_json_counting_more_frames_than_the_episodes_hold_is_a_clear_error(tmp_path):
    import json as _json

    write_tiny_dataset(tmp_path)
    info_path = tmp_path / S.INFO_PATH
    info = _json.loads(info_path.read_text())
    info["total_frames"] += 10
    info_path.write_text(_json.dumps(info))
    with pytest.raises(DataError, match="lengths sum to"):
        DatasetReader(tmp_path)


def test_reader_cache_reads_each_data_file_once_for_random_access(tmp_path, monkeypatch):
    import onevla.sim.data.reader as reader_module

    write_tiny_dataset(tmp_path / "ds")
    calls = []
    real = reader_module.read_parquet
    monkeypatch.setattr(
        reader_module, "read_parquet", lambda path, columns=None: calls.append(path) or real(path, columns)
    )
    cached = DatasetReader(tmp_path / "ds", cache_bytes=1 << 30)
    calls.clear()
    frames = [cached.frame(i) for i in (0, 6, 1, 7, 2, 8)]  # alternating between two episodes' files
    assert len(calls) == 2
    uncached = DatasetReader(tmp_path / "ds")
    calls.clear()
    again = [uncached.frame(i) for i in (0, 6, 1, 7, 2, 8)]
    assert len(calls) == 6  # the default keeps only the last file
    for a, b in zip(frames, again, strict=True):
        assert a[S.FRAME_INDEX] == b[S.FRAME_INDEX] and np.array_equal(a[S.STATE], b[S.STATE])
