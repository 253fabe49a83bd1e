"""Episode layouts: where the objects stand and how the scene looks, drawn from a seed.

Two splits:
- `benchmark`: SimplerEnv's protocol, 24 fixed configurations per task: the source and target on two
  distinct corners of a square around the workspace centre (12 ordered pairs; half edge `GRID_HALF`, or
  SimplerEnv's 5 and 10 cm for the stack, `BridgeTask.benchmark_grid_halves`), times the task's source
  yaws, with the nominal look (no distractors, nominal colours, lights and camera).
- `train`: the target drawn uniformly within +-`TARGET_HALF` of the centre, the source within +-`TRAIN_HALF`
  (which contains the benchmark grid) at a drawn angle from the target's direction (below), yaws drawn,
  and a randomisation level for everything else:
    none: poses only;
    low:  + small colour, lighting and camera jitter, up to 1 distractor, paraphrased instructions;
    full: + wide colours, lighting and light placement, camera jitter (+-2.5 cm, +-2 deg of view), up to
          3 distractors.
A layout is a plain JSON-able dataclass, so an episode's scene is recorded next to its data.

Both splits are laid out in an arm's `Workspace`: around its centre in the base frame, every distance
(grid, training squares, distractor region) times its scale. The WidowX's is Bridge's (scale 1). The
Franka's is 1.3 times larger: its hand is 20 cm across the fingers' line (the WidowX's gripper about 6 cm),
and at Bridge's 15 cm spacing it came down on the basket's 7.4 cm rim when it grasped an eggplant lying
across the line to the basket (the expert's benchmark success 83 % on that task; 100 % at 1.3). Its
training layouts also keep the target and the distractors out of the hand's footprint at the source
(`Workspace.hand_half`): drawn as the WidowX's, 21 of 100 eggplant layouts put the basket there.

Why the angle is drawn. The gripper starts over the centre. Drawing both positions uniformly in one square
and rejecting overlaps put a large target (a 14-16 cm towel, plate or basket) opposite the source almost
always: the unit directions of source and target from the centre correlated at -0.6 to -0.7 per axis, and a
trained model moved away from the target (easy to see) instead of toward the source (its first action was
-12 to -19 mm times the target's direction, with no weight on the source's, on training and benchmark
layouts alike). The angle between the two directions is drawn uniformly in [0, pi], so where the target stands
says nothing about which way the source is (the correlation is near 0), and only seeing the source does.
"""

from dataclasses import asdict, dataclass, field

import numpy as np

from onevla.errors import ConfigError, SceneError
from onevla.sim.bridge.objects import DISTRACTORS, OBJECTS
from onevla.sim.bridge.tasks.base import BridgeTask

SPLITS = ("train", "benchmark")
LEVELS = ("none", "low", "full")
GRID_HALF = 0.075  # [m] SimplerEnv's half edge of the benchmark square (spoon, carrot, eggplant)
TRAIN_HALF = 0.10  # [m] half edge of the square training sources are drawn from (holds every benchmark grid)
TARGET_HALF = 0.13  # [m] half edge of the square the training target's centre is drawn in
N_BENCHMARK = 24
_CORNERS = ((-1, -1), (-1, 1), (1, 1), (1, -1))
_BENCHMARK_PAIRS = tuple((i, j) for i in range(4) for j in range(4) if i != j)
FOOTPRINT_MARGIN = 0.01  # [m] clearance kept between any two objects' footprints at reset
DISTRACTOR_REGION = ((-0.14, 0.16), (-0.24, 0.24))  # [m] x and y ranges about the workspace centre
MAX_TRIES = 2000  # draws per object; a source in line with a large target fits in about 1 of 50


@dataclass(frozen=True)
class Workspace:
    """Where an arm's layouts are drawn: the centre (x, y)  [m] in its base frame and a scale on every
    distance of the layouts (sim/bridge/scene.py gives each arm its own)."""

    center: tuple[float, float]
    scale: float = 1.0
    # [m] half sizes (along the fingers' closing line, across it) of the hand's footprint at a grasp, with
    # a margin: the training layouts keep every other object out of it (`hand_blocked`). None: no check.
    hand_half: tuple[float, float] | None = None


