"""`onevla probe`: the first-action fit recovers known weights; a tiny checkpoint is probed on every task."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from onevla.errors import ConfigError
from onevla.eval.probe import ProbeConfig, calibrate_stop_threshold, fit_first_action, probe
from onevla.sim import contracts as C
from onevla.sim.registry import get_suite, make
from onevla.train.config import TrainConfig, model_overrides
from onevla.train.trainer import train

sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
from train_helpers import write_dataset  # tests/train is not a package: imported from its folder


def test_the_fit_recovers_known_weights_on_source_and_target_directions():
    rng = np.random.default_rng(0)
    to_source, to_target = rng.normal(size=(24, 2)), rng.normal(size=(24, 2))
    u_src, u_tgt = (v / np.linalg.norm(v, axis=1, keepdims=True) for v in (to_source, to_target))
    actions = 0.028 * u_src - 0.004 * u_tgt + 0.001
    fit = fit_first_action(actions, to_source, to_target)
    assert fit == pytest.approx({"a": 0.028, "b": -0.004, "c": 0.001}, abs=1e-9)


def test_a_tiny_checkpoint_is_probed_on_every_bridge_task(tmp_path):
    write_dataset(tmp_path / "mani", [6] * 4, C.TASK_MANI, keypoints=True)
    train(TrainConfig(preset="tiny", data=(str(tmp_path / "mani"),), out=str(tmp_path / "run"), tasks="mani",
                      steps=2, batch_size=4, model=model_overrides(vision={"image_size": 32}), save_every=0,
                      val_every=0, progress=False, tensorboard=False, threads=1, warmup_steps=1,
                      val_episodes=0.25))  # fmt: skip
    out = tmp_path / "probe.json"
    result = probe(
        ProbeConfig(
            checkpoint=str(tmp_path / "run"), image_size=28, episodes=3, draws=1, threads=1, json=str(out)
        )
    )
    assert list(result) == list(get_suite("bridge").env_ids)
    for row in result.values():
        assert all(np.isfinite(row[k]) for k in ("a_mm", "b_mm", "c_mm")) and row["episodes"] == 3
        assert set(row["keypoint_rms_px"]) == {"source", "target", "tcp"}
        assert all(0 <= v < 2 * np.sqrt(2) * 16 for v in row["keypoint_rms_px"].values())  # 32 px image
    assert json.loads(out.read_text())["tasks"] == result


def test_a_probe_with_too_few_episodes_is_a_clear_error():
    with pytest.raises(ConfigError, match="episodes must be >= 3"):
        ProbeConfig(checkpoint="runs/x", episodes=2)


def test_a_navigation_checkpoint_is_probed_along_the_experts_paths(tmp_path):
    write_dataset(tmp_path / "navi", [6] * 4, C.TASK_NAVI, seed=0)
    train(TrainConfig(preset="tiny", data=(str(tmp_path / "navi"),), out=str(tmp_path / "run"), tasks="navi",
                      steps=2, batch_size=4, model=model_overrides(vision={"image_size": 32}), save_every=0,
                      val_every=0, progress=False, tensorboard=False, threads=1, warmup_steps=1,
                      val_episodes=0.25))  # fmt: skip
    config = ProbeConfig(checkpoint=str(tmp_path / "run"), suite="r2r", split="val_seen", image_size=28,
                         episodes=3, threads=1, num_steps=2)  # fmt: skip
    ((env_id, row),) = probe(config).items()
    assert env_id in get_suite("r2r").env_ids and row["episodes"] == 3
    # The probe executes the expert's commands only: its rows count exactly the expert's own episodes.
    expert_counts = np.zeros(len(C.NAV_COMMANDS), int)
    truth = []  # where the path runs ahead at every state the expert visits
    env = make(env_id, split="val_seen", image_size=28)
    expert = get_suite("r2r").make_expert(env.unwrapped, 0.0, 0.0)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        expert.reset(seed)
        done = False
        while not done:
            step = expert.act(obs)
            expert_counts[step.command] += 1
            truth.append(env.unwrapped.image_keypoints())
            obs, _, terminated, truncated, _ = env.step(step.action)
            done = terminated or truncated
    env.close()
    confusion = np.array(row["confusion"])
    assert confusion.sum(1).tolist() == expert_counts.tolist() and row["steps"] == expert_counts.sum()
    assert expert_counts[C.NAV_STOP_INDEX] == 3  # each episode ends on the expert's STOP
    assert row["agreement"] == pytest.approx(np.trace(confusion) / confusion.sum(), abs=1e-4)
    for i, name in enumerate(C.NAV_COMMANDS):
        assert row["recall"][name] == pytest.approx(confusion[i, i] / confusion[i].sum(), abs=1e-4)
    assert row["stop_at_goal"] == pytest.approx(confusion[C.NAV_STOP_INDEX, C.NAV_STOP_INDEX] / 3, abs=1e-4)
    assert 0 <= row["early_stop"] <= 1 and 0 <= row["goal_scores_highest"] <= 1
    assert np.isfinite(row["p_stop_goal"]) and np.isfinite(row["p_stop_before"])
    assert row["stop_threshold"] is None or 0 < row["stop_threshold"] < 1
    assert 0 <= row["threshold_stop_at_goal"] <= 1
    # The tiny preset has a keypoint head: its maps are scored against the path's keypoints at every state,
    # beside always guessing their mean (the RMS of the truth about its mean, 16 px to the model's unit).
    names = ["path_1.5m", "path_3m", "path_5m"]
    assert list(row["keypoint_rms_px"]) == names and list(row["keypoint_rms_px_mean"]) == names
    truth = np.array(truth).reshape(len(truth), 3, 2)
    spread = np.sqrt(((truth - truth.mean(0)) ** 2).sum(-1).mean(0)) * 16
    assert list(row["keypoint_rms_px_mean"].values()) == pytest.approx(spread, abs=0.01)
    assert all(0 <= v < 2 * np.sqrt(2) * 16 for v in row["keypoint_rms_px"].values())  # 32 px image


def test_the_calibrated_stop_threshold_stops_the_most_episodes_at_their_goal_and_not_before():
    # Episode intervals (before, goal]: the first three overlap on (0.4, 0.5]; the fourth only stops at 0.9.
    goal, before = [0.5, 0.6, 0.7, 0.95, 0.2], [0.3, 0.4, 0.1, 0.85, 0.6]
    threshold, share = calibrate_stop_threshold(goal, before)
    assert 0.4 < threshold <= 0.5 and share == pytest.approx(3 / 5)
    assert sum(b < threshold <= g for b, g in zip(before, goal, strict=True)) == 3
    # A goal never above its earlier scores stops no episode at its goal; no episodes, nothing to say.
    assert calibrate_stop_threshold([0.2], [0.6]) == (None, 0.0)
    assert calibrate_stop_threshold([], []) == (None, None)
    # An expert that stops at its first step has no earlier score: any threshold up to its goal score works.
    threshold, share = calibrate_stop_threshold([0.3], [-np.inf])
    assert 0 < threshold <= 0.3 and share == 1.0


def test_the_split_defaults_to_the_suites_evaluation_split_and_a_wrong_one_is_a_clear_error():
    assert ProbeConfig(checkpoint="runs/x").split == "benchmark"
    assert ProbeConfig(checkpoint="runs/x", suite="rxr").split == "val_unseen"
    with pytest.raises(ConfigError, match="split"):
        ProbeConfig(checkpoint="runs/x", suite="r2r", split="benchmark")
