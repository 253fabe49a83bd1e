"""The navigation environment: the differential-drive base in a generated house, VLN-CE's discrete commands
on the real dynamics, R2R- or RxR-style instructions, VLN-CE's metrics.

Each `step` takes the 11-dim unified action and executes the command of its largest value among dims 0-3
(FORWARD 0.25 m, TURN_LEFT, TURN_RIGHT by `turn_deg`, STOP; the manipulation dims are ignored) with the
wheel-level controller of sim/robots/diffdrive.py at 25 Hz on 200 Hz physics until the command is reached or
stalls, lets the base come to rest, and renders the egocentric camera. STOP ends the episode (terminated). The
episode is truncated at `max_steps` (VLN-CE's 500), or earlier under the options: the OneVLA release's
early stop (STOP forced after `force_stop_after` steps, or after `stop_after_no_progress` steps without
getting closer to the goal) and a cap relative to the reference path (`relative_cap`). Success and SPL are
judged when the episode ends.

What a navigation action must be (`contracts.nav_command`, checked before anything moves): finite, and dims
0-3 non-negative scores or probabilities with one strictly largest value. All zeros (the manipulation
no-op), a tie for the largest or a negative value is an ActionError naming the dims and their values, not a
guessed command. The action space is the unified Box, so it also holds such actions; a sample from it ties
with probability zero. Once a step has returned terminated or truncated, `step` raises EpisodeEndedError
until `reset` (or `start_episode`): nothing moves and no metric changes after the end.
"""

import math
from dataclasses import asdict, dataclass, field
from typing import ClassVar

import mujoco
import numpy as np

from onevla.errors import ConfigError, SceneError
from onevla.sim import contracts as C
from onevla.sim.divergence import diverged, warning_counts
from onevla.sim.env import SimEnv
from onevla.sim.nav import metrics as M
from onevla.sim.nav.episodes import NavEpisode, sample_episode
from onevla.sim.nav.instructions import STYLES, Instruction, write_instruction
from onevla.sim.nav.scene import CEILING_GROUP, PHYSICS_DT
from onevla.sim.nav.world import World, check_split, load_world
from onevla.sim.registry import env_config
from onevla.sim.robots.diffdrive import (
    BASE_BODY,
    WHEELS,
    CommandConfig,
    CommandController,
    yaw_of,
)

CONTROL_DECIMATION = 8  # physics steps per wheel-controller update (25 Hz control on 200 Hz physics)
SETTLE_MAX_STEPS = 40  # physics steps (0.2 s) at most for the base to come to rest after a command
REST_SPEED = 0.01  # [m/s] (and rad/s / 2) at rest
PROGRESS_EPS = 0.1  # [m] a step makes progress if it beats the best distance to the goal by this much
EGO_SCENE_OPTION = mujoco.MjvOption()  # MuJoCo's default groups 0-2, plus the ceilings
EGO_SCENE_OPTION.geomgroup[CEILING_GROUP] = 1


