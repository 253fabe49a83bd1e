"""`onevla study FILE`: arms of a recipe under one protocol, from a TOML file; equal steps or minutes."""

import dataclasses
import json
import re
import sys
from pathlib import Path

import pytest

from onevla.errors import ConfigError
from onevla.tools import study as S
from onevla.tools.cli import main
from onevla.train import checkpoint_layout as layout

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
from train_helpers import write_dataset  # tests/train is not a package: imported from its folder


@pytest.fixture(scope="module")
def bridge(tmp_path_factory):
    root = tmp_path_factory.mktemp("study-data") / "bridge"
    write_dataset(root, [6] * 4, "mani", seed=0)
    return str(root)


def write_study(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture
def trained(monkeypatch):
    """The run directory of every training the test starts (the trainer's `train` called)."""
    import onevla.train.trainer as trainer

    runs, real_train = [], trainer.train
    monkeypatch.setattr(
        trainer, "train", lambda config, **kw: (runs.append(config.out), real_train(config, **kw))[1]
    )
    return runs


BAD_FILES = {
    "epochs = 3\nsteps = 2\n[arms.a]\n": "unknown field(s) ['epochs']",
    "steps = 2\nminutes = 1\n[arms.a]\n": "budget is `steps` or `minutes`",
    "[arms.a]\n": "budget is `steps` or `minutes`",
    "steps = 2\n": "at least one arm",
    "steps = 2\n[arms.a.train]\nsteps = 9\n": "arm a: train sets ['steps'], which the study sets",
    "steps = 2\n[arms.a.train]\nbatch = 9\n": "arm a, train: unknown field(s) ['batch']",
    "steps = 2\n[arms.w.train.model.backbone]\nwidth = 3\n": "arm w: unknown model.backbone fields ['width']",
    "steps = 2\n[arms.a.train.model.head]\nhorizon = 99\n": "horizon = 99 is invalid",
    "steps = 2\n[arms.k0.acting]\nexecute = 0\n": "arm k0, acting: execute must be in 1..T",
    "steps = 2\n[arms.a]\n[arms.'a b']\n": "arm name 'a b' must be",
    "steps = 2\n[eval]\nepisodes = 0\n[arms.a]\n": "episodes must be positive",
    "steps = 2\n[eval]\nsplit = 'x'\n[arms.a]\n": "[eval]: unknown field(s) ['split']",
    "steps = [2\n": "is not valid TOML",
    "steps = 2\n[arms.a]\ndata = 'runs/x'\n": "arms.a.data must be a list of strings; got 'runs/x'",
    "steps = 2\ntrain = 3\n[arms.a]\n": "train must be a table of fields ([train]); got 3",
    "steps = 2\n[arms.a]\nacting = 'k1'\n": "arms.a.acting must be a table of fields",
    "steps = '2'\n[arms.a]\n": "steps must be an integer; got '2'",
    "steps = 2\n[arms.a.train]\nbatch_size = '8'\n": "arm a, train: batch_size must be int; got '8'",
    "steps = 2\n[arms.a.acting]\nensemble = 1\n": "arm a, acting: ensemble must be bool; got 1",
    "steps = 2\n[eval]\ngeneralisation = 1\n[arms.a]\n": "generalisation must be true or false",
    "steps = 2\n[eval]\nprotocol = 'vln-ce'\n[arms.a]\n": "protocol must be one of onevla, simpler",
    "steps = 2\n[eval]\nsuites = ['bridge', 'bridges']\n[arms.a]\n": "unknown suite 'bridges'",
}


@pytest.mark.parametrize("text", BAD_FILES)
def test_a_bad_study_file_is_refused_before_any_training_naming_what_is_wrong(
    text, bridge, tmp_path, trained
):
    path = write_study(tmp_path / "bad.toml", f'data = ["{bridge}"]\n' + text)
    with pytest.raises(ConfigError, match=re.escape(BAD_FILES[text])):
        S.load_study(path)
    assert trained == []


def test_a_missing_study_file_or_a_study_without_data_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ConfigError, match="no such file; give a TOML study file"):
        S.load_study(tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="data must name the datasets"):
        S.load_study(write_study(tmp_path / "s.toml", "steps = 2\n[arms.a]\n"))
    with pytest.raises(SystemExit) as e:  # on the command line: one line, no traceback
        main(["study", "--file", str(tmp_path / "none.toml")])
    assert e.value.code == 2 and "Traceback" not in capsys.readouterr().err


