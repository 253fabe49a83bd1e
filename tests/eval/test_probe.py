"""`onevla probe`: the first-action fit recovers known weights; a tiny checkpoint is probed on every task."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from onevla.errors import ConfigError
from onevla.eval.probe import ProbeConfig, fit_first_action, probe
from onevla.sim import contracts as C
from onevla.sim.registry import get_suite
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
        ProbeConfig(checkpoint=str(tmp_path / "run"), episodes=3, draws=1, threads=1, json=str(out))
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
