"""The writer: frame validation at encode time, the LeRobot v3 layout, atomic commits, resume, stats."""

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from tiny_dataset import LENGTHS, TINY_SPEC, episode_meta, random_frames, vqa_rows, write_tiny_dataset

from onevla.errors import DataError
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data import stats as stats_lib
from onevla.sim.data import writer as writer_module
from onevla.sim.data.check import check_dataset
from onevla.sim.data.reader import DatasetReader
from onevla.sim.data.writer import DatasetWriter, encode_episode

CAM = S.IMAGE_PREFIX + C.CAM_THIRD_PERSON


# --- validation at encode time: a bad frame is refused, naming the feature ----------------------------------
@pytest.mark.parametrize("key", TINY_SPEC.frame_keys())
def test_frame_missing_a_feature_is_refused_naming_it(key):
    frames = random_frames(4, seed=0)
    del frames[2][key]
    with pytest.raises(DataError, match=rf"frame 2: missing feature '{key}'"):
        encode_episode(TINY_SPEC, frames)


def test_frame_with_an_extra_feature_is_refused_naming_it():
    frames = random_frames(4, seed=0)
    frames[1]["observation.depth"] = np.zeros((28, 28), np.float32)
    with pytest.raises(DataError, match=r"frame 1: unexpected feature 'observation.depth'"):
        encode_episode(TINY_SPEC, frames)


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        (CAM, np.zeros((28, 28, 3), np.float64), r"expected uint8 \(28, 28, 3\); got float64"),
        (S.STATE, np.zeros(C.STATE_DIM, np.int64), r"expected float32 \(14,\); got int64"),
        (S.SIM_STATE, np.zeros(12, np.float32), r"expected float64 \(12,\); got float32"),
        (S.ACTION, [0.0] * C.ACTION_DIM, r"expected a numpy array float32 \(11,\); got list"),
        (S.COT, 3, r"expected str; got int"),
        (S.TASK_TYPE, "fly", r"expected one of \('navi', 'mani'\); got 'fly'"),
    ],
)
def test_frame_with_a_wrongly_typed_feature_is_refused(key, value, expected):
    frames = random_frames(4, seed=0)
    frames[3][key] = value
    with pytest.raises(DataError, match=rf"frame 3, feature '{key}': {expected}"):
        encode_episode(TINY_SPEC, frames)


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        (CAM, np.zeros((28, 28, 4), np.uint8), r"expected uint8 \(28, 28, 3\); got uint8 \(28, 28, 4\)"),
        (CAM, np.zeros((56, 56, 3), np.uint8), r"expected uint8 \(28, 28, 3\); got uint8 \(56, 56, 3\)"),
        (S.STATE, np.zeros(13, np.float32), r"expected float32 \(14,\); got float32 \(13,\)"),
        (S.ACTION, np.zeros((11, 1), np.float32), r"expected float32 \(11,\); got float32 \(11, 1\)"),
    ],
)
def test_frame_with_a_wrongly_shaped_feature_is_refused(key, value, expected):
    frames = random_frames(4, seed=0)
    frames[0][key] = value
    with pytest.raises(DataError, match=rf"frame 0, feature '{key}': {expected}"):
        encode_episode(TINY_SPEC, frames)


@pytest.mark.parametrize(("key", "bad"), [(S.STATE, np.nan), (S.ACTION, np.inf), (S.SIM_STATE, -np.inf)])
def test_non_finite_values_are_refused_at_encode(key, bad):
    frames = random_frames(4, seed=0)
    frames[2][key][1] = bad
    with pytest.raises(DataError, match=rf"frame 2, feature '{key}': non-finite value .* at dim 1"):
        encode_episode(TINY_SPEC, frames)


def test_an_episode_has_one_instruction():
    frames = random_frames(3, seed=0)
    frames[2][S.INSTRUCTION] = "something else"
    with pytest.raises(DataError, match=r"frame 2, 'instruction': 'something else' differs"):
        encode_episode(TINY_SPEC, frames)


def test_empty_episode_is_refused():
    with pytest.raises(DataError, match="at least one frame"):
        encode_episode(TINY_SPEC, [])