def test_a_study_trains_each_recipe_once_evaluates_every_arm_and_resumes(bridge, tmp_path, trained):
    path = write_study(
        tmp_path / "levers.toml",
        f"""
title = "Two levers"
data = ["{bridge}"]
steps = 2
[train]
batch_size = 8
[eval]
episodes = 1
max_steps = 2
generalisation = true
[arms.ref]
[arms.k2.acting]
execute = 2
[arms.no-shift.train]
augment_px = 0
""",
    )
    out = tmp_path / "out"
    record = S.run_study(S.load_study(path), out, workers=1)
    assert [Path(run).parent.name for run in trained] == ["ref", "no-shift"]  # k2 acts on ref's checkpoint
    assert record["arms"]["k2"]["run"] == record["arms"]["ref"]["run"] == str(out / "ref" / "train")
    assert {arm: meta["steps"] for arm, meta in record["arms"].items()} == {"ref": 2, "k2": 2, "no-shift": 2}
    assert record["arms"]["no-shift"]["differs"] == "augment_px=0"
    assert record["arms"]["k2"]["differs"] == "acting.execute=2"
    assert {arm: list(results) for arm, results in record["results"].items()} == {
        arm: ["bridge", "bridge-train-full"] for arm in ("ref", "k2", "no-shift")
    }
    k2 = json.loads((out / "k2" / "eval-bridge" / "config.json").read_text())
    assert k2["checkpoint"]["execute"] == 2 and k2["split"] == "benchmark"
    full = json.loads((out / "ref" / "eval-bridge-train-full" / "config.json").read_text())
    assert (full["split"], full["randomization"]) == ("train", "full")
    rate, lo, hi = record["results"]["ref"]["bridge"]["success_rate"]
    assert 0 <= lo <= rate <= hi <= 1 and "grasp_rate" in record["results"]["ref"]["bridge"]
    table = (out / "study.md").read_text()
    assert table.startswith("**Two levers** (tiny preset, 2 steps each, seed 0; 1 episodes per task)")
    assert "| Arm | bridge SR | bridge (train full) SR | bridge grasped |" in table
    assert "| bridge won / lost | bridge (train full) won / lost | steps |" in table
    assert set(record["paired"]) == {"k2", "no-shift"}  # each against the first arm, ref
    assert record["paired"]["no-shift"]["bridge"]["pairs"] == 4  # one configuration of each of 4 tasks
    rows = [
        line.split("|")[1].strip()
        for line in table.splitlines()
        if line.startswith("| ") and "Arm" not in line
    ]
    assert rows == ["ref", "k2", "no-shift"]
    assert (out / "study.png").stat().st_size > 0
    assert json.loads((out / "study.json").read_text()) == json.loads(json.dumps(record))

    trained.clear()
    assert S.run_study(S.load_study(path), out, workers=1) == record  # all done: nothing trains again
    assert trained == []


def test_a_reference_arm_of_an_earlier_study_heads_the_table_and_every_arm_pairs_against_it(
    bridge, tmp_path, trained
):
    earlier = S.Study(title="earlier", data=(bridge,), steps=2, episodes=1, max_steps=2,
                      train={"batch_size": 8}, arms=(S.Arm("base"),))  # fmt: skip
    first = S.run_study(earlier, tmp_path / "earlier", workers=1)
    base = tmp_path / "earlier" / "base"
    narrow = S.Arm("narrow", train={"model": {"head": {"hidden_size": 64}}})
    later = dataclasses.replace(earlier, title="later", reference=str(base), arms=(narrow,))
    trained.clear()
    record = S.run_study(later, tmp_path / "later", workers=1)
    assert [Path(run).parent.name for run in trained] == ["narrow"]  # the reference is read, never trained
    assert record["reference"]["dir"] == str(base) and record["reference"]["steps"] == 2
    assert record["reference"]["results"] == first["results"]["base"]
    assert record["paired"]["narrow"]["bridge"]["pairs"] == 4  # one configuration of each of 4 tasks
    rows = [line.split("|")[1].strip() for line in (tmp_path / "later" / "study.md").read_text().splitlines()
            if line.startswith("| ") and "Arm" not in line]  # fmt: skip
    assert rows == ["earlier/base", "narrow"]
    assert "and earlier/base fails" in (tmp_path / "later" / "study.md").read_text()

    trained.clear()
    for changed, message in ((dict(max_steps=3), "max_steps_by_task"), (dict(episodes=2), "episodes"),
                             (dict(acting={"num_steps": 7}), "checkpoint"),
                             (dict(reference=str(tmp_path / "none")), "no such directory")):  # fmt: skip
        with pytest.raises(ConfigError, match=message):
            S.run_study(dataclasses.replace(later, **changed), tmp_path / "other", workers=1)
    assert trained == []  # refused before anything trained


