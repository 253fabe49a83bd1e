"""`onevla generate`: same command, same dataset, whatever the worker count or an interruption; failures are
counted, not written; the result passes `check_dataset` and replays."""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from tiny_dataset import strip_geometry_version

from onevla import outdir
from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.check import check_dataset
from onevla.sim.data.reader import DatasetReader
from onevla.sim.data.writer import DatasetWriter
from onevla.sim.recording.generate import GENERATION_META, GenerateConfig, generate

TASKS = ("PutCarrotOnPlate", "StackGreenOnYellow")


def _config(out, **kw) -> GenerateConfig:
    base = dict(tasks=TASKS, episodes=2, image_size=56, out=str(out), progress=False)
    return GenerateConfig(**{**base, **kw})


def _content(root) -> dict[str, object]:
    """Every data, VQA and meta file's content (tables compared as tables, JSON as objects); not the
    generator's own sidecar and lock."""
    out = {}
    skip = ("generation.json", outdir.LOCK_FILE)
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name not in skip):
        rel = path.relative_to(root).as_posix()
        out[rel] = (
            pq.read_table(path).to_pylist() if path.suffix == ".parquet" else json.loads(path.read_text())
        )
    return out


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    root = tmp_path_factory.mktemp("gen") / "ds"
    report = generate(_config(root))
    return root, report


def test_generated_dataset_passes_check_and_holds_every_item(one_worker):
    root, report = one_worker
    assert check_dataset(root) == []
    reader = DatasetReader(root)
    assert report["attempted"] == 4 and reader.num_episodes == report["written"] > 0
    items = [(ep[S.EP_ENV_ID], ep[S.EP_SEED]) for ep in reader.episodes]
    assert items == sorted(items, key=lambda it: (TASKS.index(it[0].split("-")[1]), it[1]))  # commit order
    episode = reader.episode(0)
    assert episode[S.ACTION].shape[1] == 11 and len(episode[S.COT]) == len(episode[S.ACTION])
    assert reader.vqa(0) and all(row["answer"] for row in reader.vqa(0))
    # DART: the executed action differs from the clean label somewhere, the label stays within bounds.
    assert not np.array_equal(episode[S.ACTION], episode[S.ACTION_EXECUTED])
    # Keypoints: per frame, in the image; the source is carried onto the target, which stays where it was.
    keypoints = episode[S.KEYPOINTS]
    assert keypoints.shape == (len(episode[S.ACTION]), C.KEYPOINT_DIM) and np.all(np.abs(keypoints) < 1)
    source, target = keypoints[:, 0:2], keypoints[:, 2:4]
    assert np.linalg.norm(source[-1] - target[-1]) < 0.5 * np.linalg.norm(source[0] - target[0])
    assert np.abs(target - target[0]).max() < 0.05


def test_two_workers_write_the_same_dataset_as_one(one_worker, tmp_path):
    root, _ = one_worker
    generate(_config(tmp_path / "ds", workers=2))
    assert _content(tmp_path / "ds") == _content(root)
    for data in sorted((root / "data").rglob("*.parquet")):  # the frames themselves byte for byte
        assert (tmp_path / "ds" / data.relative_to(root)).read_bytes() == data.read_bytes()


def test_interrupted_generation_loads_and_a_rerun_completes_it_identically(one_worker, tmp_path, monkeypatch):
    root, _ = one_worker
    original = DatasetWriter.write_episode
    calls = {"n": 0}

    def dies_on_the_third_commit(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt  # stands in for a kill in the middle of the run
        return original(self, *args, **kwargs)

    monkeypatch.setattr(DatasetWriter, "write_episode", dies_on_the_third_commit)
    with pytest.raises(KeyboardInterrupt):
        generate(_config(tmp_path / "ds"))
    assert DatasetReader(tmp_path / "ds").num_episodes == 2  # loads, with the episodes committed so far
    assert check_dataset(tmp_path / "ds") == []
    monkeypatch.setattr(DatasetWriter, "write_episode", original)
    report = generate(_config(tmp_path / "ds"))
    assert report["attempted"] < 4  # committed items were skipped
    assert _content(tmp_path / "ds") == _content(root)


def test_failed_episodes_are_counted_not_written_and_not_retried(tmp_path):
    # Noise this large makes the expert miss some episodes.
    config = _config(tmp_path / "ds", tasks=("StackGreenOnYellow",), episodes=3, noise_pos=0.05, max_steps=40)
    report = generate(config)
    failed = json.loads((tmp_path / "ds" / GENERATION_META).read_text())["failed"]
    assert report["failed_this_run"] == len(failed) > 0
    assert DatasetReader(tmp_path / "ds").num_episodes == report["written"] == 3 - len(failed)
    assert generate(config)["attempted"] == 0


def test_invalid_generate_config_is_a_clear_error(tmp_path):
    for kw, match in (({"suite": "nope"}, "valid suites"), ({"episodes": 0}, "episodes"),
                      ({"workers": 0}, "workers"), ({"image_size": 100}, "multiple of 28"),
                      ({"tasks": ("Juggle",)}, "PutCarrotOnPlate")):  # fmt: skip
        with pytest.raises(ConfigError, match=match):
            _config(tmp_path, **kw)


def test_rerun_recording_differently_into_the_same_dataset_is_refused(one_worker):
    root, _ = one_worker
    with pytest.raises(ConfigError, match=r"noise_pos=0\.01"):
        generate(_config(root, noise_pos=0.02))
    assert generate(_config(root, episodes=2))["attempted"] == 0  # the same recording: nothing left to do


def test_a_copied_dataset_is_the_same_recording_under_its_new_out(one_worker, tmp_path):
    root, _ = one_worker
    shutil.copytree(root, tmp_path / "copy")
    assert generate(_config(tmp_path / "copy"))["attempted"] == 0


def test_completing_a_dataset_of_other_object_geometry_is_refused_and_writes_nothing(one_worker, tmp_path):
    """A dataset recorded before the objects changed cannot be topped up with episodes of the new ones."""
    root, _ = one_worker
    shutil.copytree(root, tmp_path / "old")
    strip_geometry_version(tmp_path / "old")
    before = _content(tmp_path / "old")
    with pytest.raises(ConfigError, match=r"recorded with bridge geometry version 1, and this code builds"):
        generate(_config(tmp_path / "old", episodes=3))
    assert _content(tmp_path / "old") == before
