"""The evaluation part of `onevla bench`: what closed-loop rollouts of a checkpoint cost beyond their parts.

A tiny OneVLA with random weights is saved as a checkpoint (its speed does not depend on the values), and
the checkpoint policy (execute 2 of 5) drives the carrot env at 112 px:
- `eval_step_overhead`: the rollout loop's time per step (`eval.rollout.run_episode`) over the sum of its
  two parts, `env.step` and the policy's `act` (which holds the model call every second step), timed
  inside the same episodes: what the loop itself adds (goal <= 1.1).
- `eval_scaling_2w`: episodes per second with 2 spawned workers over 1 (one torch thread each), steady
  rates from the first finished episode to the last, so worker start-up (imports, model load) is not
  counted.
- `serve_overhead`: the time of `act` through `onevla serve`'s server on loopback (`remote:`: encode,
  send, decode, the policy's act on the server's model thread, reply) over the same `CheckpointPolicy.act`
  in process, on the same recorded observations and seeds, blocks alternating which goes first (goal
  <= 1.2). The server runs on a thread of this process, so the client and server share its interpreter.
  Recorded beside it: payload bytes per call as sent (the model's cameras at its image size) and without
  the client's selection and resizing, for the env at the model's 112 px and at 224 px.
"""

import tempfile
import time
from pathlib import Path

from onevla.sim import contracts as C

OVERHEAD_GOAL = 1.1
SERVE_GOAL = 1.2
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
    import torch

    from onevla.eval.checkpoint_policy import CheckpointPolicy
    from onevla.eval.policy_config import PolicyConfig
    from onevla.eval.rollout import run_episode
    from onevla.sim.registry import make

    threads = torch.get_num_threads()
    policy = CheckpointPolicy(str(model_dir), PolicyConfig(execute=2, weights="raw", threads=1))
    env = make(TASK, max_steps=MAX_STEPS)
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
    from onevla.eval.parallel import Item, Setup, run_items
    from onevla.eval.policy_config import PolicyConfig

    items = [Item(f"checkpoint:{model_dir}", TASK, seed, False) for seed in range(episodes)]
    setup = Setup("bridge", {"max_steps": MAX_STEPS}, PolicyConfig(weights="raw"), str(model_dir))
    finished: list[float] = []
    run_items(items, workers, setup, lambda item, result: finished.append(time.perf_counter()))
    return (len(finished) - 1) / (finished[-1] - finished[0])


def _observations(image_size: int, seed: int = 0) -> list[dict]:
    """The carrot env's observations over an episode of random actions (both cameras)."""
    from onevla.eval.policies import RandomPolicy
    from onevla.sim.registry import make

    env, policy = make(TASK, max_steps=MAX_STEPS, image_size=image_size), RandomPolicy()
    try:
        obs, _ = env.reset(seed=seed)
        policy.reset(env, seed)
        observations, done = [obs], False
        while not done:
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            observations.append(obs)
            done = terminated or truncated
    finally:
        env.close()
    return observations


def _serve_overhead(model_dir: Path, blocks: int) -> dict:
    import torch

    from onevla.eval import wire
    from onevla.eval.checkpoint_policy import CheckpointPolicy
    from onevla.eval.policy_config import PolicyConfig
    from onevla.eval.remote import RemotePolicy
    from onevla.eval.server import PolicyServer, ServerThread

    threads = torch.get_num_threads()
    config = PolicyConfig(execute=2, weights="raw", threads=1)
    observations = _observations(112)
    local = CheckpointPolicy(str(model_dir), config)
    served = PolicyServer("checkpoint", CheckpointPolicy(str(model_dir), config), port=0)
    times: dict[str, list[float]] = {"in_process": [], "served": []}
    try:
        with ServerThread(served) as server:
            remote = RemotePolicy(server.url)
            for block in range(blocks + 1):  # block 0 warms both up, untimed
                order = [("in_process", local), ("served", remote)]
                for name, policy in order if block % 2 else order[::-1]:
                    policy.reset(None, block)
                    t0 = time.perf_counter()
                    for obs in observations:
                        policy.act(obs)
                    if block:
                        times[name].append(time.perf_counter() - t0)
            sent = remote.bytes_sent / remote.calls
            remote.close()
    finally:
        torch.set_num_threads(threads)
    large = _observations(224)[0]
    size, cameras = local.model.config.vision.image_size, local.model.config.cameras(C.TASK_MANI)
    payload = {
        "sent_112": sent,
        "all_cameras_112": len(wire.packb(wire.observation_message(observations[0]))),
        "sent_224": len(wire.packb(wire.observation_message(large, cameras, size))),
        "all_cameras_224": len(wire.packb(wire.observation_message(large))),
    }
    ratios = [s / p for s, p in zip(times["served"], times["in_process"], strict=True)]
    calls = len(observations)
    return {"ratios": ratios, "ms_per_call": {k: [1e3 * t / calls for t in v] for k, v in times.items()},
            "bytes_per_call": payload}  # fmt: skip


def eval_metrics(episodes: int) -> tuple[dict, dict]:
    """(metrics, raw) of the two eval metrics, `episodes` episodes per measurement."""
    import statistics

    with tempfile.TemporaryDirectory() as tmp:
        model_dir = _tiny_checkpoint(Path(tmp) / "tiny")
        overhead = _step_overhead(model_dir, episodes)
        rate_1w = _rate(model_dir, 1, 2 * episodes)
        rate_2w = _rate(model_dir, 2, 2 * episodes)
        serve = _serve_overhead(model_dir, 2 * episodes)
    value = float(statistics.median(overhead["ratios"]))
    served = float(statistics.median(serve["ratios"]))
    scaling = rate_2w / rate_1w
    metrics = {
        "eval_step_overhead": {"value": value, "goal": OVERHEAD_GOAL, "ok": bool(value <= OVERHEAD_GOAL),
                               "unit": "ratio"},
        "eval_scaling_2w": {"value": scaling, "goal": None, "ok": True, "unit": "ratio"},
        "serve_overhead": {"value": served, "goal": SERVE_GOAL, "ok": bool(served <= SERVE_GOAL),
                           "unit": "ratio"},
    }  # fmt: skip
    raw = {**overhead, "episodes_per_s": {"1w": rate_1w, "2w": rate_2w}, "max_steps": MAX_STEPS,
           "serve": serve}  # fmt: skip
    return metrics, raw
