"""The checkpoint policy: checkpoint specs, chunk execution and ensembling, post-processing, seeding,
train/eval preprocessing parity, NaN handling, the blind baseline and navigation, on one tiny checkpoint
trained two steps (built once per module) and the real carrot env."""

import dataclasses
import json
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from onevla.errors import ConfigError
from onevla.eval.checkpoint_policy import (
    CheckpointPolicy,
    PolicyConfig,
    noise_seed,
    postprocess,
    resolve_checkpoint,
)
from onevla.eval.evaluate import EvalConfig, evaluate
from onevla.eval.policies import is_valid_policy, make_policy
from onevla.eval.rollout import run_episode
from onevla.model import batch as B
from onevla.model.processor import history_indices
from onevla.sim import contracts as C
from onevla.train import checkpoint_layout as layout
from onevla.train.config import TrainConfig, model_overrides
from onevla.train.data import TrainData
from onevla.train.trainer import train

sys.path.insert(0, str(Path(__file__).parents[1] / "train"))
from train_helpers import write_dataset  # tests/train is not a package: imported from its folder

TASK = "OneVLA/WidowX-PutCarrotOnPlate-v0"
MAX_STEPS = 6
CAMERAS = (C.CAM_THIRD_PERSON, C.CAM_WRIST)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny run trained 2 steps on a small manipulation dataset: (run dir, data dir, train config)."""
    root = tmp_path_factory.mktemp("ckpt")
    write_dataset(root / "mani", [6] * 4, "mani", seed=0)
    config = TrainConfig(
        preset="tiny", data=(str(root / "mani"),), out=str(root / "run"), tasks="mani", steps=2, batch_size=4,
        model=model_overrides(vision={"image_size": 32}, mani_cameras=CAMERAS), save_every=0, val_every=0,
        progress=False, tensorboard=False, threads=1, warmup_steps=1, val_episodes=0.25,
    )  # fmt: skip
    train(config)
    return root / "run", root / "mani", config


@pytest.fixture(scope="module")
def policy(run):
    """One policy for the module (tests reset it; those that patch its model use monkeypatch)."""
    return CheckpointPolicy(str(run[0]), PolicyConfig())


@pytest.fixture(scope="module")
def env():
    # The env renders at multiples of 28 px; the model's 32 px images are the processor's resize of them.
    env = gym.make(TASK, image_size=28, max_steps=MAX_STEPS, cameras=CAMERAS)
    yield env
    env.close()


def _rollout(env, policy, seed: int) -> tuple[dict, np.ndarray]:
    """run_episode with the executed actions recorded: (result, (steps, 11))."""
    actions = []
    act = policy.act

    def recording(obs):
        actions.append(act(obs))
        return actions[-1]

    policy.act = recording
    try:
        result = run_episode(env, policy, seed)
    finally:
        del policy.act
    return result, np.array(actions)


def _count_calls(monkeypatch, policy, method: str = "sample_actions") -> list:
    """Wrap the model's `method` to record the Sample of every call."""
    samples = []
    real = getattr(policy.model, method)

    def wrapped(sample, *args, **kwargs):
        samples.append(sample)
        return real(sample, *args, **kwargs)

    monkeypatch.setattr(policy.model, method, wrapped)
    return samples


def _nav_obs(step: int, size: int = 28) -> dict:
    """A navigation observation (its egocentric camera) whose image is filled with the step number."""
    image = np.full((size, size, 3), step, np.uint8)
    return {
        C.OBS_IMAGES: {C.CAM_EGO: image},
        C.OBS_INSTRUCTION: "walk to the kitchen and stop by the table",
        C.OBS_STATE: np.zeros(C.STATE_DIM, np.float32),
        C.OBS_TASK: C.TASK_NAVI,
    }


# --- checkpoints ----------------------------------------------------------------------------------------
def test_resolve_checkpoint_accepts_run_step_and_model_directory(run):
    run_dir = run[0]
    step_dir = run_dir / layout.CHECKPOINTS / layout.step_dir_name(2)
    assert resolve_checkpoint(str(run_dir)) == step_dir
    assert resolve_checkpoint(str(run_dir / "step-0000002")) == step_dir
    assert resolve_checkpoint(str(run_dir / "2")) == step_dir
    assert resolve_checkpoint(str(step_dir)) == step_dir
    with pytest.raises(ConfigError, match="no checkpoint step-0000007"):
        resolve_checkpoint(str(run_dir / "7"))
    with pytest.raises(ConfigError, match="looked for a model directory"):
        resolve_checkpoint(str(run_dir.parent / "nothing-here"))


