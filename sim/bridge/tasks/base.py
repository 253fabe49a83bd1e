"""What defines one Bridge-style pick-and-place task; each task file holds one `BridgeTask`."""

from dataclasses import dataclass

from onevla.sim import contracts as C


@dataclass(frozen=True)
class BridgeTask:
    """One SimplerEnv-Bridge task: move `source` onto (or into) `target`."""

    name: str  # e.g. "PutCarrotOnPlate"; the env id is f"OneVLA/{robot}-{name}-v0"
    source: str  # object type in sim/bridge/objects.py
    target: str
    instruction: str  # SimplerEnv's wording, used on the benchmark split
    paraphrases: tuple[str, ...]  # further wordings drawn on the training split
    # [control steps] SimplerEnv's episode cap for this task (the `max_episode_steps` its env is registered
    # with), the cap of the "simpler" protocol; the "onevla" protocol caps every task at C.MANI_MAX_STEPS.
    simpler_max_steps: int
    z_tolerance: float = 0.02  # [m] SimplerEnv's bound on the vertical gap (0.06 for the basket)
    exclusive_contact: bool = False  # the source may touch only the target and the robot to succeed
    # The benchmark's 24 configurations, as SimplerEnv's `xy_configs` x `quat_configs`: every ordered pair of
    # distinct corners of a square of half edge h around the workspace centre, for each h in
    # `benchmark_grid_halves`  [m], times each of `source_yaws`  [rad] (the target's yaw is 0), so
    # len(benchmark_grid_halves) * 12 * len(source_yaws) == 24.
    benchmark_grid_halves: tuple[float, ...] = (0.075,)
    source_yaws: tuple[float, ...] = (0.0, 1.5707963)
    place_clearance: float = 0.02  # [m] the expert releases this far above the target's top

    def max_steps(self, protocol: str) -> int:
        """The episode cap  [control steps] under evaluation `protocol` (C.MANI_PROTOCOLS)."""
        return self.simpler_max_steps if protocol == C.PROTOCOL_SIMPLER else C.MANI_MAX_STEPS

    def env_id(self, robot: str = "WidowX") -> str:
        return f"OneVLA/{robot}-{self.name}-v0"
