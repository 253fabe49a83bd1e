"""The on-disk episode format: LeRobotDataset v3.0 (DESIGN.md 3.5), its feature names and path templates.

One dataset per suite and robot (one fps and one feature schema each). Layout under the dataset root:

    meta/info.json                                  codebase_version "v3.0", fps, features, totals, paths
    meta/stats.json                                 per feature: min max mean std count q01 q10 q50 q90 q99
    meta/tasks.parquet                              task string (the instruction) -> task_index
    meta/episodes/chunk-XXX/file-YYY.parquet        one row per episode: length, offsets, files, our extras
    data/chunk-XXX/file-YYY.parquet                 frames; images as PNG bytes ({"bytes", "path"} structs)
    vqa/chunk-XXX/file-YYY.parquet                  our extra: VQA rows over the frames (by global index)

Our writer puts one episode per data file (file index = episode index % CHUNK_SIZE, chunk = // CHUNK_SIZE),
which v3 allows (it packs episodes into files up to a size limit; readers follow each episode's
`data/chunk_index` and `data/file_index`), and which makes a write atomic per episode.
"""

from dataclasses import dataclass, field

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000  # files per chunk directory (LeRobot's default)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VQA_PATH = "vqa/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
STAT_NAMES = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")

# --- Feature keys (column names of the data files) -----------------------------------------------------
IMAGE_PREFIX = "observation.images."  # + camera name; dtype "image"
STATE = "observation.state"  # float32 (state_dim,), the env's state vector
SIM_STATE = "observation.sim_state"  # float64 (n,), mujoco.mj_getState(..., mjSTATE_FULLPHYSICS)
ACTION = "action"  # float32 (11,), the clean expert label in the unified layout
ACTION_EXECUTED = "action.executed"  # float32 (11,), what was executed (DART-perturbed)
ACTION_NATIVE = "action.native"  # float32 (native_dim,), the expert's action in its own space
TASK_TYPE = "task_type"  # string, "navi" or "mani"
COT = "language.cot"  # string, the expert's chain of thought at this frame
TIMESTAMP = "timestamp"  # float32 [s], frame_index / fps
FRAME_INDEX = "frame_index"  # int64, within the episode
EPISODE_INDEX = "episode_index"  # int64
INDEX = "index"  # int64, global frame index in the dataset
TASK_INDEX = "task_index"  # int64, row of meta/tasks.parquet (the instruction)
INSTRUCTION = "instruction"  # key of a frame dict handed to the writer; stored as task_index

# Per-episode extras in meta/episodes (besides LeRobot's own columns).
EP_SEED = "onevla/seed"
EP_SUITE = "onevla/suite"
EP_ENV_ID = "onevla/env_id"
EP_SPLIT = "onevla/split"
EP_SCENE = "onevla/scene"  # JSON: env config + layout, enough to rebuild the episode's scene
EP_METRICS = "onevla/metrics"  # JSON: the expert's final info metrics


@dataclass(frozen=True)
class DatasetSpec:
    """The schema of one dataset: what every frame holds and at what rate."""

    suite: str  # e.g. "bridge"
    robot: str  # e.g. "widowx"
    fps: int  # control rate [Hz]
    cameras: tuple[str, ...]  # camera names; each an image feature IMAGE_PREFIX + name
    image_size: int  # [px] square images
    state_dim: int
    action_dim: int
    native_action_dim: int
    sim_state_dim: int
    action_names: tuple[str, ...] = field(default=())
    state_names: tuple[str, ...] = field(default=())

    def features(self) -> dict[str, dict]:
        """LeRobot's `features` of info.json: key -> {"dtype", "shape", "names"}."""
        feats: dict[str, dict] = {}
        for cam in self.cameras:
            feats[IMAGE_PREFIX + cam] = {
                "dtype": "image",
                "shape": [self.image_size, self.image_size, 3],
                "names": ["height", "width", "channels"],
            }
        feats[STATE] = {
            "dtype": "float32",
            "shape": [self.state_dim],
            "names": list(self.state_names) or None,
        }
        feats[SIM_STATE] = {"dtype": "float64", "shape": [self.sim_state_dim], "names": None}
        feats[ACTION] = {
            "dtype": "float32",
            "shape": [self.action_dim],
            "names": list(self.action_names) or None,
        }
        feats[ACTION_EXECUTED] = {**feats[ACTION]}
        feats[ACTION_NATIVE] = {"dtype": "float32", "shape": [self.native_action_dim], "names": None}
        feats[TASK_TYPE] = {"dtype": "string", "shape": [1], "names": None}
        feats[COT] = {"dtype": "string", "shape": [1], "names": None}
        for key in (TIMESTAMP,):
            feats[key] = {"dtype": "float32", "shape": [1], "names": None}
        for key in (FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX):
            feats[key] = {"dtype": "int64", "shape": [1], "names": None}
        return feats

    def frame_keys(self) -> tuple[str, ...]:
        """Keys a frame dict handed to the writer must have (the writer adds the index columns)."""
        return (*(IMAGE_PREFIX + c for c in self.cameras), STATE, SIM_STATE, ACTION, ACTION_EXECUTED,
                ACTION_NATIVE, TASK_TYPE, COT, INSTRUCTION)  # fmt: skip


# --- Extensions used by the writer, reader and checker (sim/data/writer.py, reader.py, check.py) --------
EP_NUM_VQA = "onevla/num_vqa"  # int64: VQA rows of the episode (0: no VQA file)
IMAGE_ENCODING = "png"  # how an image feature's {"bytes"} are encoded in the data files

# LeRobot v3's own columns of meta/episodes (one row per episode).
EPISODES_EPISODE_INDEX = "episode_index"
EPISODES_TASKS = "tasks"  # list of task strings of the episode
EPISODES_LENGTH = "length"  # frames
EPISODES_DATA_CHUNK = "data/chunk_index"
EPISODES_DATA_FILE = "data/file_index"
EPISODES_FROM = "dataset_from_index"  # global index of the first frame
EPISODES_TO = "dataset_to_index"  # global index one past the last frame
EPISODES_META_CHUNK = "meta/episodes/chunk_index"
EPISODES_META_FILE = "meta/episodes/file_index"
STATS_PREFIX = "stats/"  # + feature + "/" + stat name: per-episode stats columns

# meta/tasks.parquet columns.
TASKS_TASK = "task"
TASKS_TASK_INDEX = "task_index"

# VQA rows: the keys a row handed to the writer has, plus the columns the writer adds.
VQA_FRAME_INDEX = "frame_index"  # int, within the episode
VQA_CAMERA = "camera"  # str, the camera the question is about
VQA_QUESTION_TYPE = "question_type"
VQA_QUESTION = "question"
VQA_ANSWER = "answer"
VQA_ROW_KEYS = (VQA_FRAME_INDEX, VQA_CAMERA, VQA_QUESTION_TYPE, VQA_QUESTION, VQA_ANSWER)
# added by the writer: EPISODE_INDEX and INDEX (the global frame index)


def episode_file(template: str, episode_index: int) -> str:
    """The relative path of an episode's file under `template` (DATA_PATH, VQA_PATH, ...): our writer puts
    one episode per file, `CHUNK_SIZE` files per chunk directory."""
    return template.format(chunk_index=episode_index // CHUNK_SIZE, file_index=episode_index % CHUNK_SIZE)
