"""gymnasium registration of every OneVLA env under the `OneVLA` namespace (DESIGN.md 3.2).

Importing this module registers them (idempotently), so either `import onevla.sim.registration` before
`gymnasium.make("OneVLA/WidowX-PutCarrotOnPlate-v0")`, or let gymnasium import it:
`gymnasium.make("onevla.sim.registration:OneVLA/WidowX-PutCarrotOnPlate-v0")`.
"""

from onevla.sim.tasks import TASKS

BRIDGE_ENTRY_POINT = "onevla.sim.bridge_env:BridgeEnv"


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


register_envs()
