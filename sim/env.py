"""The env protocol: what every OneVLA env offers beyond gymnasium's `reset`/`step`/`render`/`close`.

Data generation, replay, rollouts, the viewer and the bench call these on an env of any suite (registry.py),
so both worlds' envs (bridge/env.py, nav/env.py) subclass `SimEnv`, which declares them and holds the code
they share: the offscreen renderer (made on first use, one per env, shadows off), the observation dict of
`contracts.OBS_KEYS`, the full physics state a replay restores, and `render`/`close`.
"""

from typing import ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from onevla.sim import contracts as C
from onevla.sim.gl import shadowless_renderer

TASK_LETTERS = "".join(sorted(set("".join(C.TASK_TYPES))))  # the charset of the observation's `task`


class SimEnv(gym.Env):
    """A OneVLA env: the 11-dim unified action, the observation of `contracts.OBS_KEYS` (both spaces made
    here from the config).

    A subclass sets the class attributes, builds `config` (a frozen dataclass with at least `image_size`,
    `cameras` and `render_mode`), `model` and `data`, sets `layout` (with its `instruction`) and
    `episode_seed` in `reset`, and implements `state` and `layout_dict`."""

    task_type: ClassVar[str]  # contracts.TASK_MANI or TASK_NAVI: the observation's `task`
    view_camera: ClassVar[str]  # the camera `render()` draws
    scene_option: ClassVar[mujoco.MjvOption | None] = None  # what the cameras draw (None: MuJoCo's default)

    config: object  # the env's config dataclass (registry.env_config built it from the make keywords)
    model: mujoco.MjModel | None
    data: mujoco.MjData | None
    layout: object | None  # the episode's scene description, with its `instruction`; None before reset
    episode_seed: int | None  # the seed that determined the current episode

    def __init__(self):
        self.render_mode = self.config.render_mode
        self._renderer: mujoco.Renderer | None = None
        self.layout = None
        self.episode_seed = None
        size = self.config.image_size
        self.action_space = gym.spaces.Box(C.ACTION_LOW, C.ACTION_HIGH, dtype=np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                C.OBS_IMAGES: gym.spaces.Dict(
                    {cam: gym.spaces.Box(0, 255, (size, size, 3), np.uint8) for cam in self.config.cameras}
                ),
                C.OBS_INSTRUCTION: gym.spaces.Text(C.MAX_INSTRUCTION_LEN, charset=C.INSTRUCTION_CHARSET),
                C.OBS_STATE: gym.spaces.Box(-np.inf, np.inf, (C.STATE_DIM,), np.float32),
                C.OBS_TASK: gym.spaces.Text(4, min_length=4, charset=TASK_LETTERS),
            }
        )

    def state(self) -> np.ndarray:
        """The state vector laid out in `contracts` (float32, (STATE_DIM,), zeros where a task has none)."""
        raise NotImplementedError

    def layout_dict(self) -> dict:
        """The episode's scene description (JSON-able): enough, with the episode seed, to rebuild it."""
        raise NotImplementedError

    def render_camera(self, camera: str) -> np.ndarray:
        """Camera `camera` of the current state, (image_size, image_size, 3) uint8."""
        if self._renderer is None:
            self._renderer = shadowless_renderer(self.model, self.config.image_size)
        self._renderer.update_scene(self.data, camera=camera, scene_option=self.scene_option)
        return self._renderer.render()

    def observation(self) -> dict:
        """The observation of the current state: every configured camera, the instruction, state and task."""
        return {
            C.OBS_IMAGES: {cam: self.render_camera(cam) for cam in self.config.cameras},
            C.OBS_INSTRUCTION: self.layout.instruction,
            C.OBS_STATE: self.state(),
            C.OBS_TASK: self.task_type,
        }

    def physics_state(self) -> np.ndarray:
        """The full physics state (`mj_getState`, FULLPHYSICS): what a replay restores.  (n,) float64"""
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        out = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, out, spec)
        return out

    def render(self):
        if self.render_mode == "rgb_array":
            return self.render_camera(self.view_camera)
        return None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
