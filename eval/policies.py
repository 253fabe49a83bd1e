"""Policies that `onevla eval` can roll out: `reset(env, seed)` then `act(obs) -> (11,) unified action`.

`expert` is the privileged scripted expert (the upper bound); `random` draws uniformly within the action
bounds (the floor). A checkpoint policy joins them when the model lands; it plugs into `make_policy`.
"""

from typing import Protocol

import numpy as np

from onevla.errors import ConfigError
from onevla.sim import contracts as C
from onevla.sim.bridge_expert import BridgeExpert, ExpertConfig
from onevla.sim.suites import SUITES, suite_of


class Policy(Protocol):
    name: str

    def reset(self, env, seed: int) -> None:
        """Start an episode on `env` (the unwrapped env); `seed` is the episode seed."""

    def act(self, obs: dict) -> np.ndarray:
        """The next unified action, shape (11,)."""


class ExpertPolicy:
    """The suite's privileged expert, unperturbed (Bridge's scripted expert, the navigation suites'
    shortest-path expert)."""

    name = "expert"

    def __init__(self):
        self._expert = None

    def reset(self, env, seed: int) -> None:
        if self._expert is None or self._expert.env is not env:
            spec = getattr(env, "spec", None)
            if spec is None or spec.id in SUITES["bridge"].env_ids:
                self._expert = BridgeExpert(env, ExpertConfig())
            else:
                self._expert = suite_of(spec.id).make_expert(env, 0.0, 0.0)
        self._expert.reset(seed)

    def act(self, obs: dict) -> np.ndarray:
        return self._expert.act(obs).action


class RandomPolicy:
    """Uniform random actions within the action bounds, seeded by the episode seed."""

    name = "random"

    def __init__(self):
        self._rng = np.random.default_rng(0)

    def reset(self, env, seed: int) -> None:
        self._rng = np.random.default_rng([seed, 104729])

    def act(self, obs: dict) -> np.ndarray:
        return self._rng.uniform(C.ACTION_LOW, C.ACTION_HIGH).astype(np.float32)


POLICIES = {"expert": ExpertPolicy, "random": RandomPolicy}


def make_policy(name: str) -> Policy:
    """The policy called `name`; an unknown name is a clear error listing the valid ones."""
    if name not in POLICIES:
        raise ConfigError(f"unknown policy {name!r}; valid policies: {', '.join(POLICIES)}")
    return POLICIES[name]()