@dataclass(frozen=True)
class Pose2D:
    x: float  # [m] base frame
    y: float  # [m]
    yaw: float  # [rad]


@dataclass(frozen=True)
class EpisodeLayout:
    """Everything that varies between episodes of one task; `reset(seed)` derives it from the seed."""

    split: str
    level: str
    config_index: int | None  # benchmark configuration, None on the training split
    instruction: str
    source: Pose2D
    target: Pose2D
    distractors: dict[str, Pose2D] = field(default_factory=dict)  # placed distractors; the rest are parked
    rgb_scale: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # body -> rgb multiplier
    table_rgb: tuple[float, float, float] | None = None
    light_scale: float = 1.0  # multiplies the key light's diffuse colour
    light_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m] key light position offset
    camera_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m] third-person camera position offset
    lookat_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [m] third-person look-at point offset
    resample_count: int = 0  # how many drawn layouts were rejected as overlapping and redrawn (recorded)

    def to_dict(self) -> dict:
        return asdict(self)


def _corners(half: tuple[float, float], pose: Pose2D, margin: float = 0.0) -> np.ndarray:
    """Corners (4, 2) of a rectangle of half sizes `half` (in the pose's frame) at `pose`  [m], grown by
    `margin`."""
    hx, hy = half[0] + margin, half[1] + margin
    c, s = np.cos(pose.yaw), np.sin(pose.yaw)
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([pose.x, pose.y])


def _rect(name: str, pose: Pose2D, margin: float = 0.0) -> np.ndarray:
    """Corners (4, 2) of an object's footprint  [m], grown by `margin`."""
    return _corners(OBJECTS[name].footprint_half, pose, margin)


