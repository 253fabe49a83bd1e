"""`onevla view`: watch an episode in the browser through meshcat, live or as an offline HTML file.

Sources (exactly one):
- `--task ENV_ID` (an env id, the id without its namespace and version such as `Nav-R2R`, or a task name):
  build the env, reset it with `--seed`, roll out `--policy` (expert or random) for at most `--steps`
  control steps.
- `--dataset DIR --episode K`: episode K of a recorded dataset, from its stored simulator states (the
  episode's EP_SCENE rebuilds the env and its colours, as sim/recording/replay.py does).

Outputs:
- default: a live meshcat server. The URL is printed; the episode plays in real time at the env's rate
  (5 Hz for Bridge, 2 Hz for navigation); a Bridge instruction floats above the scene on a text billboard
  (meshcat 0.3's `_text` canvas texture; the page's window title stays meshcat's, which we do not
  control). Ctrl-C or the end of the episode stops the server. We never call `Visualizer.wait()`, which
  blocks until a browser connects.
- `--html OUT.html`: a self-contained page with the whole episode as a meshcat animation (no server, no
  network; the instruction as a caption). A missing parent folder of OUT is created.

Navigation episodes (the R2R and RxR suites) are drawn as sim/viewer/nav.py's module docstring says:
the house from above, the reference path and the path the base took drawn on the floor, and the
egocentric camera (`--ego-size` px) beside the scene in step with the animation. In a page it is a panel
right of the scene that shows the embedded frame of the animation's time; live (meshcat has no 2-D
overlay) it is a textured plane beside the house, with the instruction under the frame, re-sent each
frame, while the path taken grows. The page is written from the recorded physics states by
`sim/viewer/nav.export_episode`, the function the evaluator's media pages use too.
"""

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from onevla.errors import ConfigError


def _short_id(env_id: str) -> str:
    """'OneVLA/Nav-R2R-v0' -> 'Nav-R2R': the env id without its namespace and version."""
    return env_id.split("/")[-1].rsplit("-v", 1)[0]


def _resolve_env_id(task: str) -> str:
    """An env id from an env id, a short id (`_short_id`) or a task name of any suite; an unknown one lists
    the valid env ids."""
    from onevla.sim.registry import SUITES

    for suite in SUITES.values():
        for env_id in suite.env_ids:
            if task == _short_id(env_id):
                return env_id
        try:
            return suite.select((task,))[0]
        except ConfigError:
            continue
    valid = [e for suite in SUITES.values() for e in suite.env_ids]
    raise ConfigError(
        f"unknown task {task!r}; valid: {', '.join(valid)} (or without namespace and version, e.g. "
        f"Nav-R2R, or their task names)"
    )


def _is_navigation(env_id: str) -> bool:
    from onevla.sim import contracts as C
    from onevla.sim.registry import suite_of

    return suite_of(env_id).task_type == C.TASK_NAVI


def _cameras(navigation: bool) -> tuple[str, ...]:
    """The one camera the env renders while it is viewed (the policies read the state and privileged poses,
    not the pictures; the navigation env only has its egocentric camera)."""
    from onevla.sim import contracts as C

    return (C.CAM_EGO,) if navigation else (C.CAM_THIRD_PERSON,)


@dataclass(frozen=True)
class ViewConfig:
    """What to show and where; exactly one of `task` and `dataset`."""

    # env id (OneVLA/Nav-R2R-v0), the same without namespace and version (Nav-R2R) or a task name
    # (PutCarrotOnPlate)
    task: str | None = None
    dataset: str | None = None  # dataset root (holding meta/info.json), replayed from stored sim states
    episode: int = 0  # episode index in `dataset`
    seed: int = 0  # episode seed of the `task` rollout
    # env split of the `task` rollout: Bridge's train (drawn layouts) or benchmark; navigation's train,
    # val_seen or val_unseen
    split: str = "train"
    policy: Literal["expert", "random"] = "expert"  # who acts in the `task` rollout
    steps: int | None = None  # at most this many control steps (default: the env's max_steps / all frames)
    html: str | None = None  # write this self-contained .html page instead of serving live
    realtime: bool = True  # live: pace frames at the env's fps (False: as fast as possible, for tests)
    ego_size: int | None = None  # [px] navigation: egocentric frames' side (default sim/viewer/nav.py's 160)

    def __post_init__(self):
        if (self.task is None) == (self.dataset is None):
            raise ConfigError("give exactly one of --task ENV_ID and --dataset DIR")
        if self.task is not None:
            from onevla.sim.registry import suite_of

            suite_of(_resolve_env_id(self.task)).check_env_kwargs({"split": self.split})
        if self.dataset is not None and not (Path(self.dataset) / "meta" / "info.json").is_file():
            raise ConfigError(f"--dataset {self.dataset}: no meta/info.json there; give a dataset root")
        if self.episode < 0:
            raise ConfigError(f"episode must be >= 0; got {self.episode}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0; got {self.seed}")
        from onevla.eval.policies import POLICIES

        if self.policy not in POLICIES:
            raise ConfigError(f"unknown policy {self.policy!r}; valid policies: {', '.join(POLICIES)}")
        if self.steps is not None and self.steps <= 0:
            raise ConfigError(f"steps must be positive; got {self.steps}")
        if self.html is not None and Path(self.html).suffix.lower() not in (".html", ".htm"):
            raise ConfigError(f"--html must name an .html file; got {self.html!r}")
        if self.ego_size is not None and not 16 <= self.ego_size <= 640:
            raise ConfigError(
                f"ego_size must be in [16, 640] px (the house model's offscreen buffer); got {self.ego_size}"
            )


