"""Put the eggplant into the basket (SimplerEnv `widowx_put_eggplant_in_basket`); z tolerance 0.06 m."""

from onevla.sim.bridge.tasks.base import BridgeTask

TASK = BridgeTask(
    name="PutEggplantInBasket",
    source="eggplant",
    target="basket",
    instruction="put eggplant into yellow basket",
    paraphrases=(
        "put the eggplant in the basket",
        "place the eggplant into the yellow basket",
        "drop the eggplant into the basket",
    ),
    simpler_max_steps=120,  # SimplerEnv's PutEggplantInBasketScene-v0 (twice the other tasks')
    z_tolerance=0.06,
    place_clearance=0.06,
)
