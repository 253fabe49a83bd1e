"""TrainConfig refuses what it cannot train on at parse time, naming the field and what is wrong."""

import pytest
import tyro

from onevla.errors import ConfigError
from onevla.train.config import TrainConfig


@pytest.mark.parametrize("second", ["runs/d", "./runs/d/", "runs/x/../d"])
def test_the_same_dataset_twice_is_refused_naming_it(tmp_path, monkeypatch, second):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"data lists the dataset .*runs/d twice") as exc:
        TrainConfig(data=("runs/d", "runs/e", second))
    assert repr(second) in str(exc.value) and str(tmp_path / "runs" / "d") in str(exc.value)


def test_a_symlink_to_a_listed_dataset_is_the_same_dataset(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "d")
    with pytest.raises(ConfigError, match="twice"):
        TrainConfig(data=(str(tmp_path / "d"), str(tmp_path / "link")))


def test_duplicate_data_fails_when_the_command_line_is_parsed(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        tyro.cli(TrainConfig, args=["--data", str(tmp_path / "d"), f"{tmp_path}/./d/"])
    assert exc.value.code == 2
    assert "twice" in capsys.readouterr().err


def test_distinct_datasets_are_accepted(tmp_path):
    config = TrainConfig(data=(str(tmp_path / "mani"), str(tmp_path / "navi")))
    assert config.data == (str(tmp_path / "mani"), str(tmp_path / "navi"))
