"""One closed-loop episode of a policy in an env, reduced to a JSON-able result."""

import numpy as np

from onevla.sim import contracts as C

# Final-step info keys copied into every episode result (SimplerEnv's metrics plus ours).
RESULT_METRICS = ("success", "released_success", "grasped_ever", "moved_correct_obj", "moved_wrong_obj")


def run_episode(env, policy, seed: int, options: dict | None = None) -> dict:
    """Roll `policy` out in `env` from `reset(seed=seed)` until termination or truncation.

    Success is judged at the last step (SimplerEnv's protocol). A policy action with NaN or Inf ends the
    episode as failed with reason "nan_action" without stepping the simulator.
    """
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(env.unwrapped, seed)
    steps, failure = 0, None
    terminated = truncated = False
    while not (terminated or truncated):
        action = np.asarray(policy.act(obs))
        if not np.all(np.isfinite(action)):
            failure = "nan_action"
            break
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
    failure = failure or info.get(C.INFO_FAILURE_REASON)
    result = {key: bool(info.get(key, False)) for key in RESULT_METRICS}
    if failure is not None:
        result["success"] = result["released_success"] = False
    return {
        "seed": int(seed),
        "config_index": info.get("config_index"),
        "instruction": info.get("instruction", ""),
        **result,
        "steps": steps,
        "ik_failures": int(info.get("ik_failures", 0)),
        "failure_reason": failure or (None if result["success"] else "not_on_target"),
    }
