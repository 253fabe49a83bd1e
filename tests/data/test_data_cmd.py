"""`onevla data check|info|stats DIR`: each sub-verb's own help, `info` refusing what the metadata check
rejects, and `stats` rewriting meta/stats.json so that the dataset checks clean again."""

import json

import pytest
import tyro
from tiny_dataset import write_tiny_dataset

from onevla import outdir
from onevla.errors import ConfigError, DataError
from onevla.sim.data import schema as S
from onevla.sim.data.check import check_dataset
from onevla.sim.data.reader import DatasetReader
from onevla.tools.cli import main
from onevla.tools.data_cmd import DataConfig, data_main


def _data(*argv: str) -> None:
    """`onevla data ARGV`, parsed as the command line parses it; the verb's own errors propagate."""
    data_main(tyro.cli(DataConfig, args=list(argv), prog="onevla data"))


@pytest.fixture
def tiny(tmp_path):
    write_tiny_dataset(tmp_path)
    return tmp_path


@pytest.mark.parametrize("verb", ["check", "info", "stats"])
def test_each_data_verb_has_its_own_usage(verb, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["data", verb, "--help"])
    assert exc.value.code == 0
    assert f"usage: onevla data {verb} " in capsys.readouterr().out


def test_info_of_a_good_dataset_says_what_it_did_not_check(tiny, capsys):
    _data("info", str(tiny))
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 3
    assert "onevla data check" in summary["checked"]


def _drop_stats(root):
    (root / S.STATS_PATH).unlink()


def _nan_stat(root):
    stats = json.loads((root / S.STATS_PATH).read_text())
    stats[S.ACTION]["q99"][0] = float("nan")
    (root / S.STATS_PATH).write_text(json.dumps(stats))


def _old_version(root):
    info = json.loads((root / S.INFO_PATH).read_text())
    info["codebase_version"] = "v2.1"
    (root / S.INFO_PATH).write_text(json.dumps(info))


@pytest.mark.parametrize(
    ("plant", "expected"),
    [
        (_drop_stats, "meta/stats.json: missing"),
        (_nan_stat, "meta/stats.json: feature 'action': 'q99': non-finite values"),
        (_old_version, "codebase_version is 'v2.1'"),
    ],
)
def test_info_refuses_a_dataset_whose_metadata_does_not_check(tiny, plant, expected):
    plant(tiny)
    assert check_dataset(tiny)  # `onevla data check` rejects it ...
    with pytest.raises(DataError, match=expected) as exc:  # ... and so does `info`, naming the dataset
        _data("info", str(tiny))
    assert str(tiny) in str(exc.value)


def test_info_names_a_missing_data_file(tiny):
    (tiny / "data/chunk-000/file-002.parquet").unlink()
    with pytest.raises(DataError, match=r"data/chunk-000/file-002.parquet: no such file"):
        _data("info", str(tiny))


@pytest.mark.parametrize("damage", ["delete", "edit"])
def test_stats_verb_rewrites_stats_json_from_the_episodes_stats(tiny, damage, capsys):
    path = tiny / S.STATS_PATH
    original = json.loads(path.read_text())
    if damage == "delete":
        path.unlink()
    else:
        _nan_stat(tiny)
    assert check_dataset(tiny)
    main(["data", "stats", str(tiny)])
    assert check_dataset(tiny) == []
    assert json.loads(path.read_text()) == original  # what the writer wrote
    assert DatasetReader(tiny).stats[S.ACTION]["count"].tolist() == [16]
    assert str(path) in capsys.readouterr().out


def test_stats_verb_refuses_a_dataset_whose_episodes_do_not_check(tiny):
    info = json.loads((tiny / S.INFO_PATH).read_text())
    info["total_frames"] += 1
    (tiny / S.INFO_PATH).write_text(json.dumps(info))
    expected = r"lengths sum to 16 frames, info\.json counts total_frames 17"
    with pytest.raises(DataError, match=expected) as exc:
        _data("stats", str(tiny))
    assert str(tiny) in str(exc.value)
    assert (tiny / S.STATS_PATH).is_file()  # left as it was


def test_stats_verb_refuses_a_dataset_that_a_writer_holds(tiny):
    before = (tiny / S.STATS_PATH).read_bytes()
    with outdir.lock(tiny), pytest.raises(ConfigError, match=f"{tiny} is in use"):  # as by `onevla generate`
        _data("stats", str(tiny))
    assert (tiny / S.STATS_PATH).read_bytes() == before