def test_meta_and_vqa_rows_are_validated(tmp_path):
    writer = DatasetWriter(tmp_path, TINY_SPEC)
    episode = encode_episode(TINY_SPEC, random_frames(4, seed=0))
    meta = episode_meta(0)
    with pytest.raises(DataError, match=r"missing \['onevla/seed'\]"):
        writer.write_episode(episode, {k: v for k, v in meta.items() if k != S.EP_SEED})
    with pytest.raises(DataError, match="this dataset is suite 'bridge'"):
        writer.write_episode(episode, {**meta, S.EP_SUITE: "nav"})
    with pytest.raises(DataError, match="'onevla/seed': expected int; got str"):
        writer.write_episode(episode, {**meta, S.EP_SEED: "0"})
    with pytest.raises(DataError, match=r"VQA row 0: frame_index 4 outside the episode \[0, 4\)"):
        writer.write_episode(episode, meta, [{**vqa_rows(4)[0], S.VQA_FRAME_INDEX: 4}])
    with pytest.raises(DataError, match="VQA row 0: expected exactly the keys"):
        writer.write_episode(episode, meta, [{S.VQA_FRAME_INDEX: 0, S.VQA_QUESTION: "?"}])
    assert writer.num_episodes == 0 and DatasetReader(tmp_path).num_episodes == 0


# --- layout ---------------------------------------------------------------------------------------------
def test_dataset_has_the_lerobot_v3_layout(tmp_path):
    write_tiny_dataset(tmp_path)
    info = json.loads((tmp_path / S.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, sum(LENGTHS), 2)
    assert info["splits"] == {"train": "0:3"} and info["fps"] == TINY_SPEC.fps
    assert info["data_path"] == S.DATA_PATH and info["video_path"] is None and info["chunks_size"] == 1000
    assert info["features"] == json.loads(json.dumps(TINY_SPEC.features()))
    assert info["onevla"] == {
        "suite": "bridge",
        "vqa_path": S.VQA_PATH,
        "total_vqa": 3 + 4 + 2,
        "image_encoding": "png",
    }

    data = pq.read_table(tmp_path / "data/chunk-000/file-001.parquet")
    assert data.column_names == list(TINY_SPEC.features())
    assert data.schema.field(CAM).type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert data.schema.field(S.STATE).type == pa.list_(pa.float32(), C.STATE_DIM)
    assert data.schema.field(S.SIM_STATE).type == pa.list_(pa.float64(), 12)
    assert data.schema.field(S.TIMESTAMP).type == pa.float32()
    assert data.schema.field(S.TASK_INDEX).type == pa.int64()
    assert data.column(CAM)[0]["bytes"].as_py()[:8] == b"\x89PNG\r\n\x1a\n"
    assert data.column(S.INDEX).to_pylist() == list(range(5, 12))
    hf = json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf[CAM] == {"_type": "Image"} and hf[S.STATE]["length"] == C.STATE_DIM

    episodes = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet")
    lerobot = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
    ]
    assert episodes.column_names[: len(lerobot)] == lerobot
    for key in (CAM, S.STATE, S.ACTION, S.TIMESTAMP, S.INDEX):
        assert all(f"stats/{key}/{name}" in episodes.column_names for name in S.STAT_NAMES)
    assert not any(c.startswith(f"stats/{S.COT}/") for c in episodes.column_names)
    assert episodes.column("dataset_from_index").to_pylist() == [0, 5, 12]
    assert episodes.column(S.EP_SEED).to_pylist() == [0, 1, 2]

    tasks = pq.read_table(tmp_path / S.TASKS_PATH)
    assert tasks.column("task").to_pylist() == [
        "put the carrot on the plate (seed 0)",
        "put the carrot on the plate (seed 1)",
    ]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # LeRobot's task index
    vqa = pq.read_table(tmp_path / "vqa/chunk-000/file-001.parquet").to_pylist()
    assert [(r["episode_index"], r["frame_index"], r["index"]) for r in vqa] == [
        (1, 0, 5),
        (1, 2, 7),
        (1, 4, 9),
        (1, 6, 11),
    ]


def test_same_inputs_give_byte_identical_files(tmp_path):
    write_tiny_dataset(tmp_path / "a")
    write_tiny_dataset(tmp_path / "b")
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) == 3 + 3 + 4
    for rel in files_a:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel


def test_encoded_episode_survives_pickling():
    import pickle

    episode = encode_episode(TINY_SPEC, random_frames(3, seed=0))
    again = pickle.loads(pickle.dumps(episode))
    assert again.length == 3 and again.columns[CAM] == episode.columns[CAM]
    assert np.array_equal(again.stats[S.STATE]["mean"], episode.stats[S.STATE]["mean"])


