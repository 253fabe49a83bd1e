"""Suites: named groups of envs with what it takes to evaluate them and to record demonstrations of them.

One registry for eval (`onevla eval --suite`) and data generation (`onevla generate --suite`); one dataset
per suite and robot. The navigation issue adds its suites here.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onevla.sim import contracts as C
from onevla.sim.registration import bridge_env_ids


@dataclass(frozen=True)
class Suite:
    name: str
    robot: str  # the dataset's robot_type
    task_type: str  # contracts.TASK_MANI or TASK_NAVI
    env_ids: tuple[str, ...]
    fps: int  # [Hz] control rate: the dataset's fps
    native_action_dim: int  # size of the expert's action in its own space
    make_expert: Callable  # (unwrapped env, noise_pos [m], noise_rot [rad]) -> expert: reset(seed), act(obs)
    native_action: Callable  # expert step -> (native_action_dim,) float32

    def select(self, tasks: tuple[str, ...] = ()) -> tuple[str, ...]:
        """The env ids named by `tasks` (env ids or task names), in the order given; all of them if empty."""
        from onevla.errors import ConfigError

        chosen = []
        for t in tasks:
            match = [e for e in self.env_ids if t in (e, task_name(e))]
            if not match:
                raise ConfigError(
                    f"task {t!r} is not in suite {self.name!r}; valid: {', '.join(self.env_ids)}"
                )
            chosen += match
        return tuple(chosen) or self.env_ids


def task_name(env_id: str) -> str:
    """'OneVLA/WidowX-PutCarrotOnPlate-v0' -> 'PutCarrotOnPlate'."""
    return env_id.split("/")[-1].split("-", 1)[-1].rsplit("-v", 1)[0]


def _bridge_expert(env, noise_pos: float, noise_rot: float):
    from onevla.sim.bridge_expert import BridgeExpert, ExpertConfig

    return BridgeExpert(env, ExpertConfig(noise_pos=noise_pos, noise_rot=noise_rot))


def _bridge_native(step) -> np.ndarray:
    """The expert's own action: the 7-dim end-effector delta and gripper command (the clean label)."""
    return np.asarray(step.label[C.MANI_SLICE], dtype=np.float32)


SUITES: dict[str, Suite] = {
    "bridge": Suite(
        name="bridge",
        robot="widowx",
        task_type=C.TASK_MANI,
        env_ids=tuple(bridge_env_ids()),
        fps=5,
        native_action_dim=C.MANI_SLICE.stop - C.MANI_SLICE.start,
        make_expert=_bridge_expert,
        native_action=_bridge_native,
    ),
}


def get_suite(name: str) -> Suite:
    """The suite called `name`; an unknown name is a clear error listing the valid ones."""
    from onevla.errors import ConfigError

    if name not in SUITES:
        raise ConfigError(f"unknown suite {name!r}; valid suites: {', '.join(SUITES)}")
    return SUITES[name]
