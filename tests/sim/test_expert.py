"""The scripted Bridge expert: a light twin of the >=95% benchmark requirement (measured by `onevla eval`),
DART perturbation, and its chain of thought."""

import copy

import numpy as np
import pytest

from onevla.sim import contracts as C
from onevla.sim.bridge.expert import BridgeExpert, ExpertConfig
from onevla.sim.bridge.language import object_words
from onevla.sim.bridge.tasks import TASKS

TASK_NAMES = tuple(TASKS)
# Two benchmark configurations (different corner pairs and source yaws) and two training seeds.
EPISODES = [("benchmark", 0), ("benchmark", 13), ("train", 0), ("train", 1)]


def _env(shared_env, task_name: str, split: str):
    kwargs = {"split": split, "randomization": "full"} if split == "train" else {"split": split}
    return shared_env(TASKS[task_name].env_id("WidowX"), **kwargs)


def run_expert(env, seed: int) -> tuple[dict, list]:
    """One full episode (to the env's max_steps): the last info and every ExpertStep."""
    obs, info = env.reset(seed=seed)
    expert = BridgeExpert(env.unwrapped)
    expert.reset(seed)
    steps, done = [], False
    while not done:
        steps.append(expert.act(obs))
        obs, _, terminated, truncated, info = env.step(steps[-1].action)
        done = terminated or truncated
    return info, steps


@pytest.mark.parametrize(("split", "seed"), EPISODES)
@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_expert_succeeds(shared_env, task_name, split, seed):
    """Judged at the last of 120 steps, as the benchmark is; also let go (released_success)."""
    info, _ = run_expert(_env(shared_env, task_name, split), seed)
    assert info["elapsed_steps"] == C.MANI_MAX_STEPS
    assert info["success"] and info["released_success"], info


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_dart_noise_perturbs_executed_action_and_labels_the_clean_one(shared_env, task_name):
    """At every step the label does not depend on the noise drawn (a copy of the expert with another noise
    stream gives the same label and a different action); the executed action differs from the label by
    about noise_pos in translation only; the noisy episode still succeeds."""
    config = ExpertConfig(noise_pos=0.01)
    noise = []
    env = _env(shared_env, task_name, "train")
    seed = 0
    obs, info = env.reset(seed=seed)
    expert = BridgeExpert(env.unwrapped, config)
    expert.reset(seed)
    done = False
    while not done:
        # The same expert in this very state (same phase, variations and waits) drawing other noise; act()
        # rebinds rather than mutates its state, so the real expert is not advanced.
        other = copy.copy(expert)
        other.rng = np.random.default_rng(12345)
        reference = other.act(obs)
        step = expert.act(obs)
        np.testing.assert_array_equal(step.label, reference.label)
        assert step.phase == reference.phase
        if step.phase in ("approach", "lift", "carry"):  # phases with full noise
            assert not np.array_equal(step.action, reference.action)
        np.testing.assert_array_equal(step.action[C.MANI_ROT_SLICE], step.label[C.MANI_ROT_SLICE])
        assert step.action[C.GRIPPER_INDEX] == step.label[C.GRIPPER_INDEX]
        if step.phase in ("approach", "lift", "carry"):
            noise.append(step.action[C.MANI_POS_SLICE] - step.label[C.MANI_POS_SLICE])
        obs, _, terminated, truncated, info = env.step(step.action)
        done = terminated or truncated
    assert 0.006 < np.std(noise) < 0.014  # [m] about noise_pos (a little less where the bounds clip)
    assert info["success"] and info["released_success"], info


@pytest.mark.parametrize("task_name", TASK_NAMES)
def test_chain_of_thought_names_the_source_and_changes_with_the_phase(shared_env, task_name):
    env = _env(shared_env, task_name, "benchmark")
    source = object_words(TASKS[task_name].source)
    _, steps = run_expert(env, 0)
    cots: dict[str, set[str]] = {}
    for step in steps:
        cots.setdefault(step.phase, set()).add(step.cot)
    assert {"approach", "grasp", "lift", "carry", "place", "release", "done"} <= set(cots)
    for phase, texts in cots.items():
        assert all(text.strip() for text in texts), phase
        if phase != "retreat":  # "Subtask: retreat. Next: move the gripper up and away." names nothing
            assert all(source in text for text in texts), (phase, texts)
    subtasks = {phase: {text.split(".")[0] for text in texts} for phase, texts in cots.items()}
    assert all(len(s) == 1 for s in subtasks.values())  # one subtask line per phase
    assert len({next(iter(s)) for s in subtasks.values()}) == len(subtasks)  # and a different one each
