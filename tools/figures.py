"""The README's pictures of the four Bridge tasks on each arm, rendered from the envs (the expert acting):

    .venv/bin/python -m onevla.tools.figures docs/bridge_tasks.png
    .venv/bin/python -m onevla.tools.figures docs/franka_tasks.png franka

Rows: the four tasks on the training split at randomisation `full` (seed 4 of each: two distractors each);
columns: the third-person view at the start, when the fingers close, when the expert starts to lower the
object over its target, and the wrist camera at that moment. Tiles of 168 px, no labels (the README's
caption says what is where).
"""

import sys

import numpy as np

TILE = 168  # [px] a multiple of 28, as the envs' image sizes are
SEED = 4  # the first seed with distractors beside every task (two each)


def bridge_tasks_figure(robot: str = "widowx") -> np.ndarray:
    """The 4 x 4 grid of tiles on arm `robot`.  (4 * TILE, 4 * TILE, 3) uint8"""
    from onevla.sim import contracts as C
    from onevla.sim.bridge.expert import BridgeExpert
    from onevla.sim.bridge.tasks import TASKS
    from onevla.sim.registry import BRIDGE_ROBOTS, make

    rows = []
    for task in TASKS.values():
        env = make(task.env_id(BRIDGE_ROBOTS[robot][1]), split="train", randomization="full", image_size=TILE)
        base = env.unwrapped
        obs, _ = env.reset(seed=SEED)
        expert = BridgeExpert(base)
        expert.reset(base.episode_seed)
        tiles = {"start": obs[C.OBS_IMAGES][C.CAM_THIRD_PERSON]}
        for _ in range(base.config.max_steps):
            step = expert.act(obs)
            if step.phase == "grasp" and "grasp" not in tiles:
                tiles["grasp"] = obs[C.OBS_IMAGES][C.CAM_THIRD_PERSON]
            # (a carry that ends over the place point hands over to the release within its step)
            if step.phase in ("place", "release") and "place" not in tiles:
                tiles["place"] = obs[C.OBS_IMAGES][C.CAM_THIRD_PERSON]
                tiles["wrist"] = obs[C.OBS_IMAGES][C.CAM_WRIST]
                break
            obs, *_ = env.step(step.action)
        env.close()
        rows.append(np.concatenate([tiles[k] for k in ("start", "grasp", "place", "wrist")], axis=1))
    return np.concatenate(rows, axis=0)


def main(argv: list[str] | None = None) -> None:
    from PIL import Image

    args = sys.argv[1:] if argv is None else argv
    from onevla.sim.registry import BRIDGE_ROBOTS

    if len(args) not in (1, 2) or (len(args) == 2 and args[1] not in BRIDGE_ROBOTS):
        raise SystemExit(f"usage: python -m onevla.tools.figures OUT.png [{' | '.join(BRIDGE_ROBOTS)}]")
    Image.fromarray(bridge_tasks_figure(*args[1:])).save(args[0])
    print(f"wrote {args[0]}")


if __name__ == "__main__":
    main()
