"""`onevla bench`: the result's shape and the config checks. No timing is asserted (machines differ)."""

import json
import math
import sys
from pathlib import Path

import pytest
import torch

from onevla.errors import ConfigError
from onevla.tools import bench_model, bench_train, flops
from onevla.tools.bench import GOALS, NAV_GOALS, BenchConfig, bench_main

sys.path.insert(0, str(Path(__file__).parents[1] / "train"))  # the training tests' dataset writer
from train_helpers import write_dataset

EXPECTED_GOALS = {"env_step_overhead": 1.05, "render_overhead": 1.1, "ik_ms": 0.15}
EXPECTED_NAV_GOALS = {"nav_step_overhead": 1.05, "nav_render_ms": 10.0}


def test_bench_main_writes_every_metric_with_its_goal_and_verdict(tmp_path, capsys):
    path = tmp_path / "out" / "bench.json"  # the parent folder does not exist yet
    skip_heavy = dict(datagen_episodes=0, model_presets=(), train_steps=0, eval_episodes=0, flops_presets=(),
                      mfu_blocks=0, speedup_steps=0)  # fmt: skip
    bench_main(BenchConfig(steps=5, blocks=2, json=str(path), nav_steps=3, **skip_heavy))

    result = json.loads(path.read_text())
    assert set(result) == {"metrics", "blocks", "datagen", "model", "train", "eval", "config", "versions"}
    assert set(EXPECTED_GOALS) == set(GOALS) and set(EXPECTED_NAV_GOALS) == set(NAV_GOALS)
    franka = {f"{name}_franka": goal for name, goal in EXPECTED_GOALS.items()}  # the second arm, same goals
    expected = {**EXPECTED_GOALS, **franka, **EXPECTED_NAV_GOALS}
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
        {"robots": ("ur5",)},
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
        {"flops_presets": ("paper",)},
        {"mfu_blocks": -1},
        {"speedup_steps": -1},
    ],
    ids=lambda f: "-".join(f"{k}={v}" for k, v in f.items()),
)
def test_invalid_bench_config_raises_config_error(field):
    with pytest.raises(ConfigError):
        BenchConfig(**field)


def test_datagen_metrics_compare_one_and_two_workers(tmp_path):
    path = tmp_path / "bench.json"
    only_datagen = dict(datagen_episodes=1, nav_steps=0, model_presets=(), train_steps=0, eval_episodes=0,
                        flops_presets=(), mfu_blocks=0, speedup_steps=0)  # fmt: skip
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
                           model_reps=2, train_steps=0, nav_steps=0, eval_episodes=0, flops_presets=(),
                           mfu_blocks=0, speedup_steps=0))  # fmt: skip
    result = json.loads(path.read_text())
    metric = result["metrics"]["chunk_vs_backbone_tiny"]
    assert metric["goal"] is None and metric["ok"] and metric["value"] > 1  # a chunk includes the backbone
    raw = result["model"]["chunk_vs_backbone_tiny"]
    assert len(raw["backbone_ms"]) == len(raw["chunk_ms"]) == 2 and raw["denoise_steps"] == 10
    cached = result["metrics"]["cached_speedup_tiny"]
    assert cached["goal"] is None and cached["ok"] and cached["direction"] == ">=" and cached["value"] > 1
    assert len(result["model"]["cached_speedup_tiny"]["recomputed_ms"]) == 2


@pytest.mark.slow
def test_training_metrics_compare_one_and_two_processes(tmp_path):
    """Slow (two torchrun launches); the DDP equivalence itself is covered by tests/train/test_trainer.py."""
    path = tmp_path / "bench.json"
    only_train = dict(datagen_episodes=0, model_presets=(), train_steps=5, nav_steps=0, eval_episodes=0,
                      flops_presets=(), mfu_blocks=0, speedup_steps=0)  # fmt: skip
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), **only_train))
    result = json.loads(path.read_text())
    assert result["metrics"]["train_samples_per_s"]["value"] > 0
    assert result["metrics"]["ddp_scaling_2p"]["goal"] == 1.6


