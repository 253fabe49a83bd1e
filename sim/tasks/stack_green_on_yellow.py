"""Stack the green block on the yellow block (SimplerEnv `widowx_stack_cube`); only the yellow one may be
touched by the green block at the end."""

from onevla.sim.tasks.base import BridgeTask

TASK = BridgeTask(
    name="StackGreenOnYellow",
    source="green_cube",
    target="yellow_cube",
    instruction="stack the green block on the yellow block",
    paraphrases=(
        "put the green block on top of the yellow block",
        "place the green cube on the yellow cube",
        "stack the green cube on the yellow cube",
    ),
    simpler_max_steps=60,  # SimplerEnv's StackGreenCubeOnYellowCubeInScene-v0
    exclusive_contact=True,
    source_yaws=(0.0, 0.7853982),  # a cube is symmetric under a quarter turn: the second yaw is 45 degrees
    place_clearance=0.012,
)
