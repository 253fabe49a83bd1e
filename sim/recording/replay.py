"""Re-render a recorded episode from its stored simulator states, at any resolution.

The episode's EP_SCENE holds `env.layout_dict()`: the env config, the layout and the episode seed. We
build the env with that config (image size and cameras overridden), `reset(seed=episode_seed)` rebuilds
what the state vector does not hold (colours, lights, camera pose of that episode), then for each frame
`mj_setState(FULLPHYSICS)` and render every camera with the env's own `render_camera`.

The env runs `mj_forward` after its last physics substep, so what it rendered (and measured) is exactly
the kinematics of the stored state, and the replay at the recorded resolution reproduces the stored images.
"""

import numpy as np

from onevla.errors import DataError
from onevla.sim.data import schema as S
from onevla.sim.data.reader import DatasetReader, geometry_mismatch


def episode_env(
    reader: DatasetReader,
    episode_index: int,
    image_size: int | None = None,
    cameras: tuple[str, ...] | list[str] | None = None,
):
    """The env of a recorded episode, reset to its scene (colours, lights, camera of that episode), and the
    episode's stored states.  -> (env, states (T, n) float64). The caller closes the env.

    Restore frame t with `set_frame(env, states[t])`."""
    import mujoco

    from onevla.sim.registry import make

    if not 0 <= episode_index < reader.num_episodes:
        raise IndexError(f"episode {episode_index} out of range [0, {reader.num_episodes})")
    ep = reader.episodes[episode_index]
    scene = ep.get(S.EP_SCENE)
    if not isinstance(scene, dict) or not {"config", "episode_seed"} <= set(scene):
        raise DataError(
            f"episode {episode_index}: {S.EP_SCENE} holds no env config and episode seed; cannot replay"
        )
    mismatch = geometry_mismatch([ep])
    if mismatch:
        raise DataError(f"{reader.root}: episode {episode_index}: cannot replay: {mismatch}")
    config = dict(scene["config"])
    config["cameras"] = tuple(cameras if cameras is not None else config["cameras"])
    if image_size is not None:
        config["image_size"] = image_size
    config["render_mode"] = None
    options = {}
    layout = scene.get("layout") or {}
    if config.get("split") == "benchmark" and layout.get("config_index") is not None:
        options["config_index"] = layout["config_index"]

    states = reader.episode(episode_index, decode_images=False)[S.SIM_STATE]  # (T, n) float64
    env = make(ep[S.EP_ENV_ID], **config)
    base = env.unwrapped
    env.reset(seed=int(scene["episode_seed"]), options=options)
    needed = mujoco.mj_stateSize(base.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    if states.shape[1] != needed:
        env.close()
        raise DataError(
            f"episode {episode_index}: sim_state has {states.shape[1]} values, the env's model "
            f"needs {needed}; the env changed since recording"
        )
    return env, states


def set_frame(env, state: np.ndarray) -> None:
    """Restore one stored full-physics state into the (unwrapped) env's data and recompute its kinematics."""
    import mujoco

    base = env.unwrapped
    mujoco.mj_setState(base.model, base.data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(base.model, base.data)


def replay_episode(
    reader: DatasetReader,
    episode_index: int,
    image_size: int | None = None,
    cameras: tuple[str, ...] | list[str] | None = None,
) -> dict[str, np.ndarray]:
    """Re-render every frame of an episode.  -> camera -> (T, H, W, 3) uint8 (H = W = image_size, default
    the recorded size); `cameras` default: the episode's cameras."""
    env, states = episode_env(reader, episode_index, image_size, cameras)
    try:
        base = env.unwrapped
        size = base.config.image_size
        out = {cam: np.empty((len(states), size, size, 3), dtype=np.uint8) for cam in base.config.cameras}
        for t, state in enumerate(states):
            set_frame(env, state)
            for cam in out:
                out[cam][t] = base.render_camera(cam)
        return out
    finally:
        env.close()