# --- episode sources: each yields (model, instruction, fps, frames) with frames iterated lazily ------------
@dataclass
class _Episode:
    env: object  # the gymnasium env (closed by the caller)
    instruction: str
    fps: float  # [Hz]
    frames: object  # iterator: advances env.unwrapped.data to the next frame, yields nothing useful


def _rollout(config: ViewConfig) -> _Episode:
    from onevla.eval.policies import make_policy
    from onevla.sim import contracts as C
    from onevla.sim.registry import make

    env_id = _resolve_env_id(config.task)
    # One small camera; the page's egocentric frames are rendered apart, at their own size.
    env = make(env_id, split=config.split, image_size=56, cameras=_cameras(_is_navigation(env_id)))
    base = env.unwrapped
    obs, _ = env.reset(seed=config.seed)
    policy = make_policy(config.policy)
    policy.reset(base, base.episode_seed)
    steps = config.steps if config.steps is not None else base.config.max_steps

    def frames():
        nonlocal obs
        yield  # the reset state
        for _ in range(steps):
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            yield
            if terminated or truncated:
                return

    return _Episode(env, obs[C.OBS_INSTRUCTION], float(base.metadata["render_fps"]), frames())


def _replay(config: ViewConfig) -> _Episode:
    from onevla.sim.data import schema as S
    from onevla.sim.data.reader import DatasetReader
    from onevla.sim.recording.replay import episode_env, set_frame

    reader = DatasetReader(config.dataset)
    if config.episode >= reader.num_episodes:
        raise ConfigError(f"episode {config.episode} out of range: the dataset has {reader.num_episodes}")
    env_id = reader.episodes[config.episode][S.EP_ENV_ID]
    env, states = episode_env(reader, config.episode, image_size=56, cameras=_cameras(_is_navigation(env_id)))
    if config.steps is not None:
        states = states[: config.steps + 1]

    def frames():
        for state in states:
            set_frame(env, state)
            yield

    return _Episode(env, env.unwrapped.layout.instruction, float(reader.fps), frames())


def _episode(config: ViewConfig) -> _Episode:
    return _rollout(config) if config.task is not None else _replay(config)


def _title(config: ViewConfig) -> str:
    if config.task is not None:
        return f"{_resolve_env_id(config.task)} seed {config.seed} ({config.policy})"
    return f"{config.dataset} episode {config.episode}"


def _ego_size(config: ViewConfig) -> int:
    from onevla.sim.viewer import nav as mn

    return mn.EGO_FRAME_SIZE if config.ego_size is None else config.ego_size


def view_main(config: ViewConfig) -> dict:
    """Show the episode live (until its end or Ctrl-C) or write it as HTML; returns what was done."""
    from onevla.sim.viewer import nav as mn

    episode = _episode(config)
    base = episode.env.unwrapped
    model, data = base.model, base.data
    try:
        if config.html is not None:
            states = np.stack([base.physics_state() for _ in episode.frames])  # (T, n) one per frame
            stats = mn.export_episode(
                episode.env, states, config.html, episode.fps, _title(config), episode.instruction,
                _ego_size(config),
            )  # fmt: skip
            print(
                f"wrote {stats.path} ({stats.frames} frames, {stats.size_bytes / 1e6:.2f} MB, "
                f"{stats.seconds:.2f} s)"
            )
            return {"html": str(stats.path), "frames": stats.frames, "size_bytes": stats.size_bytes}
        return _serve(config, episode, model, data)
    finally:
        episode.env.close()


def _serve(config: ViewConfig, episode: _Episode, model, data) -> dict:
    from onevla.sim.viewer import nav as mn
    from onevla.sim.viewer import scene as ms

    shown = 0
    navigation = mn.navigation_view(episode.env)  # None for a manipulation episode
    if navigation is None:
        scene = ms.LiveScene(model, episode.instruction)
    else:
        scene = mn.NavigationLiveScene(model, navigation, episode.instruction, _ego_size(config))
    with scene:
        print(f"meshcat: {scene.url}  ({episode.instruction!r}, Ctrl-C to stop)", flush=True)
        period = 1.0 / episode.fps  # [s]
        next_at = time.perf_counter()
        try:
            for _ in episode.frames:
                scene.update(data)
                shown += 1
                if config.realtime:
                    next_at += period
                    time.sleep(max(0.0, next_at - time.perf_counter()))
        except KeyboardInterrupt:
            print("stopped", flush=True)
        return {"url": scene.url, "frames": shown}
