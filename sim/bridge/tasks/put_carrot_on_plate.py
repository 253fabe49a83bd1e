"""Put the carrot on the plate (SimplerEnv `widowx_carrot_on_plate`); the carrot may touch only the plate."""

from onevla.sim.bridge.tasks.base import BridgeTask

TASK = BridgeTask(
    name="PutCarrotOnPlate",
    source="carrot",
    target="plate",
    instruction="put carrot on plate",
    paraphrases=(
        "put the carrot on the plate",
        "place the carrot onto the plate",
        "move the carrot to the plate",
    ),
    simpler_max_steps=60,  # SimplerEnv's PutCarrotOnPlateInScene-v0
    exclusive_contact=True,
)