def _separated(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two rectangles given by their corners."""
    for poly in (a, b):
        for k in range(2):
            edge = poly[k + 1] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return True
    return False


def footprints_overlap(name_a: str, pose_a: Pose2D, name_b: str, pose_b: Pose2D, margin: float) -> bool:
    """Separating-axis test of two oriented footprints, each grown by margin/2."""
    return not _separated(_rect(name_a, pose_a, margin / 2), _rect(name_b, pose_b, margin / 2))


def hand_blocked(workspace: Workspace, source: Pose2D, name: str, pose: Pose2D) -> bool:
    """Whether object `name` at `pose` lies under the arm's hand as it grasps the source at `source`: the
    hand's footprint, centred on the source with its long side along the fingers' closing line (the
    source's y axis, as the expert grasps), against the object's footprint. False where the workspace has
    no hand footprint."""
    if workspace.hand_half is None:
        return False
    along, across = workspace.hand_half
    return not _separated(_corners((across, along), source), _rect(name, pose))


def check_split_and_level(split: str, level: str) -> None:
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {', '.join(SPLITS)}; got {split!r}")
    if level not in LEVELS:
        raise ConfigError(f"randomization level must be one of {', '.join(LEVELS)}; got {level!r}")


def benchmark_layout(task: BridgeTask, index: int, workspace: Workspace) -> EpisodeLayout:
    """SimplerEnv-style fixed configuration `index` in [0, 24) of `task` in an arm's `workspace`."""
    if not 0 <= index < N_BENCHMARK:
        raise ConfigError(f"benchmark config_index must be in [0, {N_BENCHMARK}); got {index}")
    center = np.asarray(workspace.center, dtype=float)

    n_yaws = len(task.source_yaws)
    grid, pair = divmod(index // n_yaws, len(_BENCHMARK_PAIRS))
    (i, j), yaw = _BENCHMARK_PAIRS[pair], task.source_yaws[index % n_yaws]
    half = task.benchmark_grid_halves[grid] * workspace.scale
    src_xy = center + half * np.array(_CORNERS[i])
    tgt_xy = center + half * np.array(_CORNERS[j])
    return EpisodeLayout(
        split="benchmark",
        level="none",
        config_index=index,
        instruction=task.instruction,
        source=Pose2D(float(src_xy[0]), float(src_xy[1]), float(yaw)),
        target=Pose2D(float(tgt_xy[0]), float(tgt_xy[1]), 0.0),
    )


def sample_layout(
    task: BridgeTask, level: str, rng: np.random.Generator, workspace: Workspace
) -> EpisodeLayout:
    """A training layout drawn from `rng` at randomisation `level` in an arm's `workspace`."""
    check_split_and_level("train", level)
    center, scale = np.asarray(workspace.center, dtype=float), workspace.scale
    train_half, target_half = TRAIN_HALF * scale, TARGET_HALF * scale

    target_yaw_range = {"none": 0.0, "low": 0.3, "full": np.pi}[level]
    if OBJECTS[task.target].name in ("towel", "basket"):
        target_yaw_range = min(target_yaw_range, 0.4)  # a square cloth and a basket are placed squarely
    # The angle between the source's and the target's directions from the centre is drawn once and kept
    # through the retries, so rejected draws do not bias it (module docstring).
    angle = rng.uniform(0, np.pi) * rng.choice((-1.0, 1.0))
    rejected = 0
    for _ in range(MAX_TRIES):
        tgt_off = rng.uniform(-target_half, target_half, 2)
        heading = np.arctan2(tgt_off[1], tgt_off[0]) + angle
        src_off = rng.uniform(0, train_half * np.sqrt(2)) * np.array([np.cos(heading), np.sin(heading)])
        src_xy, tgt_xy = center + src_off, center + tgt_off
        source = Pose2D(float(src_xy[0]), float(src_xy[1]), float(rng.uniform(-np.pi / 2, np.pi / 2)))
        target = Pose2D(float(tgt_xy[0]), float(tgt_xy[1]), float(rng.uniform(-1, 1) * target_yaw_range))
        if (np.all(np.abs(src_off) <= train_half)
                and not footprints_overlap(task.source, source, task.target, target, FOOTPRINT_MARGIN)
                and not hand_blocked(workspace, source, task.target, target)):  # fmt: skip
            break
        rejected += 1
    else:
        raise SceneError(f"no non-overlapping layout for {task.name} in {MAX_TRIES} draws; widen TARGET_HALF")

    n_distractors = {"none": 0, "low": int(rng.integers(0, 2)), "full": int(rng.integers(0, 4))}[level]
    distractors: dict[str, Pose2D] = {}
    for name in rng.permutation(DISTRACTORS)[:n_distractors]:
        for _ in range(MAX_TRIES):
            pose = Pose2D(
                float(center[0] + rng.uniform(*np.multiply(DISTRACTOR_REGION[0], scale))),
                float(center[1] + rng.uniform(*np.multiply(DISTRACTOR_REGION[1], scale))),
                float(rng.uniform(-np.pi, np.pi)),
            )
            placed = {task.source: source, task.target: target, **distractors}
            if not any(
                footprints_overlap(str(name), pose, other, p, 0.04) for other, p in placed.items()
            ) and not (hand_blocked(workspace, source, str(name), pose)):
                distractors[str(name)] = pose
                break
            rejected += 1
        # A distractor with no free spot in MAX_TRIES draws stays parked: the episode is still solvable.

    jitter = {"none": 0.0, "low": 0.05, "full": 0.15}[level]
    names = (task.source, task.target, *DISTRACTORS)
    rgb_scale = (
        {n: tuple(float(v) for v in 1 + rng.uniform(-jitter, jitter, 3)) for n in names} if jitter else {}
    )
    table_rgb = tuple(float(v) for v in rng.uniform(0.3, 0.75, 3)) if level == "full" else None
    light = {"none": 0.0, "low": 0.15, "full": 0.4}[level]
    cam = {"none": 0.0, "low": 0.01, "full": 0.025}[level]
    paraphrases = (task.instruction, *task.paraphrases)
    instruction = paraphrases[int(rng.integers(len(paraphrases)))] if level != "none" else task.instruction
    return EpisodeLayout(
        split="train",
        level=level,
        config_index=None,
        instruction=instruction,
        source=source,
        target=target,
        distractors=distractors,
        rgb_scale=rgb_scale,
        table_rgb=table_rgb,
        light_scale=float(1 + rng.uniform(-light, light)),
        light_offset=tuple(float(v) for v in rng.uniform(-1, 1, 3) * (0.25 if level == "full" else 0.0)),
        camera_offset=tuple(float(v) for v in rng.uniform(-cam, cam, 3)),
        lookat_offset=tuple(float(v) for v in rng.uniform(-cam, cam, 3)),
        resample_count=rejected,
    )