@dataclass(frozen=True)
class NavEnvConfig:
    """How one navigation env is built; every field can be passed to `gymnasium.make` as a keyword."""

    style: str = "r2r"  # instruction style: r2r (short, landmarks and turns) or rxr (long, dense, egocentric)
    split: str = "train"  # train | val_seen (new episodes in training houses) | val_unseen (unseen houses)
    turn_deg: float = 15.0  # [deg] TURN angle: 15 (VLN-CE) or 30 (the OneVLA release's option)
    image_size: int = 112  # [px] square images; a multiple of 28 (Qwen2.5-VL merges 14 px patches 2x2)
    cameras: tuple[str, ...] = C.NAV_CAMERAS  # observed cameras (the egocentric one)
    max_steps: int = C.NAV_MAX_STEPS  # episode cap in commands (VLN-CE's 500)
    force_stop_after: int | None = None  # STOP forced after this many steps (the OneVLA release: 200)
    stop_after_no_progress: int | None = None  # STOP forced after this many steps without progress (25)
    relative_cap: float | None = None  # cap at this multiple of the reference length in FORWARD steps
    success_radius: float = M.SUCCESS_RADIUS  # [m] SR, OSR, SPL and nDTW's threshold (see metrics.py)
    render_mode: str | None = None  # None or "rgb_array" (the egocentric view)

    def __post_init__(self):
        if self.style not in STYLES:
            raise ConfigError(f"style must be one of {', '.join(STYLES)}; got {self.style!r}")
        check_split(self.split)
        CommandConfig(turn_deg=float(self.turn_deg))
        if self.image_size <= 0 or self.image_size % 28:
            raise ConfigError(
                "image_size must be a positive multiple of 28 (Qwen2.5-VL's merged patch); "
                f"got {self.image_size}"
            )
        if not self.cameras or any(c not in C.NAV_CAMERAS for c in self.cameras):
            raise ConfigError(f"cameras must be a non-empty subset of {C.NAV_CAMERAS}; got {self.cameras}")
        if self.max_steps <= 0:
            raise ConfigError(f"max_steps must be positive; got {self.max_steps}")
        for name in ("force_stop_after", "stop_after_no_progress"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ConfigError(f"{name} must be None or positive; got {value}")
        if self.relative_cap is not None and not self.relative_cap >= 1:
            raise ConfigError(
                f"relative_cap must be None or >= 1 (a multiple of the reference); got {self.relative_cap}"
            )
        if not self.success_radius > 0:
            raise ConfigError(f"success_radius must be positive [m]; got {self.success_radius}")
        if self.render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode must be None or 'rgb_array'; got {self.render_mode!r}")

    def rules(self) -> dict:
        """The evaluation protocol these settings make, JSON-able (printed beside every navigation table):
        the commands' step sizes, the success radius, the cap and the early-stop rules."""
        return {
            "turn_deg": float(self.turn_deg),
            "forward_m": CommandConfig(turn_deg=float(self.turn_deg)).forward,
            "success_radius_m": self.success_radius,
            "max_steps": self.max_steps,
            "force_stop_after": self.force_stop_after,
            "stop_after_no_progress": self.stop_after_no_progress,
            "relative_cap": self.relative_cap,
        }


@dataclass
class NavTask:
    """The current episode: its sampled episode and its instruction (`layout` of the env, as Bridge's)."""

    episode: NavEpisode
    language: Instruction

    @property
    def instruction(self) -> str:
        return self.language.text


@dataclass
class _Track:
    """Per-episode quantities the metrics need."""

    steps: int = 0
    cap: int = 0
    path_length: float = 0.0
    last_xy: tuple[float, float] = (0.0, 0.0)
    distance: float = math.inf
    best_distance: float = math.inf
    last_progress_step: int = 0
    oracle: bool = False
    stopped: bool = False
    forced_stop: bool = False
    collisions: int = 0
    diverged: bool = False
    ended: str | None = None  # "terminated" or "truncated" once a step returned it: step refuses until reset
    command: str | None = None
    dtw: M.DTWAccumulator | None = None
    reference: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))