def test_equal_minutes_plans_every_arm_side_by_side_before_training_any(
    bridge, tmp_path, trained, monkeypatch
):
    monkeypatch.setattr(S, "CALIBRATION_STEPS", 4)
    monkeypatch.setattr(S, "CALIBRATION_WARMUP", 2)
    study = S.Study(title="minutes", data=(bridge,), minutes=0.02, episodes=1, max_steps=2,
                    train={"batch_size": 4},
                    arms=(S.Arm("b4"), S.Arm("b8", train={"batch_size": 8})))  # fmt: skip
    out = tmp_path / "out"
    assert set(S.run_study(study, out, workers=1, only=("b8",))["arms"]) == {"b8"}
    assert [Path(run).name for run in trained] == ["calibration"] * 3 + ["train"]  # b4, b8, b4; then b8
    assert str(out / "b4" / "train") not in trained and not (out / "calibration").exists()
    plan = json.loads((out / S.PLAN_FILE).read_text())
    assert set(plan) == {"b4", "b8"}

    def no_calibration(*args):
        raise AssertionError("a planned study must not calibrate again")

    monkeypatch.setattr(S, "seconds_per_step", no_calibration)
    record = S.run_study(study, out, workers=1)  # b4 now, to the plan made beside b8
    for arm in ("b4", "b8"):
        per_step, steps = plan[arm]["seconds_per_step"], plan[arm]["steps"]
        assert per_step > 0 and abs(steps - max(1, 0.02 * 60 / per_step)) <= 1  # the plan's rounding
        assert plan[arm]["timed_beside"] == "b4"
        assert record["arms"][arm]["steps"] == steps
        assert layout.read_train_state(layout.last_checkpoint(out / arm / "train"))["step"] == steps
    assert S.run_study(study, out, workers=1)["arms"] == record["arms"]  # the plan is kept
    with pytest.raises(ConfigError, match=r"planned for 0\.02 minutes per arm and the study now gives 0\.5"):
        S.run_study(dataclasses.replace(study, minutes=0.5), out, workers=1)


def test_equal_minutes_times_an_added_arm_beside_the_planned_reference_and_scales_to_its_steps(
    tmp_path, monkeypatch
):
    cost = {"b4": 0.3, "b8": 0.6, "b16": 1.2}  # seconds per step at the first hour's speed
    speed, timed = [1.0], []

    def seconds_per_step(config, scratch):
        arm = Path(config.out).parent.name
        timed.append(arm)
        return cost[arm] * speed[0]

    monkeypatch.setattr(S, "seconds_per_step", seconds_per_step)
    study = S.Study(title="minutes", data=("runs/x",), minutes=0.02, train={"batch_size": 4},
                    arms=(S.Arm("b4"),))  # fmt: skip
    arms = [S.Arm("b4"), S.Arm("b8", train={"batch_size": 8}), S.Arm("lr-2x", train={"lr_head": 2e-3}),
            S.Arm("b16", train={"batch_size": 16})]  # fmt: skip
    configs = {arm.name: S.train_config(study, arm, tmp_path / arm.name / "train", steps=1) for arm in arms}
    plan, path = {}, tmp_path / S.PLAN_FILE
    first = {arm: configs[arm] for arm in ("b4", "b8", "lr-2x")}
    assert S.planned_steps(study, first, plan, path, tmp_path / "cal") == {"b4": 4, "b8": 2, "lr-2x": 4}
    assert timed == ["b4", "b8", "b4"]  # a learning rate costs no step: lr-2x is not timed

    speed[0], timed[:] = 0.5, []  # a later hour, twice as fast: 1.2 s would buy b16 two steps
    steps = S.planned_steps(study, configs, plan, path, tmp_path / "cal")
    assert steps == {"b4": 4, "b8": 2, "lr-2x": 4, "b16": 1}
    assert timed == ["b4", "b16", "b4"]
    assert json.loads(path.read_text()) == plan and plan["b16"]["timed_beside"] == "b4"


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[2] / "studies").glob("*.toml")), ids=lambda p: p.name
)
def test_the_shipped_study_files_are_valid_studies(path):
    study = S.load_study(path)
    assert study.arms and study.title and study.data
    # Bridge studies compare under SimplerEnv's protocol; navigation has VLN-CE's only
    assert study.protocol == "simpler" or (study.protocol is None and study.train["tasks"] == "navi")
