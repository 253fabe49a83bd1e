"""The manipulation tasks, one file each, registered in one explicit dict."""

from onevla.sim.bridge.tasks import (
    put_carrot_on_plate,
    put_eggplant_in_basket,
    put_spoon_on_towel,
    stack_green_on_yellow,
)
from onevla.sim.bridge.tasks.base import BridgeTask

TASKS: dict[str, BridgeTask] = {
    t.name: t
    for t in (
        put_spoon_on_towel.TASK,
        put_carrot_on_plate.TASK,
        stack_green_on_yellow.TASK,
        put_eggplant_in_basket.TASK,
    )
}


def get_task(name: str) -> BridgeTask:
    """The task called `name`; an unknown name is a clear error listing the valid ones."""
    from onevla.errors import ConfigError

    if name not in TASKS:
        raise ConfigError(f"unknown manipulation task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]
