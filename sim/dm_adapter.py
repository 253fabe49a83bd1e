"""Every OneVLA env as a `dm_env.Environment`, for agents written against dm-control's interface.

`make(env_id, seed=None, **env_kwargs)` builds the gymnasium env (the keywords are fields of its config, as
for `gymnasium.make`) and wraps it; `DmEnv(gym_env, seed)` wraps one that exists. What the adapter decides:

- Specs. `observation_spec()` mirrors the gym observation: a dict of `images` (a dict camera -> uint8
  Array (H, W, 3)), `state` (float32 Array (STATE_DIM,)), and `instruction` and `task` as
  `StringArray(shape=())`, whose values are 0-d numpy arrays of dtype object holding a `str` (the spec's
  own dtype, so that agents comparing dtypes accept them). Box bounds are not carried over: the images'
  [0, 255] is their dtype's range and the state is unbounded. `action_spec()` is the unified action:
  BoundedArray (ACTION_DIM,) float32 in [ACTION_LOW, ACTION_HIGH], named by its dims joined with tabs, as
  dm-control names an action spec by its actuators.
- Seeding. Reproducible episodes: episode i gets seed `seed + i`, counted over every reset, the automatic
  ones after a LAST step included. `reset(seed=s)` (an extra keyword; dm_env's reset takes none) plays
  episode s and restarts the count there: the episodes after it are s + 1, s + 2, ... With seed=None and no
  `reset(seed=...)`, episodes draw their seeds from gymnasium's unseeded generator, as `env.reset()` does.
- Steps. gym's terminated is `dm_env.termination` (discount 0), truncated is `dm_env.truncation` (discount
  1: the episode was cut, not ended, so a learner bootstraps), anything else `dm_env.transition`. A step on
  a fresh env or after a LAST step resets and returns FIRST, ignoring the action (dm_env's convention). The
  reward is the env's (1.0 at a step whose info reports success). The gym info dict of the last reset or
  step is `last_info`: read the success metrics there at a LAST step, before the next `step` resets.
- Errors. Actions go to the env as given: a wrong shape, a non-finite value or (navigation) dims 0-3 that
  select no command raise the env's ActionError; the adapter stays in its episode, so the next step
  continues it.
"""

import gymnasium as gym
import numpy as np
from dm_env import Environment, StepType, TimeStep, specs, termination, transition, truncation

from onevla.errors import ConfigError, OneVLAError
from onevla.sim import contracts as C
from onevla.sim import registry


def observation_spec_of(space: gym.Space, name: str = "") -> dict | specs.Array:
    """The dm_env spec of a gym observation space: Dict -> dict, Box -> Array of its shape and dtype, Text ->
    StringArray(shape=()); names are the paths of the keys (`images/wrist`)."""
    if isinstance(space, gym.spaces.Dict):
        return {key: observation_spec_of(sub, f"{name}/{key}" if name else key) for key, sub in space.items()}
    if isinstance(space, gym.spaces.Box):
        return specs.Array(space.shape, space.dtype, name=name)
    if isinstance(space, gym.spaces.Text):
        return specs.StringArray((), name=name)
    raise ConfigError(
        f"observation {name or '(root)'!r} is a {type(space).__name__} space, which has no dm_env spec here; "
        "supported: Dict, Box, Text"
    )


def _conform(value, spec, path: str):
    """`value` as `spec` describes it: strings as 0-d object arrays; anything that does not fit is an error
    naming the key (the env broke its own observation_space)."""
    if isinstance(spec, dict):
        if not isinstance(value, dict) or value.keys() != spec.keys():
            got = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise OneVLAError(
                f"observation {path or '(root)'!r} must have the keys {sorted(spec)}; got {got}"
            )
        return {key: _conform(value[key], sub, f"{path}/{key}" if path else key) for key, sub in spec.items()}
    if isinstance(spec, specs.StringArray):
        value = np.asarray(value, dtype=object)
    try:
        return spec.validate(value)
    except ValueError as exc:
        raise OneVLAError(f"observation {path!r} does not fit the env's observation_space: {exc}") from exc


