"""Put the spoon on the towel (SimplerEnv `widowx_spoon_on_towel`)."""

from onevla.sim.bridge.tasks.base import BridgeTask

TASK = BridgeTask(
    name="PutSpoonOnTowel",
    source="spoon",
    target="towel",
    instruction="put the spoon on the towel",
    paraphrases=("place the spoon onto the towel", "move the spoon to the towel", "put spoon on towel"),
    simpler_max_steps=60,  # SimplerEnv's PutSpoonOnTableClothInScene-v0
)
