"""The on-disk episode format: LeRobotDataset v3.0, its feature names and path templates.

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
from pathlib import Path

import pyarrow as pa

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000  # files per chunk directory (LeRobot's default)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VQA_PATH = "vqa/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE_GLOB = "chunk-*/file-*.parquet"  # the parquet files of DATA_PATH, EPISODES_PATH, VQA_PATH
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
KEYPOINTS = "annotation.keypoints"  # float32 (len(keypoint_names),): contracts.TASK_KEYPOINT_NAMES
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
    keypoint_names: tuple[str, ...] = field(default=())  # the KEYPOINTS feature's dims; none: no such feature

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
        if self.keypoint_names:
            feats[KEYPOINTS] = {
                "dtype": "float32",
                "shape": [len(self.keypoint_names)],
                "names": list(self.keypoint_names),
            }
        feats[TASK_TYPE] = {"dtype": "string", "shape": [1], "names": None}
        feats[COT] = {"dtype": "string", "shape": [1], "names": None}
        for key in (TIMESTAMP,):
            feats[key] = {"dtype": "float32", "shape": [1], "names": None}
        for key in (FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX):
            feats[key] = {"dtype": "int64", "shape": [1], "names": None}
        return feats

    def frame_keys(self) -> tuple[str, ...]:
        """Keys a frame dict handed to the writer must have (the writer adds the index columns)."""
        keypoints = (KEYPOINTS,) if self.keypoint_names else ()
        return (*(IMAGE_PREFIX + c for c in self.cameras), STATE, SIM_STATE, ACTION, ACTION_EXECUTED,
                ACTION_NATIVE, *keypoints, TASK_TYPE, COT, INSTRUCTION)  # fmt: skip


# --- Extensions used by the writer, reader and checker (sim/data/writer.py, reader.py, check.py) --------
EP_NUM_VQA = "onevla/num_vqa"  # int64: VQA rows of the episode (0: no VQA file)

# Our EP_* columns of meta/episodes, in column order: name -> (Python type of the value handed to the
# writer, Arrow type on disk, stored JSON-encoded?). EP_NUM_VQA is counted by the writer, not handed to it.
EPISODES_EXTRA_COLUMNS: dict[str, tuple[type, pa.DataType, bool]] = {
    EP_SEED: (int, pa.int64(), False),
    EP_SUITE: (str, pa.string(), False),
    EP_ENV_ID: (str, pa.string(), False),
    EP_SPLIT: (str, pa.string(), False),
    EP_SCENE: (dict, pa.string(), True),
    EP_METRICS: (dict, pa.string(), True),
    EP_NUM_VQA: (int, pa.int64(), False),
}
# The episode meta a caller hands to the writer: key -> Python type (all extras but EP_NUM_VQA).
EPISODE_META_KEYS = {k: py for k, (py, _, _) in EPISODES_EXTRA_COLUMNS.items() if k != EP_NUM_VQA}
EPISODES_JSON_COLUMNS = tuple(k for k, (_, _, is_json) in EPISODES_EXTRA_COLUMNS.items() if is_json)

# Keys of meta/info.json: the reader needs INFO_REQUIRED_KEYS; a complete dataset (the checker) has INFO_KEYS.
INFO_REQUIRED_KEYS = ("fps", "features", "total_episodes", "total_frames", "total_tasks", "data_path")
INFO_KEYS = ("codebase_version", "robot_type", "chunks_size", "splits", *INFO_REQUIRED_KEYS)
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
# The int64 columns that locate an episode's frames, and all of LeRobot's int64 index columns.
EPISODES_DATA_INDEX_COLUMNS = (
    EPISODES_LENGTH,
    EPISODES_DATA_CHUNK,
    EPISODES_DATA_FILE,
    EPISODES_FROM,
    EPISODES_TO,
)
EPISODES_INDEX_COLUMNS = (
    EPISODES_EPISODE_INDEX,
    *EPISODES_DATA_INDEX_COLUMNS,
    EPISODES_META_CHUNK,
    EPISODES_META_FILE,
)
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
# The keys of a row handed to the writer: key -> (Python type, Arrow type on disk).
VQA_ROW_COLUMNS: dict[str, tuple[type, pa.DataType]] = {
    VQA_FRAME_INDEX: (int, pa.int64()),
    VQA_CAMERA: (str, pa.string()),
    VQA_QUESTION_TYPE: (str, pa.string()),
    VQA_QUESTION: (str, pa.string()),
    VQA_ANSWER: (str, pa.string()),
}
VQA_ROW_KEYS = tuple(VQA_ROW_COLUMNS)
# A VQA file: EPISODE_INDEX and INDEX (the global frame index), added by the writer, then the row's keys.
VQA_SCHEMA = pa.schema(
    [(EPISODE_INDEX, pa.int64()), (INDEX, pa.int64())] + [(k, t) for k, (_, t) in VQA_ROW_COLUMNS.items()]
)


def episode_file(template: str, episode_index: int) -> str:
    """The relative path of an episode's file under `template` (DATA_PATH, VQA_PATH, ...): our writer puts
    one episode per file, `CHUNK_SIZE` files per chunk directory."""
    return template.format(chunk_index=episode_index // CHUNK_SIZE, file_index=episode_index % CHUNK_SIZE)


def episode_of_file(path: Path) -> int:
    """The inverse of `episode_file`: the episode index of a ".../chunk-XXX/file-YYY.parquet" path."""
    return int(path.parent.name[len("chunk-") :]) * CHUNK_SIZE + int(path.stem[len("file-") :])


def chunk_files(directory: Path) -> list[Path]:
    """The "chunk-*/file-*.parquet" files under `directory` (e.g. root / "data"), sorted."""
    return sorted(Path(directory).glob(CHUNK_FILE_GLOB))


def episodes_files(root: Path | str) -> list[Path]:
    """The meta/episodes parquet files of the dataset at `root`, sorted."""
    return chunk_files(Path(root) / EPISODES_DIR)