def test_eval_metrics_time_the_rollout_loop_and_the_server_against_their_parts(tmp_path):
    path = tmp_path / "bench.json"
    only_eval = dict(datagen_episodes=0, model_presets=(), train_steps=0, nav_steps=0, eval_episodes=2,
                     flops_presets=(), mfu_blocks=0, speedup_steps=0)  # fmt: skip
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), **only_eval))
    result = json.loads(path.read_text())
    overhead = result["metrics"]["eval_step_overhead"]
    assert overhead["goal"] == 1.1 and overhead["value"] >= 1.0  # the loop cannot cost less than its parts
    assert len(result["eval"]["ratios"]) == 2 and result["metrics"]["eval_scaling_2w"]["value"] > 0
    served = result["metrics"]["serve_overhead"]
    assert served["goal"] == 1.2 and served["value"] > 0 and len(result["eval"]["serve"]["ratios"]) == 4
    sizes = result["eval"]["serve"]["bytes_per_call"]  # one 112 px camera of two, any env size
    assert sizes["sent_224"] == sizes["sent_112"] < sizes["all_cameras_112"] < sizes["all_cameras_224"]


# --- FLOP counting, train_mfu, train_speedup, FLOPs per sample, cached_speedup ------------------------------
def _assert_ratio_metric(metric: dict, goal: float | None) -> None:
    """A well-formed ">=" metric: its keys, a finite positive value, its goal and the verdict."""
    assert set(metric) == {"value", "goal", "ok", "unit", "direction"}
    assert math.isfinite(metric["value"]) and metric["value"] > 0
    assert metric["goal"] == goal and metric["direction"] == ">=" and metric["unit"] == "ratio"
    assert metric["ok"] is (goal is None or metric["value"] >= goal)


def test_flop_count_of_a_linear_layer_is_what_arithmetic_says():
    m, k, n = 8, 16, 32
    layer, x = torch.nn.Linear(k, n), torch.randn(m, k, requires_grad=True)
    report = flops.count(lambda: layer(x).sum().backward())
    # forward x W^T + b: 2 m k n; backward dx = dy W and dW = dy^T x: 2 m k n each (the bias add is free)
    assert report.by_op == {"addmm": 2 * m * k * n, "mm": 4 * m * k * n}
    assert report.total == report.matmul_flops == 6 * m * k * n and report.matmul_share == 1.0
    assert sorted((mm.m, mm.k, mm.n) for mm in report.matmuls) == sorted([(m, k, n), (m, n, k), (n, m, k)])
    replay = flops.MatmulReplay(report.matmuls)
    assert replay.flops == report.total and len(replay.calls) == 3 and replay.run() > 0


def test_cpu_attention_is_counted_as_its_batched_products():
    """FlopCounterMode does not know the CPU attention kernel: its FLOPs are the GPU kernels' formulas, two
    (B H, S_q, d) x (d, S_k)-sized products forward and five backward, and the log holds those products."""
    b, h, s_q, s_k, d = 2, 4, 10, 12, 8
    q = torch.randn(b, h, s_q, d, requires_grad=True)
    k, v = (torch.randn(b, h, s_k, d, requires_grad=True) for _ in range(2))
    report = flops.count(lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v).sum().backward())
    product = 2 * b * h * s_q * s_k * d
    assert report.total == 7 * product == report.matmul_flops and len(report.matmuls) == 7


@pytest.fixture(scope="module")
def train_data(tmp_path_factory):
    """[a manipulation dataset], [a navigation-shaped one], 4 episodes of 6 frames each."""
    root = tmp_path_factory.mktemp("bench_data")
    write_dataset(root / "mani", [6] * 4, "mani", seed=0)
    write_dataset(root / "navi", [6] * 4, "navi", seed=10)
    return [root / "mani"], [root / "navi"]


def test_train_mfu_compares_a_training_step_with_its_bare_matmuls(train_data):
    metric, raw = bench_train.train_mfu(train_data[0][0], blocks=1, batch=2)
    _assert_ratio_metric(metric, 0.6)
    assert raw["step_flops"] > raw["matmul_flops"] > 0  # the CNN tower's convolutions are not products
    assert raw["matmul_share"] == pytest.approx(raw["matmul_flops"] / raw["step_flops"])
    assert raw["batch"] == 2 and len(raw["step_s"]) == len(raw["matmul_s"]) == 1
    step_rate, matmul_rate = raw["step_flops"] / raw["step_s"][0], raw["matmul_flops"] / raw["matmul_s"][0]
    assert metric["value"] == pytest.approx(step_rate / matmul_rate)


