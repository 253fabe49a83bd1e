"""Learning curves: `checkpoint:RUN/step-*` evaluates every saved checkpoint; curve.png plots them."""

import json
import sys
from pathlib import Path

import pytest
from PIL import Image

from onevla.errors import ConfigError
from onevla.eval.curve import CURVE_FILE, _points, expand_checkpoints, run_labels, write_curve
from onevla.eval.evaluate import EvalConfig, evaluate
from onevla.sim import contracts as C
from onevla.train import checkpoint_layout as layout
from onevla.train.trainer import train

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
from train_helpers import (
    train_config,
    write_dataset,
)  # tests/train is not a package: imported from its folder

TASK = "OneVLA/WidowX-PutCarrotOnPlate-v0"


def _fake_run(root: Path, steps: list[int], partial: int | None = None) -> Path:
    for step in steps:
        d = root / layout.CHECKPOINTS / layout.step_dir_name(step)
        d.mkdir(parents=True)
        (d / "config.json").write_text("{}")
    if partial is not None:  # a directory the save never finished: no config.json
        (root / layout.CHECKPOINTS / layout.step_dir_name(partial)).mkdir(parents=True)
    return root


def test_a_step_glob_expands_to_every_saved_checkpoint_in_step_order(tmp_path):
    run = _fake_run(tmp_path / "run", [1000, 20, 500], partial=1500)
    names = expand_checkpoints(("expert", f"checkpoint:{run}/step-*", f"blind:{run}/20"))
    assert names == ("expert", f"checkpoint:{run}/20", f"checkpoint:{run}/500", f"checkpoint:{run}/1000",
                     f"blind:{run}/20")  # fmt: skip
    (tmp_path / "empty" / layout.CHECKPOINTS).mkdir(parents=True)
    with pytest.raises(ConfigError, match="has no saved checkpoints"):
        expand_checkpoints((f"checkpoint:{tmp_path / 'empty'}/step-*",))


def _summary(tmp_path: Path, rates: dict[int, float], task_type: str = C.TASK_MANI) -> dict:
    """A summary of checkpoints of one run at `rates` (step -> success rate over 10 episodes)."""
    run = tmp_path / "run"
    policies, checkpoints = {}, {}
    for step, rate in rates.items():
        model_dir = run / layout.CHECKPOINTS / layout.step_dir_name(step)
        model_dir.mkdir(parents=True)
        (model_dir / layout.TRAIN_STATE).write_text(
            json.dumps({"step": step, layout.TRAIN_SECONDS: 6.0 * step})
        )
        name = f"checkpoint:{run}/{step}"
        task = {"episodes": 10, "success_rate": rate, "oracle_success_rate": min(1.0, rate + 0.2)}
        policies[name] = {"tasks": {TASK: task}}
        checkpoints[name] = {"checkpoint": str(model_dir), "step": step}
    return {"suite": "bridge", "split": "benchmark", "policies": policies, "checkpoints": checkpoints,
            "task_type": task_type}  # fmt: skip


def test_points_pool_the_episodes_and_read_the_training_minutes(tmp_path):
    (points,) = _points(_summary(tmp_path, {20: 0.1, 10: 0.0, 30: 0.5}, C.TASK_NAVI)).values()
    assert [p["step"] for p in points] == [10, 20, 30] and [p["minutes"] for p in points] == [1.0, 2.0, 3.0]
    rate, lo, hi = points[2]["success_rate"]
    assert rate == 0.5 and lo < 0.5 < hi  # 5 of 10, with its Wilson interval
    assert points[0]["oracle_success_rate"][0] == pytest.approx(0.2)


def test_a_curve_is_drawn_for_two_or_more_checkpoints_of_a_run(tmp_path):
    assert write_curve(_summary(tmp_path / "one", {10: 0.2}), tmp_path) is None  # one point: no curve
    path = write_curve(_summary(tmp_path / "two", {10: 0.2, 20: 0.4}), tmp_path)
    assert path == tmp_path / CURVE_FILE and Image.open(path).size[0] > Image.open(path).size[1]  # two panels


def test_runs_of_a_curve_are_named_by_their_path_below_the_common_parent():
    runs = ["runs/study/batch/reference/train", "runs/study/batch/batch-16/train"]
    assert run_labels(runs) == {runs[0]: "reference/train", runs[1]: "batch-16/train"}
    assert run_labels(["runs/a", "runs/b"]) == {"runs/a": "a", "runs/b": "b"}
    assert run_labels(["runs/demo/train"]) == {"runs/demo/train": "train"}


def test_eval_over_a_runs_saved_checkpoints_writes_a_row_each_and_the_curve(tmp_path):
    write_dataset(tmp_path / "mani", [6] * 4, "mani", seed=0)
    train(train_config((str(tmp_path / "mani"),), tmp_path / "run", tasks="mani"))  # saves steps 2 and 4
    config = EvalConfig(policy=(f"checkpoint:{tmp_path / 'run'}/step-*",), tasks=("PutCarrotOnPlate",),
                        episodes=1, max_steps=2, image_size=56, out=str(tmp_path / "eval"))  # fmt: skip
    assert config.policy == (f"checkpoint:{tmp_path / 'run'}/2", f"checkpoint:{tmp_path / 'run'}/4")
    summary = evaluate(config)
    assert [identity["step"] for identity in summary["checkpoints"].values()] == [2, 4]
    assert (tmp_path / "eval" / CURVE_FILE).is_file()