def test_policy_config_rejects_invalid_fields():
    for field, value in (("execute", 0), ("ensemble_decay", -1.0), ("stop_threshold", 1.5), ("weights", "x"),
                         ("num_steps", 0), ("threads", 0), ("draws", 0)):  # fmt: skip
        with pytest.raises(ConfigError, match=field):
            PolicyConfig(**{field: value})
    with pytest.raises(ConfigError, match="num_steps must be None with cot"):
        PolicyConfig(cot=True, num_steps=4)


def test_execute_beyond_the_horizon_is_refused_at_load(run):
    with pytest.raises(ConfigError, match=r"execute must be in 1\.\.5"):
        CheckpointPolicy(str(run[0]), PolicyConfig(execute=6))


def test_ema_weights_by_default_raw_on_request_and_a_warning_without_ema(run, policy, tmp_path):
    assert policy.weights == layout.EMA_FILE
    assert CheckpointPolicy(str(run[0]), PolicyConfig(weights="raw")).weights == "model.safetensors"
    bare = tmp_path / "bare"
    shutil.copytree(resolve_checkpoint(str(run[0])), bare, ignore=shutil.ignore_patterns(layout.EMA_FILE))
    with pytest.warns(UserWarning, match="no ema.safetensors"):
        assert CheckpointPolicy(str(bare)).weights == "model.safetensors"


def test_info_is_json_and_names_checkpoint_step_weights_and_stats(policy):
    info = json.loads(json.dumps(policy.info()))
    assert info["step"] == 2 and info["weights"] == layout.EMA_FILE and info["policy"] == "checkpoint"
    assert info["normalizer"] == policy.model.processor.normalizer.fingerprint()
    assert info["config"]["execute"] == 1 and Path(info["checkpoint"]).name == "step-0000002"


def test_make_policy_builds_checkpoint_and_blind_policies(run):
    assert (
        is_valid_policy("expert") and is_valid_policy(f"checkpoint:{run[0]}") and is_valid_policy("blind:r")
    )
    assert not is_valid_policy("checkpoint:") and not is_valid_policy("nonsense")
    made = make_policy(f"blind:{run[0]}/2", PolicyConfig(execute=1))
    assert made.name == "blind" and made.config.blind and made.config.execute == 1
    assert make_policy(f"checkpoint:{run[0]}").name == "checkpoint"
    with pytest.raises(ConfigError, match=r"valid policies: expert, random, checkpoint:RUN\[/STEP\]"):
        make_policy("nonsense")


# --- closed loop ------------------------------------------------------------------------------------------
def test_rollout_finishes_with_bounded_binarised_manipulation_actions(env, policy):
    result, actions = _rollout(env, policy, seed=3)
    assert result["steps"] == MAX_STEPS and actions.shape == (MAX_STEPS, C.ACTION_DIM)
    assert actions.dtype == np.float32 and np.all(np.isfinite(actions))
    assert np.all(actions >= C.ACTION_LOW) and np.all(actions <= C.ACTION_HIGH)
    assert set(actions[:, C.GRIPPER_INDEX]) <= {C.GRIPPER_CLOSED, C.GRIPPER_OPEN}
    assert np.all(actions[:, C.NAV_SLICE] == 0)


def test_same_seed_same_actions_and_no_state_leaks_across_episodes(env, run, policy):
    _, first = _rollout(env, policy, seed=5)
    _, other = _rollout(env, policy, seed=6)
    _, again = _rollout(env, policy, seed=5)
    _, fresh = _rollout(env, CheckpointPolicy(str(run[0])), seed=5)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)
    assert not np.array_equal(first, other)
    assert noise_seed(5, 2) == noise_seed(5, 2) != noise_seed(5, 4) != noise_seed(6, 2)


@pytest.mark.parametrize("execute", [1, 2, 5])
def test_model_is_called_every_execute_steps(env, run, monkeypatch, execute):
    policy = CheckpointPolicy(str(run[0]), PolicyConfig(execute=execute))
    samples = _count_calls(monkeypatch, policy)
    run_episode(env, policy, seed=0)
    assert policy.call_steps == list(range(0, MAX_STEPS, execute)) and len(samples) == len(policy.call_steps)