def test_train_speedup_times_both_paths_on_the_same_batches(train_data):
    metrics, raw = bench_train.train_speedup(*train_data, steps=1, batch=2)
    assert set(metrics) == {"train_speedup_mani", "train_speedup_mixed"}
    for name, batch in (("mani", "mani"), ("mixed", "mixed")):
        _assert_ratio_metric(metrics[f"train_speedup_{name}"], 1.5)
        r = raw[batch]
        assert r["reference_samples_per_s"] > 0 and r["fast_samples_per_s"] > 0
        assert metrics[f"train_speedup_{name}"]["value"] == pytest.approx(
            r["reference_s"][0] / r["fast_s"][0]
        )
        for path in ("reference", "fast"):  # the phases add up to the step
            phases = sum(r[f"{path}{phase}_s"][0] for phase in ("_draw", "_processor", "_model"))
            assert phases == pytest.approx(r[f"{path}_s"][0])


def test_cached_speedup_compares_a_recomputed_and_a_cached_chunk():
    metric, raw = bench_model.cached_speedup("tiny", 1)
    _assert_ratio_metric(metric, None)
    assert bench_model.CACHED_GOAL == {"small": 6.0}
    assert raw["max_abs_difference"] <= bench_model.CHUNK_TOLERANCE and raw["denoise_steps"] == 10
    assert len(raw["cached_ms"]) == len(raw["recomputed_ms"]) == 1


def test_cached_speedup_fails_when_the_recomputed_chunk_differs(monkeypatch):
    """A recompute that integrates from other noise (a seeding bug) is caught, not timed."""
    real = bench_model.recomputed_chunk
    monkeypatch.setattr(bench_model, "recomputed_chunk",
                        lambda model, batch, noise: real(model, batch, torch.randn_like(noise)))  # fmt: skip
    with pytest.raises(bench_model.ChunkMismatch, match="differs from the cached one"):
        bench_model.cached_speedup("tiny", 1)


def test_flops_per_sample_are_recorded_per_kind_with_their_tokens(tmp_path, capsys):
    path = tmp_path / "bench.json"
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), datagen_episodes=0, model_presets=(),
                           train_steps=0, nav_steps=0, eval_episodes=0, flops_presets=("tiny",),
                           mfu_blocks=0, speedup_steps=0))  # fmt: skip
    result = json.loads(path.read_text())
    metrics, raw = result["metrics"], result["model"]["flops_per_sample"]["tiny"]
    kinds = ("mani", "navi", "vqa")
    assert {f"{m}_{kind}_tiny" for m in ("train_gflop", "tokens") for kind in kinds} <= set(metrics)
    for kind in kinds:
        gflop, tokens = metrics[f"train_gflop_{kind}_tiny"], metrics[f"tokens_{kind}_tiny"]
        assert gflop["unit"] == "GFLOP" and gflop["goal"] is None and gflop["ok"] is True
        assert math.isfinite(gflop["value"]) and gflop["value"] > 0
        assert gflop["value"] == pytest.approx(raw[kind]["flops"] / 1e9)
        assert tokens["unit"] == "tokens" and isinstance(tokens["value"], int) and tokens["value"] > 0
        assert 0 < raw[kind]["matmul_share"] < 1  # products and the CNN tower's convolutions
    # 8 history frames: more tokens and more FLOPs than a manipulation frame
    assert metrics["tokens_navi_tiny"]["value"] > metrics["tokens_mani_tiny"]["value"]
    assert metrics["train_gflop_navi_tiny"]["value"] > metrics["train_gflop_mani_tiny"]["value"]
    table = capsys.readouterr().out
    assert "train_gflop_navi_tiny" in table and f"{metrics['tokens_mani_tiny']['value']} tokens" in table


@pytest.mark.slow
def test_training_perf_metrics_on_recorded_data(tmp_path):
    """Slow (records a bridge and an r2r dataset; batch 32): train_mfu and train_speedup via bench_main."""
    path = tmp_path / "bench.json"
    only = dict(datagen_episodes=0, model_presets=(), train_steps=0, nav_steps=0, eval_episodes=0,
                flops_presets=(), mfu_blocks=1, speedup_steps=1)  # fmt: skip
    bench_main(BenchConfig(steps=2, blocks=1, json=str(path), **only))
    result = json.loads(path.read_text())
    assert set(result["metrics"]) >= {"train_mfu", "train_speedup_mani", "train_speedup_mixed"}
    _assert_ratio_metric(result["metrics"]["train_mfu"], 0.6)
    assert result["train"]["mfu"]["batch"] == 32 and "samples_per_s" not in result["train"]
