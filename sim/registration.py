"""gymnasium registration of every OneVLA env under the `OneVLA` namespace (DESIGN.md 3.2).

Importing this module registers them (idempotently), so either `import onevla.sim.registration` before
`gymnasium.make("OneVLA/WidowX-PutCarrotOnPlate-v0")`, or let gymnasium import it:
`gymnasium.make("onevla.sim.registration:OneVLA/WidowX-PutCarrotOnPlate-v0")`.
"""

from onevla.sim.tasks import TASKS

BRIDGE_ENTRY_POINT = "onevla.sim.bridge_env:BridgeEnv"
NAV_ENTRY_POINT = "onevla.sim.nav.nav_env:NavEnv"
# Navigation: one env per instruction style (DESIGN.md 3.4); split and turn angle are keyword options.
NAV_ENV_IDS = {"OneVLA/Nav-R2R-v0": "r2r", "OneVLA/Nav-RxR-v0": "rxr"}  # env id -> style


def bridge_env_ids() -> dict[str, str]:
    """Env id -> task name for the WidowX Bridge suite."""
    return {task.env_id("WidowX"): name for name, task in TASKS.items()}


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