def test_ensemble_calls_every_step_and_weights_the_oldest_chunk_most(run, monkeypatch):
    policy = CheckpointPolicy(str(run[0]), PolicyConfig(ensemble=True, ensemble_decay=0.5))
    horizon = policy.horizon
    calls = []

    def fake(sample, seed=None, num_steps=None, draws=1):  # chunk of call c: dx = 0.01 * c at every step
        chunk = np.zeros((horizon, C.ACTION_DIM), np.float32)
        chunk[:, 4] = 0.01 * len(calls)
        calls.append(seed)
        return chunk

    monkeypatch.setattr(policy.model, "sample_actions", fake)
    policy.reset(None, seed=1)
    obs = {C.OBS_IMAGES: {}, C.OBS_INSTRUCTION: "x", C.OBS_STATE: np.zeros(C.STATE_DIM), C.OBS_TASK: "mani"}
    monkeypatch.setattr(policy, "observation_sample", lambda obs: None)
    dx = [policy.act(obs)[4] for _ in range(horizon + 2)]
    assert len(calls) == horizon + 2 and len(set(calls)) == len(calls)  # one call per step, own noise seed
    w = np.exp(-0.5 * np.arange(horizon))
    for t in range(horizon + 2):
        covering = np.arange(max(0, t - horizon + 1), t + 1)  # calls whose chunk covers step t, oldest first
        expected = (w[: len(covering)] * 0.01 * covering).sum() / w[: len(covering)].sum()
        assert dx[t] == pytest.approx(expected, abs=1e-7)
    assert dx[2] < 0.01 * 1  # the plain mean of calls 0, 1, 2 would be 0.01: the oldest weighs most


def test_chain_of_thought_keeps_one_text_per_model_call(env, run):
    policy = CheckpointPolicy(str(run[0]), PolicyConfig(cot=True, execute=3))
    result = run_episode(env, policy, seed=0)
    assert result["steps"] == MAX_STEPS and policy.call_steps == [0, 3]
    assert len(policy.texts) == 2 and all(isinstance(t, str) for t in policy.texts)
    policy.reset(None, 0)
    assert policy.texts == []


# --- preprocessing ----------------------------------------------------------------------------------------
def test_train_and_eval_preprocess_a_recorded_frame_identically(run, policy):
    _, data_dir, config = run
    data = TrainData([str(data_dir)], config.model_config(), config.val_episodes, config.seed)
    item = 3
    trained = data.sample("train", "mani", item, np.random.default_rng(0), augment_px=0)
    obs = {
        C.OBS_IMAGES: {cam: trained.images[cam].copy() for cam in CAMERAS},
        C.OBS_INSTRUCTION: trained.instruction,
        C.OBS_STATE: trained.state.copy(),
        C.OBS_TASK: C.TASK_MANI,
    }
    policy.reset(None, 0)
    processor = policy.model.processor
    eval_batch = processor([policy.observation_sample(obs)])
    train_batch = processor([trained])
    for key in (
        B.INPUT_IDS,
        B.ATTENTION_MASK,
        B.MM_TOKEN_TYPE_IDS,
        B.PIXEL_VALUES,
        B.IMAGE_GRID_THW,
        B.STATE,
    ):
        torch.testing.assert_close(eval_batch[key], train_batch[key], rtol=0, atol=0, msg=key)


# --- safety -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_model_output_ends_the_episode_without_stepping(env, policy, monkeypatch, bad):
    horizon = policy.horizon
    monkeypatch.setattr(policy.model, "sample_actions", lambda *a, **k: np.full((horizon, C.ACTION_DIM), bad))
    result = run_episode(env, policy, seed=0)
    assert result["failure_reason"] == C.FAIL_NAN_ACTION and result["steps"] == 0
    assert not result[C.INFO_SUCCESS]


def test_postprocess_keeps_non_finite_values_and_clips_finite_ones():
    assert np.isnan(np.clip(np.float32(np.nan), -1, 1))  # the rollout's NaN check relies on this
    raw = np.zeros(C.ACTION_DIM, np.float32)
    raw[4], raw[C.GRIPPER_INDEX] = np.nan, 0.3
    assert np.isnan(postprocess(raw, C.TASK_MANI, PolicyConfig())[4])
    raw[4] = np.inf
    assert not np.all(np.isfinite(postprocess(raw, C.TASK_NAVI, PolicyConfig())))
    raw[4], raw[0], raw[5] = 1.0, 0.7, -3.0
    out = postprocess(raw, C.TASK_MANI, PolicyConfig())
    assert out[4] == C.MAX_DELTA_POS and out[5] == -C.MAX_DELTA_POS and out[0] == 0
    assert out[C.GRIPPER_INDEX] == C.GRIPPER_OPEN
    raw[C.GRIPPER_INDEX] = -0.2
    assert postprocess(raw, C.TASK_MANI, PolicyConfig())[C.GRIPPER_INDEX] == C.GRIPPER_CLOSED
    assert postprocess(raw, C.TASK_MANI, PolicyConfig(binarize_gripper=False))[C.GRIPPER_INDEX] == np.float32(
        -0.2
    )


# --- what the checkpoint trained ----------------------------------------------------------------------------
def test_a_task_the_checkpoint_never_trained_or_other_recorded_settings_are_named(policy):
    from onevla.sim.bridge.env import BridgeEnvConfig
    from onevla.sim.nav.env import NavEnvConfig

    assert policy.mismatch_warnings(C.TASK_MANI, BridgeEnvConfig(image_size=28)) == []  # as recorded
    (never,) = policy.mismatch_warnings(C.TASK_NAVI, NavEnvConfig())
    assert "never trained navi (it trained mani, by its train_state.json)" in never
    (size,) = policy.mismatch_warnings(C.TASK_MANI, BridgeEnvConfig(image_size=56))
    assert "recorded with image_size 28; this evaluation's envs have image_size 56" in size


