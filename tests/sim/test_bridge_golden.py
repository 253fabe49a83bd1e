"""Golden Bridge rollouts: the scripted expert on the first benchmark configuration of every task, on both
arms, must end where it always has (the step of its first success, the tool and the objects to the
millimetre, the IK's record), so that a change to the scene, an arm, the controller, the IK or the expert
shows up here, not first as a moved success rate.

To regenerate on purpose after such a change: `ONEVLA_REGEN_GOLDEN=1 .venv/bin/python -m pytest
tests/sim/test_bridge_golden.py`, then review the diff of tests/sim/golden/bridge_rollouts.json and commit it.
"""

import json
import os
from pathlib import Path

import numpy as np

from onevla.sim import contracts as C
from onevla.sim import registry

GOLDEN = Path(__file__).parent / "golden" / "bridge_rollouts.json"
SEED = 0  # the benchmark's configuration 0 of each task
MM = 3  # decimals of a position [m]: millimetres


ENV_IDS = (*registry.SUITES["bridge"].env_ids, *registry.SUITES["franka"].env_ids)  # each task on each arm


def _rollout(env_id: str) -> dict:
    suite = registry.suite_of(env_id)
    env = registry.make(env_id, image_size=56, cameras=(C.CAM_THIRD_PERSON,))
    try:
        obs, info = env.reset(seed=SEED)
        base = env.unwrapped
        expert = suite.make_expert(base, 0.0, 0.0)
        expert.reset(SEED)
        first_success, done = None, False
        while not done:
            obs, _, terminated, truncated, info = env.step(expert.act(obs).action)
            done = terminated or truncated
            if first_success is None and info[C.INFO_SUCCESS]:
                first_success = info[C.INFO_ELAPSED_STEPS]
        task = base.task
        return {
            "env_id": env_id,
            "instruction": obs[C.OBS_INSTRUCTION],
            "steps": info[C.INFO_ELAPSED_STEPS],
            "first_success_step": first_success,
            "success": bool(info[C.INFO_SUCCESS]),
            "grasped_ever": bool(info[C.INFO_GRASPED_EVER]),
            "ik_failures": int(info[C.INFO_IK_FAILURES]),
            "tcp": np.round(base.tcp_pos(), MM).tolist(),
            "source": np.round(base.object_pose(task.source)[0], MM).tolist(),
            "target": np.round(base.object_pose(task.target)[0], MM).tolist(),
        }
    finally:
        env.close()


def test_golden_bridge_rollouts_are_unchanged():
    got = [_rollout(env_id) for env_id in ENV_IDS]
    if os.environ.get("ONEVLA_REGEN_GOLDEN"):
        GOLDEN.write_text(json.dumps(got, indent=1) + "\n")
    assert all(r["success"] for r in got), "the expert must succeed on every task's first configuration"
    assert got == json.loads(GOLDEN.read_text())