# --- resume and kills: a killed writer leaves a dataset that loads ------------------------------------------
def test_resumed_writer_continues_indices_and_tasks(tmp_path):
    write_tiny_dataset(tmp_path, lengths=(5, 7))
    writer = DatasetWriter(tmp_path, TINY_SPEC)
    assert (writer.num_episodes, writer.num_frames, writer.committed_seeds()) == (2, 12, {0, 1})
    frames = random_frames(4, seed=2, instruction="a new task")
    assert writer.write_episode(encode_episode(TINY_SPEC, frames), episode_meta(2)) == 2
    reader = DatasetReader(tmp_path)
    assert reader.num_frames == 16 and reader.episodes[2][S.EPISODES_FROM] == 12
    assert reader.tasks[-1] == "a new task" and len(reader.tasks) == 3
    assert check_dataset(tmp_path) == []


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("fps", 10, "fps is 5, the spec has 10"),
        ("image_size", 56, "features differ from the spec"),
        ("robot", "franka", "robot_type is 'widowx'"),
    ],
)
def test_resume_with_a_different_spec_is_refused(tmp_path, field, value, message):
    import dataclasses

    write_tiny_dataset(tmp_path, lengths=(3,))
    with pytest.raises(DataError, match=message):
        DatasetWriter(tmp_path, dataclasses.replace(TINY_SPEC, **{field: value}))


@pytest.mark.parametrize("failing", ["data", "vqa", "episodes", "tasks", "stats", "info"])
def test_killed_writer_leaves_a_dataset_of_the_complete_episodes(tmp_path, monkeypatch, failing):
    """A kill while committing episode 2, simulated by the replacement of one of its files failing."""
    write_tiny_dataset(tmp_path, lengths=(5, 7))
    targets = {
        "data": "data/chunk-000/file-002.parquet",
        "vqa": "vqa/chunk-000/file-002.parquet",
        "episodes": "meta/episodes/chunk-000/file-000.parquet",
        "tasks": S.TASKS_PATH,
        "stats": S.STATS_PATH,
        "info": S.INFO_PATH,
    }
    real_replace = os.replace

    def killed(src, dst):
        if str(dst).endswith(targets[failing]):
            raise KeyboardInterrupt("killed")
        real_replace(src, dst)

    writer = DatasetWriter(tmp_path, TINY_SPEC)  # resuming rewrites tasks, stats and info: before the kill
    monkeypatch.setattr(os, "replace", killed)
    frames = random_frames(4, seed=2, instruction="the task of the lost episode")
    with pytest.raises(KeyboardInterrupt):
        writer.write_episode(encode_episode(TINY_SPEC, frames), episode_meta(2), vqa_rows(4))
    monkeypatch.setattr(os, "replace", real_replace)

    reader = DatasetReader(tmp_path)
    assert (reader.num_episodes, reader.num_frames, len(reader.tasks)) == (2, 12, 2)
    assert reader.episode(1)[S.INDEX].tolist() == list(range(5, 12))
    assert reader.stats[S.STATE]["count"].tolist() == [12]  # never the lost episode's stats
    writer = DatasetWriter(tmp_path, TINY_SPEC)
    assert check_dataset(tmp_path) == []  # resuming removed the leftovers and restored tasks and stats
    assert writer.write_episode(encode_episode(TINY_SPEC, random_frames(3, 9)), episode_meta(9)) == 2
    assert check_dataset(tmp_path) == []
    assert DatasetReader(tmp_path).vqa(2) == []  # the lost episode's VQA rows are gone with it