class NavEnv(SimEnv):
    """Instruction-following navigation with the 11-dim unified action; manipulation dims are ignored.
    Dims 0-3 must be non-negative with one strictly largest value, whose command runs (see the module
    docstring and `contracts.nav_command`)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 2}
    task_type = C.TASK_NAVI
    view_camera = C.CAM_EGO
    scene_option = EGO_SCENE_OPTION

    def __init__(self, **kwargs):
        self.config = env_config(NavEnvConfig, kwargs)
        super().__init__()
        self.commands = CommandConfig(turn_deg=float(self.config.turn_deg))
        self.controller = CommandController(self.commands)
        self.world: World | None = None
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._field: np.ndarray | None = None
        self._free_field: np.ndarray | None = None  # the goal's field over all free cells, when first needed
        self._track = _Track(ended=C.EPISODE_NOT_STARTED)
        self.ctrl_log: list | None = (
            None  # when a list, each control update's wheel speeds are appended (bench)
        )
        # A model from the start (house 0 of the split), so that the state size and the cameras are known
        # before the first reset; every house's model has the same state layout (the base is the only body
        # that moves).
        self._set_world(load_world(self.config.split, 0))

    # --- gymnasium API ----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        world, episode = sample_episode(self.config.split, self.episode_seed)
        return self.start_episode(world, episode)

    def start_episode(self, world: World, episode: NavEpisode):
        """Start `episode` in `world` (what `reset` does with the sampled ones; tests and tools pass their
        own, e.g. a hand-built house). -> (observation, info)"""
        if self.episode_seed is None:
            self.episode_seed = episode.seed
        self._set_world(world)
        language = write_instruction(self.config.style, world, episode, self.episode_seed)
        self.layout = NavTask(episode, language)
        self._field = world.grid.distance_field(episode.goal)
        self._free_field = None
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        x, y, yaw = episode.start
        d.qpos[self._qadr : self._qadr + 7] = (x, y, self._z0, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
        mujoco.mj_forward(m, d)
        xy = (float(x), float(y))
        reference = M.resample(episode.reference_path)
        cap = self.config.max_steps
        if self.config.relative_cap is not None:
            cap = min(
                cap, math.ceil(self.config.relative_cap * episode.reference_length / self.commands.forward)
            )
        self._track = _Track(cap=cap, last_xy=xy, reference=reference, dtw=M.DTWAccumulator(reference))
        self._update_metrics(xy)
        return self.observation(), self._info()

    def step(self, action):
        track = self._track
        if track.ended is not None:
            raise C.episode_ended_error(track.ended, track.steps)
        command = C.nav_command(action)  # the action's checks and the navigation rule, before anything moves
        track.command = C.NAV_COMMANDS[command]
        if command == C.NAV_STOP_INDEX:
            track.stopped = True
        else:
            self._execute(command)
        track.steps += 1
        if not track.diverged:  # a blown-up state's pose means nothing: metrics keep the last sane one's
            x, y, _ = self.pose()
            xy = (x, y)
            track.path_length += math.hypot(x - track.last_xy[0], y - track.last_xy[1])
            track.last_xy = xy
            self._update_metrics(xy)
        if not track.stopped:
            cfg = self.config
            no_progress = cfg.stop_after_no_progress is not None and (
                track.steps - track.last_progress_step >= cfg.stop_after_no_progress
            )
            forced = cfg.force_stop_after is not None and track.steps >= cfg.force_stop_after
            if no_progress or forced:
                track.stopped = track.forced_stop = True
        terminated = track.stopped or track.diverged
        truncated = not terminated and track.steps >= track.cap
        if terminated or truncated:
            track.ended = "terminated" if terminated else "truncated"
        info = self._info(done=terminated or truncated)
        return self.observation(), float(info[C.INFO_SUCCESS]), terminated, truncated, info

    # --- the world ---------------------------------------------------------------------------------------
    def _set_world(self, world: World) -> None:
        if world is self.world:
            return
        self.close()
        self.world = world
        self.model = world.model
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = m.joint("base_free").qposadr[0]
        self._dadr = m.joint("base_free").dofadr[0]
        self._z0 = float(m.body(BASE_BODY).pos[2])
        self._wheel_act = [m.actuator(w).id for w in WHEELS]

    def pose(self) -> tuple[float, float, float]:
        """The base's x [m], y [m] and heading [rad], world frame (privileged truth for experts and VQA)."""
        q = self.data.qpos
        a = self._qadr
        return float(q[a]), float(q[a + 1]), yaw_of((q[a + 3], q[a + 4], q[a + 5], q[a + 6]))

    def place_base(self, x: float, y: float, yaw: float) -> None:
        """Put the base at rest at a pose (tests, viewers): x, y [m] and heading [rad], world frame. Runs
        `mj_forward`, so contacts reflect the new pose at once; the episode's metrics are not reset."""
        if not all(np.isfinite([x, y, yaw])):
            raise ConfigError(f"base pose must be finite; got {(x, y, yaw)}")
        d = self.data
        d.qpos[self._qadr : self._qadr + 7] = (x, y, self._z0, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.model, d)

    def distance_to_goal(self, xy=None) -> float:
        """Geodesic distance [m] from `xy` (default: the base) to the goal. Over the navigation graph (the
        plans' margin kept from obstacles), or, where that graph does not reach (the dynamics can squeeze the
        base into a pocket through gaps narrower than the margin, or than the chassis as the 10 cm grid
        measures them), over every free cell, as for a point: the base's centre never leaves the free cells,
        so a policy's final position always has a distance (inf only off them)."""
        if xy is None:
            xy = self.pose()[:2]
        grid = self.world.grid
        distance = grid.geodesic(self._field, xy)
        if math.isinf(distance):
            distance = grid.geodesic(self.free_field, xy)
        return distance

    @property
    def goal_field(self) -> np.ndarray:
        """Geodesic distance [m] of every grid cell to the episode's goal (inf where unreachable)."""
        return self._field

    @property
    def free_field(self) -> np.ndarray:
        """The goal's geodesic distance field over every free cell (no margin), built when first needed."""
        if self._free_field is None:
            self._free_field = self.world.grid.distance_field(self.layout.episode.goal, inflation=0.0)
        return self._free_field

    def image_keypoints(self) -> np.ndarray:
        """Privileged truth for training: where the shortest path to the goal goes in the egocentric image.
        The path's floor points C.NAV_KEYPOINT_AHEAD metres along it from the base (the goal where it is
        shorter), as (x, y) normalised to [-1, 1] (x rightward, y downward) in C.NAV_KEYPOINT_NAMES order:
        pinhole projection with the camera's pose and field of view, clamped to the border out of view (a
        point behind the camera to the bottom corner on its side). The path is the graph's string-pulled
        shortest path, over every free cell where the graph does not reach the base. (6,) float32"""
        x, y, _ = self.pose()
        goal = np.asarray(self.layout.episode.goal, float)
        grid = self.world.grid
        path = None
        for distances in (self._field, self.free_field):
            try:
                path = grid.shortest_path(distances, (x, y), goal)
                break
            except SceneError:
                continue
        path = np.array([(x, y), goal]) if path is None else path
        m, d = self.model, self.data
        cam = m.camera(C.NAV_KEYPOINT_CAMERA).id
        R = d.cam_xmat[cam].reshape(3, 3)  # camera axes in world: x right, y up, looking along -z
        focal = 1.0 / math.tan(math.radians(m.cam_fovy[cam]) / 2)
        out = []
        for point in M.point_along(path, C.NAV_KEYPOINT_AHEAD):
            u, v, w = R.T @ (np.array([point[0], point[1], 0.0]) - d.cam_xpos[cam])
            if -w > 1e-6:
                out += [focal * u / -w, -focal * v / -w]
            else:  # beside or behind the camera
                out += [1.0 if u >= 0 else -1.0, 1.0]
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    # --- one command on the dynamics ------------------------------------------------------------------
    def _execute(self, command: int) -> None:
        m, d = self.model, self.data
        ctrl = self.controller
        left, right = self._wheel_act
        a = self._qadr
        q = d.qpos
        warnings_before = warning_counts(d)
        ctrl.start(command, *self.pose())
        dt = PHYSICS_DT * CONTROL_DECIMATION
        v, b = d.qvel, self._dadr
        wheels = d.ctrl  # a view: bound once, written in place
        step, log = mujoco.mj_step, self.ctrl_log
        atan2, cos, sin = math.atan2, math.cos, math.sin
        # Plain floats and local names: this loop runs about 25 times per command (see `onevla bench`).
        while not ctrl.done:
            x, y, _, qw, qx, qy, qz = q[a : a + 7].tolist()
            yaw = atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))  # = yaw_of
            vx, vy = v[b : b + 2].tolist()
            w_left, w_right = ctrl.update(x, y, yaw, dt, vx * cos(yaw) + vy * sin(yaw))  # forward speed
            wheels[left], wheels[right] = w_left, w_right
            if log is not None:
                log.append((w_left, w_right))
            step(m, d, CONTROL_DECIMATION)
        for _ in range(SETTLE_MAX_STEPS // CONTROL_DECIMATION):  # come to rest before the observation
            if abs(v[b]) + abs(v[b + 1]) < REST_SPEED and abs(v[b + 5]) < 2 * REST_SPEED:
                break
            yaw = yaw_of(q[a + 3 : a + 7].tolist())
            wheels[left], wheels[right] = ctrl.hold(float(q[a]), float(q[a + 1]), yaw)
            if log is not None:
                log.append((float(wheels[left]), float(wheels[right])))
            step(m, d, CONTROL_DECIMATION)
        d.ctrl[left] = d.ctrl[right] = 0.0
        mujoco.mj_forward(m, d)  # kinematics of the final state: observation, metrics and mj_getState agree
        self._track.collisions += ctrl.stalled
        if diverged(d, warnings_before):
            self._track.diverged = True

    # --- observation, metrics ---------------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """The state vector: zeros for navigation (contracts.py: VLN-CE agents get no pose)."""
        return np.zeros(C.STATE_DIM, dtype=np.float32)

    def _update_metrics(self, xy: tuple[float, float]) -> None:
        track = self._track
        track.distance = self.distance_to_goal(xy)
        track.oracle |= track.distance <= self.config.success_radius
        if track.distance < track.best_distance - PROGRESS_EPS:
            track.best_distance = track.distance
            track.last_progress_step = track.steps
        track.dtw.add(xy)

    def _info(self, done: bool = False) -> dict:
        track, episode = self._track, self.layout.episode
        radius = self.config.success_radius
        success = done and not track.diverged and M.success(track.distance, radius)
        ndtw = track.dtw.ndtw(radius)
        failure = None
        if track.diverged:
            failure = C.FAIL_DIVERGED
        elif done and not success:
            failure = C.FAIL_NOT_AT_GOAL
        return {
            C.INFO_SUCCESS: bool(success),
            C.INFO_DISTANCE_TO_GOAL: float(track.distance),
            C.INFO_ORACLE_SUCCESS: bool(track.oracle),
            C.INFO_PATH_LENGTH: float(track.path_length),
            C.INFO_SPL: M.spl(success, episode.reference_length, track.path_length),
            C.INFO_NDTW: ndtw,
            C.INFO_SDTW: float(success) * ndtw,
            C.INFO_REFERENCE_LENGTH: float(episode.reference_length),
            C.INFO_STOPPED: bool(track.stopped),
            C.INFO_FORCED_STOP: bool(track.forced_stop),
            C.INFO_COLLISIONS: int(track.collisions),
            C.INFO_COMMAND: track.command,
            C.INFO_ELAPSED_STEPS: track.steps,
            C.INFO_FAILURE_REASON: failure,
            C.INFO_EPISODE_SEED: self.episode_seed,
            C.INFO_CONFIG_INDEX: None,
            C.INFO_INSTRUCTION: self.layout.instruction,
            C.INFO_ROOM: self.current_room_type(),
        }

    def current_room_type(self) -> str | None:
        room = self.world.house.room_at(self.pose()[:2])
        return None if room is None else self.world.house.rooms[room].type

    def layout_dict(self) -> dict:
        """The episode's scene description (JSON-able): env config, episode seed, the house's generator
        output and the episode (start, goal, reference path), enough to rebuild and replay it."""
        return {
            "config": asdict(self.config),
            "episode_seed": self.episode_seed,
            "house": self.world.house.to_dict() if self.world else None,
            "episode": self.layout.episode.to_dict() if self.layout else None,
            "instruction": self.layout.instruction if self.layout else "",
            "mentions": self.layout.language.mentions() if self.layout else [],
            C.SCENE_GEOMETRY_VERSION: C.NAV_GEOMETRY_VERSION,
        }
