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
    bench_main(BenchConfig(steps=5, blocks=2, json=str(path), datagen_episodes=0, nav_steps=3))

    result = json.loads(path.read_text())
    assert set(result) == {"metrics", "blocks", "datagen", "config", "versions"}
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
        {"nav_steps": -1},
    ],
    ids=lambda f: "-".join(f"{k}={v}" for k, v in f.items()),
)
def test_invalid_bench_config_raises_config_error(field):
    with pytest.raises(ConfigError):
        BenchConfig(**field)


def test_datagen_metrics_compare_one_and_two_workers(tmp_path):
    path = tmp_path / "bench.json"
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), datagen_episodes=1, nav_steps=0))
    result = json.loads(path.read_text())
    scaling = result["metrics"]["datagen_scaling_2w"]
    assert scaling["goal"] == 1.8 and scaling["direction"] == ">="
    assert scaling["ok"] == (scaling["value"] >= 1.8)
    rate_1w, rate_2w = result["datagen"]["steady_episodes_per_s"]
    assert rate_1w > 0 and rate_2w > 0
    assert scaling["value"] == pytest.approx(rate_2w / rate_1w)
    assert result["metrics"]["datagen_episodes_per_s"]["value"] == rate_1w
