"""What defines one Bridge-style pick-and-place task; each task file holds one `BridgeTask`."""

from dataclasses import dataclass


@dataclass(frozen=True)
class BridgeTask:
    """One SimplerEnv-Bridge task: move `source` onto (or into) `target`."""

    name: str  # e.g. "PutCarrotOnPlate"; the env id is f"OneVLA/{robot}-{name}-v0"
    source: str  # object type in sim/objects.py
    target: str
    instruction: str  # SimplerEnv's wording, used on the benchmark split
    paraphrases: tuple[str, ...]  # further wordings drawn on the training split
    z_tolerance: float = 0.02  # [m] SimplerEnv's bound on the vertical gap (0.06 for the basket)
    exclusive_contact: bool = False  # the source may touch only the target and the robot to succeed
    source_yaws: tuple[float, float] = (0.0, 1.5707963)  # [rad] the two benchmark yaws of the source
    place_clearance: float = 0.02  # [m] the expert releases this far above the target's top

    def env_id(self, robot: str = "WidowX") -> str:
        return f"OneVLA/{robot}-{self.name}-v0"