def test_evaluating_a_manipulation_checkpoint_on_navigation_warns_and_runs(run, tmp_path):
    config = EvalConfig(policy=(f"checkpoint:{run[0]}",), suite="r2r", episodes=1, max_steps=2, image_size=56,
                        out=str(tmp_path))  # fmt: skip
    with pytest.warns(UserWarning, match="never trained navi"):
        summary = evaluate(config)
    assert summary["policies"][f"checkpoint:{run[0]}"]["tasks"]["OneVLA/Nav-R2R-v0"]["episodes"] == 1


# --- blind and navigation ---------------------------------------------------------------------------------
def test_blind_policy_shows_the_model_only_zero_images(env, run, policy, monkeypatch):
    blind = CheckpointPolicy(str(run[0]), PolicyConfig(blind=True))
    assert blind.name == "blind"
    samples = _count_calls(monkeypatch, blind)
    _, blind_actions = _rollout(env, blind, seed=4)
    assert samples and all(
        im.shape == (28, 28, 3) and not im.any() for s in samples for im in s.images.values()
    )
    seen = _count_calls(monkeypatch, policy)
    _, actions = _rollout(env, policy, seed=4)
    assert any(im.any() for im in seen[0].images.values())
    assert not np.array_equal(blind_actions, actions)


@pytest.mark.parametrize("blind", [False, True])
def test_navigation_acts_one_hot_and_shows_history_by_the_model_rule(run, monkeypatch, blind):
    policy = CheckpointPolicy(str(run[0]), PolicyConfig(execute=1, blind=blind))
    samples = _count_calls(monkeypatch, policy)
    policy.reset(None, seed=0)
    k = policy.model.config.max_history_frames
    for t in range(12):
        action = policy.act(_nav_obs(t))
        assert action.sum() == 1 and set(action[C.NAV_SLICE]) <= {0, 1} and not action[C.MANI_SLICE].any()
        assert policy.history_steps == history_indices(t, k)
        history = samples[-1].history
        assert len(history) == min(t, k)
        expected = [0] * len(history) if blind else history_indices(t, k)
        assert [int(f[0, 0, 0]) for f in history] == expected and all(f.shape == (28, 28, 3) for f in history)


def test_stop_threshold_rule_on_a_patched_prediction(run, monkeypatch):
    probs = np.array([0.5, 0.1, 0.05, 0.3], np.float32)  # forward most likely, STOP at 0.3

    def command(stop_threshold, p=probs):
        policy = CheckpointPolicy(str(run[0]), PolicyConfig(stop_threshold=stop_threshold))
        chunk = np.zeros((policy.horizon, C.ACTION_DIM), np.float32)
        chunk[:, C.NAV_SLICE] = p
        chunk[:, 4] = 0.02  # a manipulation dim: must come out zero
        monkeypatch.setattr(policy.model, "sample_actions", lambda *a, **k: chunk)
        policy.reset(None, 0)
        action = policy.act(_nav_obs(0))
        assert action.sum() == 1 and action[4] == 0
        return C.ACTION_NAMES[int(np.argmax(action))]

    assert command(None) == "p_forward"
    assert command(0.25) == "p_stop"
    assert command(0.3) == "p_stop"  # >= the threshold
    assert command(0.4) == "p_forward"
    assert command(0.4, np.array([0.1, 0.2, 0.05, 0.9], np.float32)) == "p_stop"
    assert command(0.95, np.array([0.1, 0.2, 0.05, 0.9], np.float32)) == "p_turn_left"  # argmax without STOP
    assert command(None, np.array([0.1, 0.2, 0.05, 0.9], np.float32)) == "p_stop"


def test_act_before_reset_is_a_clear_error(run):
    with pytest.raises(ConfigError, match="reset"):
        CheckpointPolicy(str(run[0])).act(_nav_obs(0))


def test_config_fields_reach_the_model(run, monkeypatch):
    policy = CheckpointPolicy(str(run[0]), PolicyConfig(num_steps=3, execute=1, draws=4))
    seen = []
    real = policy.model.sample_actions

    def spy(sample, seed=None, num_steps=None, draws=1):
        seen.append((num_steps, draws))
        return real(sample, seed=seed, num_steps=num_steps, draws=draws)

    monkeypatch.setattr(policy.model, "sample_actions", spy)
    policy.reset(None, 0)
    policy.act(_nav_obs(0))
    assert seen == [(3, 4)]
    assert dataclasses.asdict(policy.config)["num_steps"] == 3
