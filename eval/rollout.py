"""One closed-loop episode of a policy in an env, reduced to a JSON-able result."""

import numpy as np

from onevla.sim import contracts as C
from onevla.sim.registry import get_suite


def run_episode(env, policy, seed: int, options: dict | None = None, states: list | None = None,
                suite=None) -> dict:  # fmt: skip
    """Roll `policy` out in `env` from `reset(seed=seed)` until termination or truncation.

    Success is judged at the last step (SimplerEnv's protocol). A policy action with NaN or Inf ends the
    episode as failed with reason "nan_action" without stepping the simulator. When `states` is a list, the
    full physics state (`mj_getState`) of every frame, the first included, is appended to it (for media).
    `suite` (a registry.Suite, default Bridge) names the final-step info keys copied into the result: its
    flags as booleans, its values (navigation metrics, the closest approach) as numbers.
    """
    suite = suite if suite is not None else get_suite("bridge")
    flags, values = suite.result_flags, suite.result_values
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(env.unwrapped, seed)
    record = (lambda: states.append(env.unwrapped.physics_state())) if states is not None else (lambda: None)
    record()
    steps, failure = 0, None
    terminated = truncated = False
    while not (terminated or truncated):
        action = np.asarray(policy.act(obs))
        if not np.all(np.isfinite(action)):
            failure = C.FAIL_NAN_ACTION
            break
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        record()
    failure = failure or info[C.INFO_FAILURE_REASON]
    result = {key: bool(info[key]) for key in flags}
    result.update({key: float(info[key]) for key in values})
    if failure is not None:
        for key in (C.INFO_SUCCESS, C.INFO_RELEASED_SUCCESS, *C.SUCCESS_WEIGHTED_KEYS):
            if key in result:
                result[key] = False if key in flags else 0.0
    out = {
        "seed": int(seed),
        C.INFO_CONFIG_INDEX: info[C.INFO_CONFIG_INDEX],
        C.INFO_INSTRUCTION: info[C.INFO_INSTRUCTION],
        **result,
        "steps": steps,
        C.INFO_FAILURE_REASON: failure or (None if result[C.INFO_SUCCESS] else C.FAIL_NOT_ON_TARGET),
    }
    if C.INFO_IK_FAILURES in info:
        out[C.INFO_IK_FAILURES] = int(info[C.INFO_IK_FAILURES])
    return out
