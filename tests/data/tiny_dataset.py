"""The dataset tests' tiny synthetic dataset: a spec with two 28 px cameras and seeded random episodes.

A plain module (imported as `tiny_dataset`; pytest puts this folder on sys.path), not a conftest, so that
tests can import its names without clashing with tests/conftest.py."""

import numpy as np

from onevla.sim import contracts as C
from onevla.sim.data import schema as S
from onevla.sim.data.writer import DatasetWriter, encode_episode
from onevla.sim.registry import SUITES

TINY_SPEC = S.DatasetSpec(
    suite="bridge",
    robot="widowx",
    fps=5,
    cameras=(C.CAM_THIRD_PERSON, C.CAM_WRIST),
    image_size=28,
    state_dim=C.STATE_DIM,
    action_dim=C.ACTION_DIM,
    native_action_dim=7,
    sim_state_dim=12,
    action_names=C.ACTION_NAMES,
)
LENGTHS = (5, 7, 4)  # frames of the tiny dataset's episodes


def random_frames(
    length: int, seed: int, task_type: str = C.TASK_MANI, instruction: str | None = None, spec=TINY_SPEC
) -> list[dict]:
    """`length` valid frames of seeded random content; the gripper command ends at -1 (closed)."""
    rng = np.random.default_rng(seed)
    size = spec.image_size
    frames = []
    for t in range(length):
        action = rng.uniform(-0.05, 0.05, spec.action_dim).astype(np.float32)
        action[C.GRIPPER_INDEX] = C.GRIPPER_OPEN if t < length - 1 else C.GRIPPER_CLOSED
        frame = {
            S.IMAGE_PREFIX + cam: rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
            for cam in spec.cameras
        }
        frame.update(
            {
                S.STATE: rng.normal(size=spec.state_dim).astype(np.float32),
                S.SIM_STATE: rng.normal(size=spec.sim_state_dim),
                S.ACTION: action,
                S.ACTION_EXECUTED: action + rng.normal(0, 0.01, spec.action_dim).astype(np.float32),
                S.ACTION_NATIVE: action[C.MANI_SLICE].copy(),
                S.TASK_TYPE: task_type,
                S.COT: f"step {t}: move toward the object",
                S.INSTRUCTION: instruction or f"put the carrot on the plate (seed {seed % 2})",
            }
        )
        frames.append(frame)
    return frames


def episode_meta(seed: int, suite: str = "bridge") -> dict:
    return {
        S.EP_SEED: seed,
        S.EP_SUITE: suite,
        S.EP_ENV_ID: "OneVLA/WidowX-PutCarrotOnPlate-v0" if seed % 2 else "OneVLA/WidowX-PutSpoonOnTowel-v0",
        S.EP_SPLIT: "train",
        S.EP_SCENE: {
            "config": {"image_size": 28},
            "layout": None,
            "episode_seed": seed,
            C.SCENE_GEOMETRY_VERSION: SUITES[suite].geometry_version,
        },
        S.EP_METRICS: {"success": True, "elapsed_steps": np.int64(seed)},
    }


def vqa_rows(length: int) -> list[dict]:
    return [
        {
            S.VQA_FRAME_INDEX: t,
            S.VQA_CAMERA: C.CAM_THIRD_PERSON,
            S.VQA_QUESTION_TYPE: "count",
            S.VQA_QUESTION: f"how many objects at frame {t}?",
            S.VQA_ANSWER: "two",
        }
        for t in range(0, length, 2)
    ]


def write_tiny_dataset(root, lengths=LENGTHS, task_types=None) -> list[list[dict]]:
    """Write the tiny dataset at `root` (episode i from seed i, with VQA rows); returns the frames written,
    one list per episode."""
    writer = DatasetWriter(root, TINY_SPEC)
    written = []
    for i, length in enumerate(lengths):
        task_type = task_types[i] if task_types else C.TASK_MANI
        frames = random_frames(length, seed=i, task_type=task_type)
        writer.write_episode(encode_episode(TINY_SPEC, frames), episode_meta(i), vqa_rows(length))
        written.append(frames)
    return written


def strip_geometry_version(root) -> None:
    """Rewrite meta/episodes as a dataset recorded before geometry versions: scenes without the field
    (which reads as version 1)."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    for path in S.episodes_files(root):
        table = pq.read_table(path)
        i = table.schema.get_field_index(S.EP_SCENE)
        scenes = [json.loads(v) for v in table.column(S.EP_SCENE).to_pylist()]
        for scene in scenes:
            scene.pop(C.SCENE_GEOMETRY_VERSION, None)
        column = pa.array([json.dumps(v) for v in scenes], table.schema.field(i).type)
        pq.write_table(table.set_column(i, table.schema.field(i), column), path)
