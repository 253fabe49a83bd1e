"""Stack the green block on the yellow block (SimplerEnv `widowx_stack_cube`); only the yellow one may be
touched by the green block at the end."""

from onevla.sim.bridge.tasks.base import BridgeTask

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
    benchmark_grid_halves=(0.05, 0.1),  # SimplerEnv's two squares for this task, one yaw
    source_yaws=(0.0,),
    place_clearance=0.012,
)
