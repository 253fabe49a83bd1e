"""`onevla ablate`: four arms on the same data and steps, each evaluated on the suites it trained."""

import json
import sys
from pathlib import Path

import pytest

from onevla.errors import ConfigError
from onevla.tools.ablate import ARMS, PLOT_FILE, TABLE_FILE, AblateConfig, ablate
from onevla.tools.study import data_suites, trained_suites
from onevla.train import checkpoint_layout as layout

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
from train_helpers import write_dataset  # tests/train is not a package: imported from its folder


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablate-data")
    write_dataset(root / "bridge", [6] * 4, "mani", seed=0)
    write_dataset(root / "r2r", [6] * 4, "navi", seed=10)
    return (str(root / "bridge"), str(root / "r2r"))


def test_each_arm_is_evaluated_on_the_suites_of_the_tasks_it_trains(data):
    suites = data_suites(data)
    assert suites == {"mani": ["bridge"], "navi": ["r2r"]}
    assert [trained_suites(ARMS[arm][0], suites) for arm in ("mani", "navi", "both", "single-stage")] == [
        ["bridge"],
        ["r2r"],
        ["bridge", "r2r"],
        ["bridge", "r2r"],
    ]
    with pytest.raises(ConfigError, match="arm 'navi' trains navi but the data holds no such dataset"):
        ablate(AblateConfig(data=data[:1], arms=("navi",), out="unused"))
    with pytest.raises(ConfigError, match="arms must be some of mani, navi, both, single-stage"):
        AblateConfig(data=data, arms=("joint",))


def test_an_ablation_writes_its_table_and_plot_and_resumes_where_it_stopped(data, tmp_path, monkeypatch):
    small = dict(data=data, out=str(tmp_path), steps=2, episodes=1, max_steps=2, workers=1)
    first = ablate(AblateConfig(arms=("mani",), **small))  # as if killed after the first arm
    assert list(first) == ["mani"] and list(first["mani"]) == ["bridge"]
    mani_weights = (
        (layout.last_checkpoint(tmp_path / "mani" / "train") / "model.safetensors").stat().st_mtime_ns
    )

    trained = []
    import onevla.train.trainer as trainer

    real_train = trainer.train
    monkeypatch.setattr(
        trainer, "train", lambda config, **kw: (trained.append(config.out), real_train(config, **kw))
    )
    results = ablate(AblateConfig(**small))
    assert [Path(p).parent.name for p in trained] == ["navi", "both", "single-stage"]  # mani was done
    assert (
        layout.last_checkpoint(tmp_path / "mani" / "train") / "model.safetensors"
    ).stat().st_mtime_ns == mani_weights
    assert {arm: list(per_suite) for arm, per_suite in results.items()} == {
        "mani": ["bridge"],
        "navi": ["r2r"],
        "both": ["bridge", "r2r"],
        "single-stage": ["bridge", "r2r"],
    }
    rate, lo, hi = results["both"]["r2r"]["success_rate"]
    assert 0 <= lo <= rate <= hi <= 1 and results["both"]["r2r"]["episodes"] == 1
    table = (tmp_path / TABLE_FILE).read_text()
    assert "| Arm | bridge SR | r2r SR | r2r OSR |" in table
    assert [
        line.split("|")[1].strip()
        for line in table.splitlines()
        if line.startswith("| ") and "Arm" not in line
    ] == ["mani", "navi", "both", "single-stage"]
    assert (tmp_path / PLOT_FILE).stat().st_size > 0
    assert json.loads((tmp_path / "ablation.json").read_text())["results"] == json.loads(json.dumps(results))
    bridge_eval = json.loads((tmp_path / "mani" / "eval-bridge" / "config.json").read_text())
    assert bridge_eval["protocol"] == "simpler"  # the demo's and the README's protocol, unless asked
    single = json.loads((tmp_path / "single-stage" / "train" / "train_config.json").read_text())
    assert single["single_stage"] and single["steps"] == 2 and single["seed"] == 0