def _checked_seed(seed, name: str) -> int | None:
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"{name} must be None or a non-negative integer; got {seed!r}")
    return int(seed)


class DmEnv(Environment):
    """One OneVLA gymnasium env behind dm_env's interface (the module docstring gives the rules)."""

    def __init__(self, gym_env: gym.Env, seed: int | None = None):
        """`gym_env`: a OneVLA env (`gymnasium.make(env_id, ...)`), closed by `close()`. `seed`: episode i
        gets seed + i; None leaves the seeds to gymnasium's unseeded generator."""
        if not isinstance(gym_env, gym.Env):
            hint = ""
            if isinstance(gym_env, str):
                hint = f"; for an env id use onevla.sim.dm_adapter.make({gym_env!r})"
            raise ConfigError(f"DmEnv wraps a gymnasium env; got {type(gym_env).__name__}{hint}")
        space = gym_env.action_space
        unified = gym.spaces.Box(C.ACTION_LOW, C.ACTION_HIGH, dtype=np.float32)
        if space != unified:
            raise ConfigError(
                f"DmEnv needs the unified action space {unified} ({', '.join(C.ACTION_NAMES)}); the env has "
                f"{space}"
            )
        self.gym_env = gym_env
        self.last_info: dict = {}  # the gym info of the last reset or step (success metrics at a LAST step)
        self._next_seed = _checked_seed(seed, "seed")
        self._needs_reset = True  # fresh, or the last step was LAST: the next step resets
        self._observation_spec = observation_spec_of(gym_env.observation_space)
        self._action_spec = specs.BoundedArray(
            (C.ACTION_DIM,), np.float32, C.ACTION_LOW, C.ACTION_HIGH, name="\t".join(C.ACTION_NAMES)
        )

    def reset(self, seed: int | None = None) -> TimeStep:
        """Start an episode with the next seed of the count, or with `seed` (the count restarts there)."""
        seed = _checked_seed(seed, "reset seed")
        if seed is not None:
            self._next_seed = seed
        episode_seed = self._next_seed
        if self._next_seed is not None:
            self._next_seed += 1
        observation, self.last_info = self.gym_env.reset(seed=episode_seed)
        self._needs_reset = False
        return TimeStep(StepType.FIRST, None, None, self._observation(observation))

    def step(self, action) -> TimeStep:
        """One env step with the unified action (ACTION_DIM,); on a fresh env or after a LAST step, a reset
        that ignores the action."""
        if self._needs_reset:
            return self.reset()
        observation, reward, terminated, truncated, self.last_info = self.gym_env.step(action)
        observation, reward = self._observation(observation), float(reward)
        if terminated:
            self._needs_reset = True
            return termination(reward, observation)
        if truncated:
            self._needs_reset = True
            return truncation(reward, observation)
        return transition(reward, observation)

    def observation_spec(self) -> dict:
        return self._observation_spec

    def action_spec(self) -> specs.BoundedArray:
        """The unified action. For navigation, dims 0-3 must also have one strictly largest value (a
        one-hot command; `contracts.nav_command`), which a spec cannot say; a uniform sample within the
        bounds meets it with probability one, the spec's minimum (all zeros) does not."""
        return self._action_spec

    def reward_spec(self) -> specs.Array:
        return specs.Array((), np.float64, name="reward")

    def discount_spec(self) -> specs.BoundedArray:
        return specs.BoundedArray((), np.float64, 0.0, 1.0, name="discount")

    def close(self) -> None:
        self.gym_env.close()

    def _observation(self, observation: dict) -> dict:
        return _conform(observation, self._observation_spec, "")


def make(env_id: str, seed: int | None = None, **env_kwargs) -> DmEnv:
    """The OneVLA env `env_id` (one of `registry.env_ids()`) as a dm_env.Environment; `env_kwargs`
    are fields of its config (e.g. image_size, cameras, max_steps), `seed` as in DmEnv."""
    registry.check_env_id(env_id)
    _checked_seed(seed, "seed")  # before the env is built, so that a bad seed leaves nothing open
    return DmEnv(registry.make(env_id, **env_kwargs), seed=seed)
