"""gymnasium registration of every OneVLA env under the `OneVLA` namespace.

Importing this module registers them (idempotently), so either `import onevla.sim.registration` before
`gymnasium.make("OneVLA/WidowX-PutCarrotOnPlate-v0")`, or let gymnasium import it:
`gymnasium.make("onevla.sim.registration:OneVLA/WidowX-PutCarrotOnPlate-v0")`.
Keywords of `gymnasium.make` are fields of the env's config dataclass (`env_config` checks them).
"""

import dataclasses
import difflib

from onevla.errors import ConfigError
from onevla.sim.bridge.tasks import TASKS

BRIDGE_ENTRY_POINT = "onevla.sim.bridge.env:BridgeEnv"
NAV_ENTRY_POINT = "onevla.sim.nav.env:NavEnv"
# Navigation: one env per instruction style; split and turn angle are keyword options.
NAV_ENV_IDS = {"OneVLA/Nav-R2R-v0": "r2r", "OneVLA/Nav-RxR-v0": "rxr"}  # env id -> style


def bridge_env_ids() -> dict[str, str]:
    """Env id -> task name for the WidowX Bridge suite."""
    return {task.env_id("WidowX"): name for name, task in TASKS.items()}


def env_config(config_cls: type, kwargs: dict):
    """`config_cls(**kwargs)`, the config of an env built with `gymnasium.make(env_id, **kwargs)`; a keyword
    that is not one of its fields is a ConfigError naming it and listing the valid fields (the dataclass
    itself would raise a bare TypeError)."""
    fields = [f.name for f in dataclasses.fields(config_cls)]
    unknown = [key for key in kwargs if key not in fields]
    if unknown:
        close = {key: difflib.get_close_matches(key, fields, n=1) for key in unknown}
        hints = "".join(f" ({key!r}: did you mean {match[0]!r}?)" for key, match in close.items() if match)
        raise ConfigError(
            f"unknown keyword{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} for "
            f"{config_cls.__name__}{hints}; valid fields: {', '.join(fields)}"
        )
    return config_cls(**kwargs)


def register_envs() -> None:
    import gymnasium as gym

    for env_id, task in bridge_env_ids().items():
        if env_id not in gym.registry:
            # The env truncates at its own max_steps (a field of its config), so no TimeLimit wrapper.
            gym.register(
                env_id,
                entry_point=BRIDGE_ENTRY_POINT,
                kwargs={"task": task},
                max_episode_steps=None,
                disable_env_checker=True,
            )
    for env_id, style in NAV_ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=NAV_ENTRY_POINT, kwargs={"style": style}, max_episode_steps=None,
                         disable_env_checker=True)  # fmt: skip


register_envs()
