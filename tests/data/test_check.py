"""check_dataset passes on a good dataset and names each planted problem; dataset_info summarises."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from tiny_dataset import LENGTHS, strip_geometry_version, write_tiny_dataset

from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.check import check_dataset, dataset_info

DATA_1 = "data/chunk-000/file-001.parquet"


def _edit_json(path, edit) -> None:
    value = json.loads(path.read_text())
    edit(value)
    path.write_text(json.dumps(value))


def _edit_column(path, key, edit) -> None:
    table = pq.read_table(path)
    i = table.schema.get_field_index(key)
    values = edit(table.column(key).to_numpy().copy())
    table = table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))
    pq.write_table(table, path)


def test_good_dataset_passes(tmp_path):
    write_tiny_dataset(tmp_path)
    assert check_dataset(tmp_path) == []


def _wrong_total(root):
    _edit_json(root / S.INFO_PATH, lambda info: info.update(total_frames=info["total_frames"] + 1))


def _bad_timestamp(root):
    _edit_column(root / DATA_1, S.TIMESTAMP, lambda ts: ts + np.float32(0.5) * (np.arange(len(ts)) == 3))


def _missing_stat(root):
    _edit_json(root / S.STATS_PATH, lambda stats: stats[S.ACTION].pop("q01"))


def _nan_stat(root):
    _edit_json(root / S.STATS_PATH, lambda stats: stats[S.STATE]["std"].__setitem__(2, float("nan")))


def _inconsistent_stat(root):
    _edit_json(root / S.STATS_PATH, lambda stats: stats[S.STATE]["mean"].__setitem__(5, 3.0))


def _bad_task_index(root):
    _edit_column(root / DATA_1, S.TASK_INDEX, lambda k: k + 7)


def _gap_in_index(root):
    _edit_column(root / DATA_1, S.INDEX, lambda k: k + (np.arange(len(k)) >= 4))


def _orphan(root):
    (root / "data/chunk-000/file-007.parquet").write_bytes((root / DATA_1).read_bytes())


def _missing_data_file(root):
    (root / DATA_1).unlink()


def _schema_mismatch(root):
    _edit_json(root / S.INFO_PATH, lambda info: info["features"][S.STATE].update(shape=[C.STATE_DIM + 1]))


def _stats_not_an_object(root):
    (root / S.STATS_PATH).write_text("[1, 2]")


def _features_not_an_object(root):
    _edit_json(root / S.INFO_PATH, lambda info: info.update(features=[S.ACTION]))


def _total_not_an_integer(root):
    _edit_json(root / S.INFO_PATH, lambda info: info.update(total_frames="16"))


def _data_path_not_a_template(root):
    _edit_json(root / S.INFO_PATH, lambda info: info.update(data_path="data/{chunk}.parquet"))


def _episode_stats_null(root):
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    column = f"{S.STATS_PREFIX}{S.ACTION}/count"
    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    table = table.set_column(i, table.schema.field(i), pa.array([[5], None, [4]], table.schema.field(i).type))
    pq.write_table(table, path)


@pytest.mark.parametrize(
    ("plant", "expected"),
    [
        (_wrong_total, "lengths sum to 16 frames, info.json counts total_frames 17"),
        (_bad_timestamp, f"{DATA_1}: episode 1: feature 'timestamp': frame 3 has 1.100000 s, expected"),
        (_missing_stat, "meta/stats.json: feature 'action': 'q01': missing"),
        (_nan_stat, "meta/stats.json: feature 'observation.state': 'std': non-finite"),
        (_inconsistent_stat, "meta/stats.json: feature 'observation.state': 'mean': 3.0 at dim 5"),
        (_bad_task_index, f"{DATA_1}: episode 1: task_index [8] not in meta/tasks.parquet"),
        (_gap_in_index, f"{DATA_1}: episode 1: index is not 5..11"),
        (_orphan, "data/chunk-000/file-007.parquet: orphan file"),
        (_missing_data_file, f"{DATA_1}: no such file"),
        (
            _schema_mismatch,
            f"{DATA_1}: feature 'observation.state': column type fixed_size_list<element: float>[14]",
        ),
        (_stats_not_an_object, "meta/stats.json: a list, expected an object of feature -> stat -> list"),
        (_features_not_an_object, "meta/info.json: features is a list, expected an object of feature ->"),
        (_total_not_an_integer, "meta/info.json: total_frames is '16', expected a non-negative integer"),
        (_data_path_not_a_template, "meta/info.json: data_path 'data/{chunk}.parquet' is not a template"),
        (_episode_stats_null, "meta/episodes: episode 1: no per-episode stats in ['stats/action/count']"),
        (
            strip_geometry_version,
            "meta/episodes: 3 of 3 episodes (the first: episode 0) were recorded with bridge geometry "
            "version 1, and this code builds version 2",
        ),
    ],
)
def test_planted_problem_is_found_and_located(tmp_path, plant, expected):
    write_tiny_dataset(tmp_path)
    plant(tmp_path)
    problems = check_dataset(tmp_path)
    assert any(expected in p for p in problems), problems


@pytest.mark.parametrize("plant", [_missing_stat, _nan_stat, _inconsistent_stat, _stats_not_an_object])
def test_stats_problems_name_the_datasets_stats_file(tmp_path, plant):
    write_tiny_dataset(tmp_path)
    plant(tmp_path)
    problems = check_dataset(tmp_path)
    assert problems and all(p.startswith(f"{tmp_path / S.STATS_PATH}: ") for p in problems), problems


def test_missing_stats_names_the_command_that_rewrites_them(tmp_path):
    write_tiny_dataset(tmp_path)
    (tmp_path / S.STATS_PATH).unlink()
    assert check_dataset(tmp_path) == [
        f"{tmp_path / S.STATS_PATH}: missing; `onevla data stats {tmp_path}` rewrites it from meta/episodes"
    ]


def test_dataset_info_summarises_the_dataset(tmp_path):
    write_tiny_dataset(tmp_path)
    info = dataset_info(tmp_path)
    assert (info["episodes"], info["frames"], info["tasks"], info["vqa_rows"]) == (3, sum(LENGTHS), 2, 9)
    assert info["episodes_per_env_id"] == {"OneVLA/WidowX-PutCarrotOnPlate-v0": 1,
                                           "OneVLA/WidowX-PutSpoonOnTowel-v0": 2}  # fmt: skip
    assert sum(info["episodes_per_task"].values()) == 3 and info["fps"] == 5
    assert info["bytes"]["data"] > 0 and info["bytes_per_1000_frames"] == round(
        1000 * info["bytes"]["data"] / 16
    )
    assert info["features"][S.STATE] == {"dtype": "float32", "shape": [C.STATE_DIM]}