def test_episode_rows_span_several_meta_files(tmp_path, monkeypatch):
    """meta/episodes holds EPISODES_PER_META_FILE rows per file; a kill while starting a new file leaves a
    file of uncommitted rows only, which the reader ignores and a resumed writer deletes."""
    monkeypatch.setattr(writer_module, "EPISODES_PER_META_FILE", 2)
    write_tiny_dataset(tmp_path, lengths=(3, 4, 5, 2))
    assert sorted(p.name for p in (tmp_path / "meta/episodes/chunk-000").iterdir()) == [
        "file-000.parquet",
        "file-001.parquet",
    ]
    info = json.loads((tmp_path / S.INFO_PATH).read_text())
    writer = DatasetWriter(tmp_path, TINY_SPEC)
    writer.write_episode(encode_episode(TINY_SPEC, random_frames(3, seed=4)), episode_meta(4))
    (tmp_path / S.INFO_PATH).write_text(json.dumps(info))  # as if killed before info.json was replaced
    reader = DatasetReader(tmp_path)
    assert reader.num_episodes == 4
    assert reader.episodes[3][S.EPISODES_META_FILE] == 1 and reader.episode(3)[S.INDEX].tolist() == [12, 13]
    writer = DatasetWriter(tmp_path, TINY_SPEC)
    assert not (tmp_path / "meta/episodes/chunk-000/file-002.parquet").exists()
    for seed in (5, 6):
        writer.write_episode(encode_episode(TINY_SPEC, random_frames(2, seed=seed)), episode_meta(seed))
    assert check_dataset(tmp_path) == []
    assert DatasetReader(tmp_path).num_episodes == 6 and writer.committed_seeds() == {0, 1, 2, 3, 5, 6}


def test_leftovers_of_a_killed_write_are_ignored_then_removed(tmp_path):
    write_tiny_dataset(tmp_path, lengths=(5, 7))
    good = (tmp_path / "data/chunk-000/file-001.parquet").read_bytes()
    (tmp_path / "data/chunk-000/file-002.parquet").write_bytes(good[: len(good) // 3])  # truncated orphan
    (tmp_path / "meta/info.json.tmp").write_text('{"codebase_version": "v3')  # a half-written temp file
    assert DatasetReader(tmp_path).num_episodes == 2
    assert any("orphan" in p for p in check_dataset(tmp_path))
    DatasetWriter(tmp_path, TINY_SPEC)  # resuming removes them
    assert check_dataset(tmp_path) == []


# --- stats -------------------------------------------------------------------------------------------------
def test_zero_variance_dimension_has_std_zero(tmp_path):
    frames = random_frames(6, seed=0)
    for frame in frames:
        frame[S.STATE][4] = 0.25
    writer = DatasetWriter(tmp_path, TINY_SPEC)
    writer.write_episode(encode_episode(TINY_SPEC, frames), episode_meta(0))
    writer.write_episode(encode_episode(TINY_SPEC, frames), episode_meta(1))
    stats = DatasetReader(tmp_path).stats[S.STATE]
    assert stats["std"][4] == 0.0 and np.all(np.isfinite(stats["std"]))
    assert stats["min"][4] == stats["max"][4] == stats["q50"][4] == np.float32(0.25)


def test_aggregate_is_exact_for_count_min_max_mean_std():
    rng = np.random.default_rng(0)
    parts = [rng.normal(i, 1 + i, size=(n, 3)) for i, n in enumerate((5, 40, 11))]
    whole = stats_lib.numeric_stats(np.concatenate(parts))
    pooled = stats_lib.aggregate([{"x": stats_lib.numeric_stats(p)} for p in parts])["x"]
    for name in ("min", "max", "mean", "std", "count"):
        np.testing.assert_allclose(pooled[name], whole[name], rtol=1e-12)
    # Quantiles: LeRobot's count-weighted mean of the episodes' quantiles, not the quantile of the whole.
    weights = np.array([5, 40, 11]) / 56
    expected_q50 = sum(w * stats_lib.numeric_stats(p)["q50"] for w, p in zip(weights, parts, strict=True))
    np.testing.assert_allclose(pooled["q50"], expected_q50, rtol=1e-12)


def test_image_stats_are_per_channel_in_unit_range_and_exact():
    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, (3, 9, 7, 3), dtype=np.uint8)
    images[..., 2] = 200
    stats = stats_lib.image_stats(images)
    pixels = images.reshape(-1, 3) / 255.0
    assert stats["mean"].shape == (3, 1, 1) and stats["count"].tolist() == [3]
    for name, q in stats_lib.QUANTILES.items():
        np.testing.assert_allclose(stats[name].ravel(), np.quantile(pixels, q, axis=0), atol=1e-12)
    np.testing.assert_allclose(stats["std"].ravel(), pixels.std(axis=0), atol=1e-12)
    assert stats["std"][2, 0, 0] == 0.0 and stats["max"][2, 0, 0] == pytest.approx(200 / 255)
