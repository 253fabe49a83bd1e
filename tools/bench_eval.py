"""The evaluation part of `onevla bench`: what closed-loop rollouts of a checkpoint cost beyond their parts.

A tiny OneVLA with random weights is saved as a checkpoint (its speed does not depend on the values), and
the checkpoint policy (execute 2 of 5) drives the carrot env at 112 px:
- `eval_step_overhead`: the rollout loop's time per step (`eval.rollout.run_episode`) over the sum of its
  two parts, `env.step` and the policy's `act` (which holds the model call every second step), timed
  inside the same episodes: what the loop itself adds (goal <= 1.1).
- `eval_scaling_2w`: episodes per second with 2 spawned workers over 1 (one torch thread each), steady
  rates from the first finished episode to the last, so worker start-up (imports, model load) is not
  counted.
"""

import tempfile
import time
from pathlib import Path

OVERHEAD_GOAL = 1.1
TASK = "OneVLA/WidowX-PutCarrotOnPlate-v0"
MAX_STEPS = 30  # control steps per bench episode


def _tiny_checkpoint(directory: Path) -> Path:
    from onevla.model.config import make_config
    from onevla.tools.bench_model import untrained_model

    untrained_model(make_config("tiny")).save_pretrained(directory)
    return directory


class _Timed:
    """Wraps a callable and sums the seconds spent in it."""

    def __init__(self, fn):
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0


def _step_overhead(model_dir: Path, episodes: int) -> dict:
    import gymnasium as gym
    import torch

    import onevla.sim.registration  # noqa: F401
    from onevla.eval.checkpoint_policy import CheckpointPolicy, PolicyConfig
    from onevla.eval.rollout import run_episode

    threads = torch.get_num_threads()
    policy = CheckpointPolicy(str(model_dir), PolicyConfig(execute=2, weights="raw", threads=1))
    env = gym.make(TASK, max_steps=MAX_STEPS)
    try:
        run_episode(env, policy, seed=999)  # warm-up: caches, the renderer, the allocator
        ratios = []
        for seed in range(episodes):
            step, act = _Timed(env.step), _Timed(policy.act)
            env.step, policy.act = step, act
            t0 = time.perf_counter()
            run_episode(env, policy, seed)
            total = time.perf_counter() - t0
            del env.step, policy.act  # back to the class's methods
            ratios.append(total / (step.seconds + act.seconds))
    finally:
        env.close()
        torch.set_num_threads(threads)
    return {"ratios": ratios}


def _rate(model_dir: Path, workers: int, episodes: int) -> float:
    from onevla.eval.checkpoint_policy import PolicyConfig
    from onevla.eval.parallel import Item, Setup, run_items

    items = [Item(f"checkpoint:{model_dir}", TASK, seed, False) for seed in range(episodes)]
    setup = Setup("bridge", {"max_steps": MAX_STEPS}, PolicyConfig(weights="raw"), str(model_dir))
    finished: list[float] = []
    run_items(items, workers, setup, lambda item, result: finished.append(time.perf_counter()))
    return (len(finished) - 1) / (finished[-1] - finished[0])


def eval_metrics(episodes: int) -> tuple[dict, dict]:
    """(metrics, raw) of the two eval metrics, `episodes` episodes per measurement."""
    import statistics

    with tempfile.TemporaryDirectory() as tmp:
        model_dir = _tiny_checkpoint(Path(tmp) / "tiny")
        overhead = _step_overhead(model_dir, episodes)
        rate_1w = _rate(model_dir, 1, 2 * episodes)
        rate_2w = _rate(model_dir, 2, 2 * episodes)
    value = float(statistics.median(overhead["ratios"]))
    scaling = rate_2w / rate_1w
    metrics = {
        "eval_step_overhead": {"value": value, "goal": OVERHEAD_GOAL, "ok": bool(value <= OVERHEAD_GOAL),
                               "unit": "ratio"},
        "eval_scaling_2w": {"value": scaling, "goal": None, "ok": True, "unit": "ratio"},
    }  # fmt: skip
    raw = {**overhead, "episodes_per_s": {"1w": rate_1w, "2w": rate_2w}, "max_steps": MAX_STEPS}
    return metrics, raw
