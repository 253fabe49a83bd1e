"""The shortest-path expert: reaches the goal, labels are one-hot unified actions with reasoning, its
perturbation executes random commands while the labels stay clean, and info's metrics agree with
metrics.py."""

import gymnasium as gym
import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.nav import metrics as M
from onevla.sim.nav.expert import NavExpert, NavExpertConfig


def _run(env_id: str, seeds, p_random: float = 0.0, **kwargs):
    env = gym.make(env_id, image_size=56, split="val_unseen", **kwargs)
    base = env.unwrapped
    expert = NavExpert(base, NavExpertConfig(p_random=p_random))
    results, steps = [], []
    try:
        for seed in seeds:
            obs, info = env.reset(seed=seed)
            expert.reset(seed)
            positions = [np.array(base.pose()[:2])]
            done = False
            while not done:
                step = expert.act(obs)
                steps.append(step)
                obs, _, term, trunc, info = env.step(step.action)
                positions.append(np.array(base.pose()[:2]))
                done = term or trunc
            results.append((info, np.array(positions), base.layout.episode))
    finally:
        env.close()
    return results, steps


@pytest.mark.parametrize("env_id", ["OneVLA/Nav-R2R-v0", "OneVLA/Nav-RxR-v0"])
def test_expert_reaches_the_goal_on_unseen_houses(env_id):
    """The light twin of the slow test below (6 episodes per style; the README reports 100+ per style)."""
    results, steps = _run(env_id, range(100, 106))
    assert all(info[C.INFO_SUCCESS] for info, _, _ in results)
    assert np.mean([info[C.INFO_SPL] for info, _, _ in results]) > 0.9
    for step in steps:
        assert step.label.dtype == np.float32 and step.label.shape == (C.ACTION_DIM,)
        assert (
            step.label.sum() == 1
            and step.label[C.NAV_SLICE].max() == 1
            and np.array_equal(step.label, step.action)
        )
        assert step.cot.startswith("I am in") and "m away" in step.cot
    assert steps[-1].phase == "done" and "stop" in steps[-1].cot


def test_info_metrics_are_the_metric_functions_of_the_trajectory():
    results, _ = _run("OneVLA/Nav-R2R-v0", [7])
    info, positions, episode = results[0]
    reference = M.resample(episode.reference_path)
    assert info[C.INFO_PATH_LENGTH] == pytest.approx(M.path_length(positions))
    assert info[C.INFO_NDTW] == pytest.approx(M.ndtw(positions, reference))
    assert info[C.INFO_SPL] == pytest.approx(M.spl(True, episode.reference_length, M.path_length(positions)))
    assert info[C.INFO_SDTW] == pytest.approx(info[C.INFO_NDTW])
    assert info[C.INFO_ORACLE_SUCCESS] and info[C.INFO_DISTANCE_TO_GOAL] <= M.SUCCESS_RADIUS


def test_perturbed_expert_executes_random_commands_and_labels_its_correction():
    results, steps = _run("OneVLA/Nav-R2R-v0", range(3), p_random=0.3)
    perturbed = [s for s in steps if not np.array_equal(s.action, s.label)]
    assert len(perturbed) > 0.1 * len(steps)
    assert all(s.action[C.NAV_STOP_INDEX] == 0 for s in perturbed)  # never a random STOP
    assert sum(info[C.INFO_SUCCESS] for info, _, _ in results) >= 2


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["OneVLA/Nav-R2R-v0", "OneVLA/Nav-RxR-v0"])
def test_expert_success_rate_on_val_unseen_is_at_least_98_percent(env_id):
    results, _ = _run(env_id, range(100))
    assert np.mean([info[C.INFO_SUCCESS] for info, _, _ in results]) >= 0.98
