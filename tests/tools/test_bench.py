"""`onevla bench`: the result's shape and the config checks. No timing is asserted (machines differ)."""

import json
import math

import pytest

from onevla.errors import ConfigError
from onevla.tools.bench import GOALS, NAV_GOALS, BenchConfig, bench_main

EXPECTED_GOALS = {"env_step_overhead": 1.05, "render_overhead": 1.1, "ik_ms": 0.15}
EXPECTED_NAV_GOALS = {"nav_step_overhead": 1.05, "nav_render_ms": 10.0}


def test_bench_main_writes_every_metric_with_its_goal_and_verdict(tmp_path, capsys):
    path = tmp_path / "out" / "bench.json"  # the parent folder does not exist yet
    skip_heavy = dict(datagen_episodes=0, model_presets=(), train_steps=0, eval_episodes=0)
    bench_main(BenchConfig(steps=5, blocks=2, json=str(path), nav_steps=3, **skip_heavy))

    result = json.loads(path.read_text())
    assert set(result) == {"metrics", "blocks", "datagen", "model", "train", "eval", "config", "versions"}
    assert set(EXPECTED_GOALS) == set(GOALS) and set(EXPECTED_NAV_GOALS) == set(NAV_GOALS)
    expected = {**EXPECTED_GOALS, **EXPECTED_NAV_GOALS}
    assert set(result["metrics"]) == set(expected)
    for name, metric in result["metrics"].items():
        assert math.isfinite(metric["value"]) and metric["value"] > 0, name
        assert metric["goal"] == expected[name]
        assert isinstance(metric["ok"], bool)
        assert metric["ok"] == (metric["value"] <= metric["goal"])
        assert metric["unit"] in ("ratio", "ms")
        assert len(result["blocks"][name]) == 2  # one value per block
    assert result["config"]["steps"] == 5 and result["config"]["blocks"] == 2
    assert {"mujoco", "mink", "numpy", "cpu_count", "MUJOCO_GL"} <= set(result["versions"])

    table = capsys.readouterr().out
    for name in expected:
        assert name in table


@pytest.mark.parametrize(
    "field",
    [
        {"steps": 0},
        {"blocks": 0},
        {"task": "NoSuchTask"},
        {"image_size": 100},
        {"image_size": 0},
        {"json": ""},
        {"datagen_episodes": -1},
        {"model_presets": ("paper",)},
        {"model_presets": ("huge",)},
        {"model_reps": 0},
        {"train_steps": 2},
        {"eval_episodes": -1},
        {"nav_steps": -1},
    ],
    ids=lambda f: "-".join(f"{k}={v}" for k, v in f.items()),
)
def test_invalid_bench_config_raises_config_error(field):
    with pytest.raises(ConfigError):
        BenchConfig(**field)


def test_datagen_metrics_compare_one_and_two_workers(tmp_path):
    path = tmp_path / "bench.json"
    only_datagen = dict(datagen_episodes=1, nav_steps=0, model_presets=(), train_steps=0, eval_episodes=0)
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), **only_datagen))
    result = json.loads(path.read_text())
    scaling = result["metrics"]["datagen_scaling_2w"]
    assert scaling["goal"] == 1.8 and scaling["direction"] == ">="
    assert scaling["ok"] == (scaling["value"] >= 1.8)
    rate_1w, rate_2w = result["datagen"]["steady_episodes_per_s"]
    assert rate_1w > 0 and rate_2w > 0
    assert scaling["value"] == pytest.approx(rate_2w / rate_1w)
    assert result["metrics"]["datagen_episodes_per_s"]["value"] == rate_1w


def test_model_metric_compares_a_chunk_with_one_backbone_forward(tmp_path):
    path = tmp_path / "bench.json"
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), datagen_episodes=0, model_presets=("tiny",),
                           model_reps=2, train_steps=0, nav_steps=0, eval_episodes=0))  # fmt: skip
    result = json.loads(path.read_text())
    metric = result["metrics"]["chunk_vs_backbone_tiny"]
    assert metric["goal"] is None and metric["ok"] and metric["value"] > 1  # a chunk includes the backbone
    raw = result["model"]["chunk_vs_backbone_tiny"]
    assert len(raw["backbone_ms"]) == len(raw["chunk_ms"]) == 2 and raw["denoise_steps"] == 10


@pytest.mark.slow
def test_training_metrics_compare_one_and_two_processes(tmp_path):
    """Slow (two torchrun launches); the DDP equivalence itself is covered by tests/train/test_trainer.py."""
    path = tmp_path / "bench.json"
    only_train = dict(datagen_episodes=0, model_presets=(), train_steps=5, nav_steps=0, eval_episodes=0)
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), **only_train))
    result = json.loads(path.read_text())
    assert result["metrics"]["train_samples_per_s"]["value"] > 0
    assert result["metrics"]["ddp_scaling_2p"]["goal"] == 1.6


def test_eval_metrics_time_the_rollout_loop_against_its_parts(tmp_path):
    path = tmp_path / "bench.json"
    only_eval = dict(datagen_episodes=0, model_presets=(), train_steps=0, nav_steps=0, eval_episodes=2)
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), **only_eval))
    result = json.loads(path.read_text())
    overhead = result["metrics"]["eval_step_overhead"]
    assert overhead["goal"] == 1.1 and overhead["value"] >= 1.0  # the loop cannot cost less than its parts
    assert len(result["eval"]["ratios"]) == 2 and result["metrics"]["eval_scaling_2w"]["value"] > 0
